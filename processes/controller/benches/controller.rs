//! Criterion benches: ORCA with 10 neighbours, one full controller step with 9 neighbours.
use controller::bench::{controller_scenario, ring_scenario};
use controller::orca::OrcaSolver;
use controller::VehicleState;
use criterion::{black_box, criterion_group, criterion_main, Criterion};

fn benches(c: &mut Criterion) {
    let (own, neighbours) = ring_scenario(10);
    let mut solver = OrcaSolver::with_capacity(16);
    c.bench_function("orca_10_neighbours", |b| {
        b.iter(|| solver.velocity(black_box(&own), black_box(&neighbours), [2.0, 1.0, 0.0], 5.0, 0.02))
    });
    let (mut controller, state, desired, observations) = controller_scenario().expect("default config is valid");
    let mut now = state.stamp_ns;
    c.bench_function("controller_step_9_neighbours", |b| {
        b.iter(|| {
            now += 1;
            let s = VehicleState { stamp_ns: now, ..state };
            controller.step(now, Some(&s), Some(&desired), black_box(&observations))
        })
    });
}

criterion_group!(group, benches);
criterion_main!(group);
