//! Runs the update benchmark (for `perf record` and A/B timing): `update_loop [threads] [reps]`;
//! prints the median update time (ms) to stderr.
fn main() {
    let mut args = std::env::args().skip(1);
    let threads = args.next().and_then(|a| a.parse().ok()).unwrap_or(1);
    let reps = args.next().and_then(|a| a.parse().ok()).unwrap_or(2000);
    let median = estimator::bench::time_update(threads, reps);
    eprintln!("update_10k_x10 threads={threads} reps={reps} median_ms={median:.4}");
}
