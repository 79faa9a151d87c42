//! Criterion benches: one update (10k particles × 10 observations) and k-means 10k → 100.
use criterion::{criterion_group, criterion_main, Criterion};
use estimator::bench::update_fixture;

fn update(c: &mut Criterion) {
    for threads in [1, 2] {
        let Ok(pool) = rayon::ThreadPoolBuilder::new().num_threads(threads).build() else { return };
        let (filter, batches) = update_fixture(10_000, 10, 50);
        c.bench_function(&format!("update_10k_x10_{threads}thread"), |b| {
            pool.install(|| {
                let mut f = filter.clone();
                let mut k = 0usize;
                b.iter(|| {
                    for o in &batches[k % batches.len()] {
                        let mut o = *o;
                        o.seq += (k / batches.len() * 1000) as u64;
                        let _ = f.push_observation(o);
                    }
                    k += 1;
                    f.update(k as u64 * 500_000_000)
                })
            })
        });
    }
}

fn kmeans(c: &mut Criterion) {
    let (mut filter, batches) = update_fixture(10_000, 10, 20);
    for (k, batch) in batches.into_iter().enumerate() {
        for o in batch {
            let _ = filter.push_observation(o);
        }
        filter.update((k as u64 + 1) * 500_000_000);
    }
    for threads in [1, 2] {
        let Ok(pool) = rayon::ThreadPoolBuilder::new().num_threads(threads).build() else { return };
        c.bench_function(&format!("kmeans_10k_to_100_{threads}thread"), |b| pool.install(|| b.iter(|| filter.clustered_belief())));
        c.bench_function(&format!("kmeans_reference_10k_to_100_{threads}thread"), |b| {
            pool.install(|| b.iter(|| filter.clustered_belief_reference(8)))
        });
    }
}

criterion_group!(benches, update, kmeans);
criterion_main!(benches);
