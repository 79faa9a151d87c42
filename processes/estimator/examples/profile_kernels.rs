//! Runs one kernel in a loop for `perf record`: `profile_kernels update|kmeans|kmeans-reference [repetitions]`.
fn main() {
    let args: Vec<String> = std::env::args().collect();
    let which = args.get(1).map(String::as_str).unwrap_or("update");
    let reps: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(500);
    let t = std::time::Instant::now();
    match which {
        "kmeans" | "kmeans-reference" => {
            let (mut filter, batches) = estimator::bench::update_fixture(10_000, 10, 20);
            for (k, batch) in batches.into_iter().enumerate() {
                for o in batch {
                    let _ = filter.push_observation(o);
                }
                filter.update((k as u64 + 1) * 500_000_000);
            }
            let t = std::time::Instant::now();
            for _ in 0..reps {
                if which == "kmeans" {
                    std::hint::black_box(filter.clustered_belief());
                } else {
                    std::hint::black_box(filter.clustered_belief_reference(8));
                }
            }
            eprintln!("kmeans: {:.3} ms mean", t.elapsed().as_secs_f64() * 1e3 / reps as f64);
        }
        _ => {
            let (mut filter, batches) = estimator::bench::update_fixture(10_000, 10, reps);
            let t = std::time::Instant::now();
            for (k, batch) in batches.into_iter().enumerate() {
                for o in batch {
                    let _ = filter.push_observation(o);
                }
                std::hint::black_box(filter.update((k as u64 + 1) * 500_000_000));
            }
            eprintln!("update: {:.3} ms mean", t.elapsed().as_secs_f64() * 1e3 / reps as f64);
        }
    }
    eprintln!("total {:.2} s", t.elapsed().as_secs_f64());
}
