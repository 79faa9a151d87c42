//! Profiling loop: `perf record -g target/release/examples/profile_mi [n] [iters] [grad|0|opt]`.
use waypoint_optimizer::bench::{synthetic_belief, synthetic_positions};
use waypoint_optimizer::{SensorModel, Workspace};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let n: usize = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(100);
    let iters: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(20000);
    let grad = args.get(3).is_none_or(|s| s != "0");
    let belief = synthetic_belief(n, 42);
    let pos = synthetic_positions(25, 42);
    let sensor = SensorModel::default();
    if args.get(3).is_some_and(|s| s == "opt") {
        // full eq 23 solves instead of single evaluations
        let team: Vec<(u32, [f64; 3])> = (0..5).map(|i| (i, [5.0 + 10.0 * i as f64, 2.0, 2.0])).collect();
        let opt =
            waypoint_optimizer::WaypointOptimizer::new(waypoint_optimizer::Config { max_time_s: 10.0, ..Default::default() }).unwrap();
        let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
        let t = std::time::Instant::now();
        let mut evals = 0;
        pool.install(|| {
            for _ in 0..iters {
                evals += opt.plan(&belief, &team, 0).unwrap().evaluations;
            }
        });
        eprintln!("{:.3} ms/solve, {} evaluations/solve", t.elapsed().as_secs_f64() * 1e3 / iters as f64, evals / iters as u32);
        return;
    }
    let mut ws = Workspace::new();
    let mut g = vec![[0.0; 3]; pos.len()];
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    let t = std::time::Instant::now();
    let mut acc = 0.0;
    pool.install(|| {
        for _ in 0..iters {
            acc += ws.evaluate(&belief, &pos, &sensor, if grad { Some(&mut g) } else { None });
        }
    });
    eprintln!("{:.4} ms/eval (acc {acc})", t.elapsed().as_secs_f64() * 1e3 / iters as f64);
}
