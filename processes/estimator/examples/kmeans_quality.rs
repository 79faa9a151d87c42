//! The stage's k-means against the double-precision reference (k-means++ and 8 Lloyd passes,
//! same RNG stream) on ring-of-sensors beliefs: `kmeans_quality [tolerance] [max passes]`.
//! Prints the ratio of weighted within-cluster sums of squares, fast / reference.
use estimator::kmeans::{assign_to_centroids, within_cluster_sum_of_squares};
use estimator::{ClusteredBelief, ParticleFilter};

fn wcss(f: &ParticleFilter, c: &ClusteredBelief) -> f64 {
    let prior = f.config().prior;
    let a = assign_to_centroids(f.particles(), &c.centroids, &prior, f.config().cluster_features);
    within_cluster_sum_of_squares(f.particles(), f.weights(), &a, c.centroids.len(), &prior, f.config().cluster_features)
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let tolerance: f64 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(0.01);
    let passes: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(8);
    let (mut worst, mut sum, mut count): (f64, f64, usize) = (0.0, 0.0, 0);
    let (mut fast_time, mut ref_time) = (0.0, 0.0);
    for seed in 1..=5u64 {
        let (filter, batches) = estimator::bench::update_fixture(10_000, 10, 41);
        let mut config = *filter.config();
        config.kmeans_tolerance = tolerance;
        config.kmeans_iterations = passes;
        let mut f = ParticleFilter::new(config, seed).unwrap();
        let mut line = format!("seed {seed}:");
        for (k, batch) in batches.into_iter().enumerate() {
            if [0, 2, 5, 10, 20, 40].contains(&k) {
                let t = std::time::Instant::now();
                let fast = f.clustered_belief();
                fast_time += t.elapsed().as_secs_f64();
                let t = std::time::Instant::now();
                let reference = f.clustered_belief_reference(8);
                ref_time += t.elapsed().as_secs_f64();
                let r = wcss(&f, &fast) / wcss(&f, &reference);
                worst = worst.max(r);
                sum += r;
                count += 1;
                line += &format!(" {k}:{r:.4}({})", fast.centroids.len());
            }
            for o in batch {
                let _ = f.push_observation(o);
            }
            f.update((k as u64 + 1) * 500_000_000);
        }
        println!("{line}");
    }
    println!(
        "tolerance {tolerance} passes {passes}: mean ratio {:.4} worst {worst:.4}; mean time fast {:.2} ms reference {:.2} ms",
        sum / count as f64,
        fast_time * 1e3 / count as f64,
        ref_time * 1e3 / count as f64
    );
}
