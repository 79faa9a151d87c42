//! Runs the update benchmark in a loop (for `perf record`): `update_loop [threads] [reps]`.
fn main() {
    let mut args = std::env::args().skip(1);
    let threads = args.next().and_then(|a| a.parse().ok()).unwrap_or(1);
    let reps = args.next().and_then(|a| a.parse().ok()).unwrap_or(2000);
    let median = estimator::bench::time_update(threads, reps);
    tracing::info!(median, "update_10k_x10 median ms");
    std::hint::black_box(median);
}
