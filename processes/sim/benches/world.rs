//! Criterion bench: one simulated second of the paper's case (a) world, rate vs filament plume.
use criterion::{criterion_group, criterion_main, Criterion};
use sim::bench::{drive, flying_world};
use sim::world::PlumeKind;

fn world_second(c: &mut Criterion) {
    for (name, kind) in [("rate", PlumeKind::Rate), ("filament", PlumeKind::Filament)] {
        let mut world = flying_world(kind);
        let mut t = world.time_ns();
        c.bench_function(&format!("world_1_simulated_s_5_agents_{name}"), |b| {
            b.iter(|| {
                let end = t + 1_000_000_000;
                while t < end {
                    t += 20_000_000;
                    drive(&mut world, t);
                }
            })
        });
    }
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(20);
    targets = world_second
}
criterion_main!(benches);
