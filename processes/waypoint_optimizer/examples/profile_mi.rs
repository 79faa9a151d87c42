//! Profiling loop: `perf record -g target/release/examples/profile_mi [n] [iters] [grad]`.
use waypoint_optimizer::bench::{synthetic_belief, synthetic_positions};
use waypoint_optimizer::{SensorModel, Workspace};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let n: usize = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(100);
    let iters: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(20000);
    let grad = args.get(3).map_or(true, |s| s != "0");
    let belief = synthetic_belief(n, 42);
    let pos = synthetic_positions(25, 42);
    let sensor = SensorModel::default();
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
