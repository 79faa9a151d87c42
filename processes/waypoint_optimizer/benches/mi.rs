//! Criterion benches: MI + gradient (n_cp = 100, T = R = 5) on 1 and 2 threads, n_cp scaling,
//! and one full eq 23 solve.
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use waypoint_optimizer::bench::{synthetic_belief, synthetic_positions};
use waypoint_optimizer::{AgentId, Config, SensorModel, WaypointOptimizer, Workspace};

fn mi_gradient(c: &mut Criterion) {
    let sensor = SensorModel::default();
    let pos = synthetic_positions(25, 42);
    let mut group = c.benchmark_group("mi_gradient_t5_r5");
    for threads in [1usize, 2] {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        for n in [25usize, 50, 100, 200, 400] {
            let belief = synthetic_belief(n, 7);
            let mut ws = Workspace::new();
            let mut g = vec![[0.0; 3]; pos.len()];
            group.bench_with_input(BenchmarkId::new(format!("threads{threads}"), n), &n, |b, _| {
                pool.install(|| b.iter(|| ws.evaluate(&belief, &pos, &sensor, Some(&mut g))))
            });
        }
    }
    group.finish();
}

fn optimize(c: &mut Criterion) {
    let belief = synthetic_belief(100, 42);
    let team: Vec<(AgentId, [f64; 3])> = (0..5).map(|i| (i, [5.0 + 10.0 * i as f64, 2.0, 2.0])).collect();
    let opt = WaypointOptimizer::new(Config { max_time_s: 10.0, ..Config::default() }).unwrap();
    let mut group = c.benchmark_group("optimize_n100_t5_r5");
    group.sample_size(20);
    for threads in [1usize, 2] {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        group.bench_function(format!("threads{threads}"), |b| pool.install(|| b.iter(|| opt.plan(&belief, &team, 0))));
    }
    group.finish();
}

criterion_group!(benches, mi_gradient, optimize);
criterion_main!(benches);
