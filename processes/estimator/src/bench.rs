//! The figures, measured with `std::time::Instant` (for `demait bench estimator --json`).
//!
//! Conditions: whatever else runs on the machine (medians are quoted to resist noise). The
//! update figure is one full `update` (eq 12 over 10 observations, eq 3, estimate, ESS,
//! resampling when due, eq 7 prediction, LLEs) of a 10,000-particle filter, in a rayon pool of
//! 1 and of 2 threads. The k-means figures, 10,000 particles → 100 clusters on the belief after
//! 20 updates: `kmeans_10k_to_100` is what the stage runs (`ParticleFilter::clustered_belief`),
//! `kmeans_reference_10k_to_100` the plain double-precision reference with 8 Lloyd passes
//! (`clustered_belief_reference(8)`, i.e. `kmeans::weighted_kmeans_reference`).

use std::time::Instant;

use serde_json::json;

use crate::config::Config;
use crate::filter::ParticleFilter;
use crate::scenario;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    if v.is_empty() {
        return f64::NAN;
    }
    v[v.len() / 2]
}

/// A 10,000-particle filter and a stream of 10-observation batches from a ring around the truth.
pub fn update_fixture(particles: usize, observations: usize, steps: usize) -> (ParticleFilter, Vec<Vec<crate::Observation>>) {
    let config = Config { particle_count: particles, ..Config::default() };
    let sensors = scenario::ring([25.0, 25.0], 4.0, 2.5, observations);
    let batches = scenario::ring_observations(&scenario::PAPER_TRUTH, &config.plume, &sensors, steps, 2.0, None, 11);
    let filter = ParticleFilter::new(config, 1).unwrap_or_else(|_| unreachable_config());
    (filter, batches)
}

fn unreachable_config() -> ParticleFilter {
    // Config::default() with a valid particle count always validates.
    panic!("default configuration rejected")
}

/// Median time of one update (ms) over `reps` updates in a pool of `threads` threads.
pub fn time_update(threads: usize, reps: usize) -> f64 {
    let pool = match rayon::ThreadPoolBuilder::new().num_threads(threads).build() {
        Ok(p) => p,
        Err(_) => return f64::NAN,
    };
    pool.install(|| {
        let (mut filter, batches) = update_fixture(10_000, 10, reps + 5);
        let mut times = Vec::with_capacity(reps);
        for (k, batch) in batches.into_iter().enumerate() {
            for o in batch {
                let _ = filter.push_observation(o);
            }
            let t = Instant::now();
            let out = filter.update((k as u64 + 1) * 500_000_000);
            let dt = t.elapsed().as_secs_f64() * 1e3;
            std::hint::black_box(out);
            if k >= 5 {
                times.push(dt);
            }
        }
        median(times)
    })
}

/// Median time (ms) of k-means 10,000 → 100 on a belief after `updates` updates: the stage's
/// clustering, or (`reference`) the double-precision reference with 8 passes.
pub fn time_kmeans(threads: usize, reps: usize, updates: usize, reference: bool) -> f64 {
    let pool = match rayon::ThreadPoolBuilder::new().num_threads(threads).build() {
        Ok(p) => p,
        Err(_) => return f64::NAN,
    };
    pool.install(|| {
        let (mut filter, batches) = update_fixture(10_000, 10, updates);
        for (k, batch) in batches.into_iter().enumerate() {
            for o in batch {
                let _ = filter.push_observation(o);
            }
            filter.update((k as u64 + 1) * 500_000_000);
        }
        let mut times = Vec::with_capacity(reps);
        for _ in 0..reps {
            let t = Instant::now();
            if reference {
                std::hint::black_box(filter.clustered_belief_reference(8));
            } else {
                std::hint::black_box(filter.clustered_belief());
            }
            times.push(t.elapsed().as_secs_f64() * 1e3);
        }
        median(times)
    })
}

/// Median times (ms) of writing a 10,000-particle filter into a `Belief` message
/// (`belief_state::write_belief`, what the stage does into the loaned sample) and of restoring
/// it (`restore_from_belief`, once per restart).
pub fn time_belief_codec(reps: usize) -> (f64, f64) {
    let (mut filter, batches) = update_fixture(10_000, 10, 5);
    for (k, batch) in batches.into_iter().enumerate() {
        for o in batch {
            let _ = filter.push_observation(o);
        }
        filter.update((k as u64 + 1) * 500_000_000);
    }
    let mut belief = ipc_types::boxed_zeroed::<ipc_types::Belief>();
    let mut write = Vec::with_capacity(reps);
    let mut restore = Vec::with_capacity(reps);
    for _ in 0..reps {
        let t = Instant::now();
        let _ = crate::belief_state::write_belief(&filter, &mut belief);
        write.push(t.elapsed().as_secs_f64() * 1e3);
        std::hint::black_box(&belief);
        let t = Instant::now();
        let _ = std::hint::black_box(crate::belief_state::restore_from_belief(*filter.config(), &belief));
        restore.push(t.elapsed().as_secs_f64() * 1e3);
    }
    (median(write), median(restore))
}

/// Heap bytes held by a filter's state (particles, weights, per-particle log-likelihoods, queue)
/// plus the struct itself, and the size of its snapshot message.
pub fn state_bytes(filter: &ParticleFilter) -> (usize, usize) {
    let n = filter.particles().len();
    let heap = std::mem::size_of_val(filter.particles())
        + 2 * n * std::mem::size_of::<f64>()
        + crate::MAX_QUEUED_OBSERVATIONS * std::mem::size_of::<crate::Observation>()
        + crate::MAX_AGENTS * std::mem::size_of::<usize>();
    (heap + std::mem::size_of::<ParticleFilter>(), std::mem::size_of::<crate::FilterSnapshot>())
}

/// The figures as JSON; `quick` uses fewer repetitions (CI smoke run).
pub fn bench_json(quick: bool) -> serde_json::Value {
    let reps = if quick { 10 } else { 200 };
    let kmeans_reps = if quick { 3 } else { 50 };
    let one = time_update(1, reps);
    let two = time_update(2, reps);
    let km1 = time_kmeans(1, kmeans_reps, 20, false);
    let km2 = time_kmeans(2, kmeans_reps, 20, false);
    let ref1 = time_kmeans(1, kmeans_reps, 20, true);
    let ref2 = time_kmeans(2, kmeans_reps, 20, true);
    let (filter, _) = update_fixture(10_000, 10, 0);
    let (state, snapshot) = state_bytes(&filter);
    let (belief_write, belief_restore) = time_belief_codec(if quick { 10 } else { 100 });
    json!({
        "update_10k_x10_1thread.median_ms": one,
        "update_10k_x10_2threads.median_ms": two,
        "kmeans_10k_to_100_1thread.median_ms": km1,
        "kmeans_10k_to_100_2threads.median_ms": km2,
        "kmeans_reference_10k_to_100_1thread.median_ms": ref1,
        "kmeans_reference_10k_to_100_2threads.median_ms": ref2,
        "belief_write_10k.median_ms": belief_write,
        "belief_restore_10k.median_ms": belief_restore,
        "filter_state_10k.bytes": state,
        "snapshot_message.bytes": snapshot,
        "repetitions.update": reps,
        "repetitions.kmeans": kmeans_reps,
    })
}
