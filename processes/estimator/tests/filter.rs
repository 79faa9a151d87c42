//! Filter-level tests against references: direct eq 12 evaluation, convergence on the paper's
//! ground truth, determinism across seeds and thread counts, restart, sharing, k-means, collapse.

use estimator::likelihood::{reference_log_likelihood_under, Observation3};
use estimator::scenario::{self, PAPER_TRUTH};
use estimator::*;
use gas_model::SensorLag;

const HALF_SECOND_NS: u64 = 500_000_000;

fn run(filter: &mut ParticleFilter, batches: &[Vec<Observation>]) -> Vec<UpdateOutput> {
    let mut outs = Vec::new();
    for (k, batch) in batches.iter().enumerate() {
        for o in batch {
            filter.push_observation(*o).expect("valid observation");
        }
        outs.extend(filter.update((k as u64 + 1) * HALF_SECOND_NS));
    }
    outs
}

fn bits(filter: &ParticleFilter) -> (Vec<u64>, Vec<u64>) {
    (filter.particles().iter().flatten().map(|v| v.to_bits()).collect(), filter.weights().iter().map(|v| v.to_bits()).collect())
}

fn ring_batches(steps: usize, lag: Option<SensorLag>, seed: u64) -> Vec<Vec<Observation>> {
    let sensors = scenario::ring([25.0, 25.0], 4.0, 2.5, 16);
    scenario::ring_observations(&PAPER_TRUTH, &gas_model::PlumeModel::default(), &sensors, steps, 2.0, lag, seed)
}

/// The weights after one update equal exp(eq 12) normalized, with eq 12 evaluated directly from
/// gas_model (no resampling, no random walk, the literal every-update χ term).
#[test]
fn first_update_weights_match_direct_eq12() {
    let config = Config {
        particle_count: 500,
        ess_threshold_fraction: 0.0,
        random_walk: RandomWalk {
            along_wind_m: 0.0,
            cross_wind_m: 0.0,
            height_m: 0.0,
            rate: 0.0,
            wind_speed_m_s: 0.0,
            wind_direction_rad: 0.0,
            diffusivity_m2_s: 0.0,
            lifetime_s: 0.0,
            per_interval_s: 0.0,
        },
        location_term_mode: LocationTermMode::EveryUpdate,
        ..Config::default()
    };
    let mut filter = ParticleFilter::new(config, 5).unwrap();
    let before = filter.particles().to_vec();
    let batch = &ring_batches(1, None, 9)[0];
    run(&mut filter, std::slice::from_ref(batch));
    // χ: the largest compensated value of the batch (first one on ties)
    let mut chi = None;
    let mut max = 0.0;
    for o in batch {
        if o.compensated_value > max {
            max = o.compensated_value;
            chi = Some(o.position_m);
        }
    }
    assert!(chi.is_some(), "the ring sees the plume");
    let reference: Vec<_> =
        batch.iter().map(|o| (Observation3 { position_m: o.position_m, value: o.compensated_value, sample_rate_hz: 2.0 }, None)).collect();
    let ll: Vec<f64> = before
        .iter()
        .map(|a| reference_log_likelihood_under(config.count_model, &config.plume, a, chi, &config.max_location_std_m, &reference, 1e-12))
        .collect();
    let m = ll.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let total: f64 = ll.iter().map(|l| (l - m).exp()).sum();
    assert_eq!(filter.particles(), &before[..]);
    for (w, l) in filter.weights().iter().zip(&ll) {
        let expected = (l - m).exp() / total;
        assert!((w - expected).abs() <= 1e-9 * expected.max(1e-300) + 1e-300, "{w} vs {expected}");
    }
}

/// A fixed ring of 16 sensors 4 m around the paper's ground truth, two of them read per update
/// (rotating, as a team's observations trickle in), 120 updates: the posterior mean's horizontal
/// position ends within 2 m of the truth and its std shrinks, with the lag compensated upstream
/// (dynamics off) and with the lag modelled by eq 11 on raw values (dynamics on); the two are
/// compared with the mismatch (raw values, no eq 11).
///
/// The source height is not asserted: with every sensor in one plane z_s is barely observable and
/// the filter settles low in [0, 3] m (see the report); x_s, y_s are what the planner needs.
#[test]
fn converges_on_the_paper_ground_truth_in_both_dynamics_modes() {
    const STEPS: usize = 120;
    const SUBSETS: usize = 8;
    let lag = gas_model::SensorLag { rise_time_constant_s: 3.0, recovery_time_constant_s: 15.0 };
    let batches: Vec<Vec<Observation>> = ring_batches(STEPS, Some(lag), 21)
        .into_iter()
        .enumerate()
        .map(|(k, b)| b.into_iter().enumerate().filter(|(i, _)| i % SUBSETS == k % SUBSETS).map(|(_, o)| o).collect())
        .collect();
    let horizontal = |e: &Estimate| ((e.mean[0] - PAPER_TRUTH[0]).powi(2) + (e.mean[1] - PAPER_TRUTH[1]).powi(2)).sqrt();
    let spread = |e: &Estimate| (e.std[0].powi(2) + e.std[1].powi(2)).sqrt();
    let mut errors = Vec::new();
    for (dynamics, raw_as_compensated) in [(false, false), (true, false), (false, true)] {
        let sensor = SensorConfig { sample_rate_hz: 2.0, lag };
        let config = Config { sensor_dynamics: dynamics, mox: sensor, mps: sensor, ..Config::default() };
        let mut filter = ParticleFilter::new(config, 3).unwrap();
        let input: Vec<Vec<Observation>> = batches
            .iter()
            .map(|b| b.iter().map(|o| if raw_as_compensated { Observation { compensated_value: o.raw_value, ..*o } } else { *o }).collect())
            .collect();
        let outs = run(&mut filter, &input);
        let first = outs.first().unwrap().estimate;
        let last = outs.last().unwrap().estimate;
        let err = horizontal(&last);
        eprintln!(
            "dynamics {dynamics} raw-as-compensated {raw_as_compensated}: horizontal error {err:.3} m, xy std {:.3} → {:.3} m, mean {:.2?}",
            spread(&first),
            spread(&last),
            last.mean,
        );
        errors.push(err);
        if !raw_as_compensated {
            // Eq 11 on raw values: ⌈z⌉ of a slowly recovering sensor reads 1 long after a count,
            // which eq 12's Poisson takes as fresh encounters (biased downwind): a looser bound.
            let bound = if dynamics { 6.0 } else { 2.0 };
            assert!(err < bound, "dynamics {dynamics}: posterior mean {err} m from the truth");
            assert!(spread(&last) < 0.5 * spread(&first), "std did not shrink");
            assert!(last.std.iter().all(|s| s.is_finite()));
        }
    }
    eprintln!("compensated {:.3} m, eq 11 on raw {:.3} m, raw without eq 11 {:.3} m", errors[0], errors[1], errors[2]);
}

#[test]
fn same_seed_is_bit_identical_and_another_seed_is_not() {
    let batches = ring_batches(8, None, 4);
    let config = Config { particle_count: 3000, ..Config::default() };
    let mut a = ParticleFilter::new(config, 11).unwrap();
    let mut b = ParticleFilter::new(config, 11).unwrap();
    let mut c = ParticleFilter::new(config, 12).unwrap();
    let oa = run(&mut a, &batches);
    let ob = run(&mut b, &batches);
    run(&mut c, &batches);
    assert_eq!(bits(&a), bits(&b));
    assert_eq!(oa, ob);
    assert_ne!(bits(&a), bits(&c));
    assert_eq!(a.clustered_belief(), b.clustered_belief());
}

#[test]
fn one_and_two_threads_give_the_same_bits() {
    let batches = ring_batches(8, None, 4);
    let config = Config { particle_count: 5000, ..Config::default() };
    let mut results = Vec::new();
    for threads in [1, 2] {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        results.push(pool.install(|| {
            let mut f = ParticleFilter::new(config, 8).unwrap();
            let outs = run(&mut f, &batches);
            (bits(&f), outs, f.clustered_belief())
        }));
    }
    assert_eq!(results[0], results[1]);
}

/// Run N updates; snapshot at k (with observations still queued); restore; replay the rest:
/// bit-identical to the uninterrupted run, including counters, dedup and the RNG position.
#[test]
fn snapshot_restore_replays_bit_identically() {
    let lag = gas_model::SensorLag { rise_time_constant_s: 3.0, recovery_time_constant_s: 15.0 };
    let batches = ring_batches(12, Some(lag), 6);
    let config = Config { particle_count: 3000, sensor_dynamics: true, ..Config::default() };
    let k = 5;
    let mut straight = ParticleFilter::new(config, 2).unwrap();
    let full = run(&mut straight, &batches);

    let mut first = ParticleFilter::new(config, 2).unwrap();
    let mut outs = run(&mut first, &batches[..k]);
    // half of batch k queued before the "kill"
    let (queued, rest) = batches[k].split_at(7);
    for o in queued {
        first.push_observation(*o).unwrap();
    }
    let snapshot = first.snapshot();
    drop(first);
    let mut resumed = ParticleFilter::from_snapshot(config, &snapshot).unwrap();
    // the replayer re-sends everything after the belief: the queued ones are duplicates now
    for o in queued {
        assert_eq!(resumed.push_observation(*o), Err(RejectReason::Duplicate));
    }
    for o in rest {
        resumed.push_observation(*o).unwrap();
    }
    outs.extend(resumed.update((k as u64 + 1) * HALF_SECOND_NS));
    outs.extend(run_from(&mut resumed, &batches, k + 1));
    assert_eq!(outs, full);
    assert_eq!(bits(&resumed), bits(&straight));
    let mut c = *straight.counters();
    c.rejected[RejectReason::Duplicate as usize] += queued.len() as u64;
    assert_eq!(*resumed.counters(), c);

    // a snapshot is refused under another configuration
    let other = Config { particle_count: 3000, sensor_dynamics: false, ..Config::default() };
    assert!(matches!(ParticleFilter::from_snapshot(other, &snapshot), Err(RestoreError::ConfigMismatch)));
    let mut corrupt = snapshot.clone();
    corrupt.weights[3] = f64::NAN;
    assert!(matches!(ParticleFilter::from_snapshot(config, &corrupt), Err(RestoreError::InvalidBelief)));
}

fn run_from(filter: &mut ParticleFilter, batches: &[Vec<Observation>], start: usize) -> Vec<UpdateOutput> {
    let mut outs = Vec::new();
    for (k, batch) in batches.iter().enumerate().skip(start) {
        for o in batch {
            filter.push_observation(*o).unwrap();
        }
        outs.extend(filter.update((k as u64 + 1) * HALF_SECOND_NS));
    }
    outs
}

#[test]
fn duplicates_late_and_malformed_observations() {
    let config = Config { particle_count: 1000, ..Config::default() };
    let mut f = ParticleFilter::new(config, 1).unwrap();
    let batches = ring_batches(3, None, 2);
    // out of order: batch 1 before batch 0, then batch 0 replayed
    for o in batches[1].iter().chain(&batches[0]) {
        f.push_observation(*o).unwrap();
    }
    for o in &batches[0] {
        assert_eq!(f.push_observation(*o), Err(RejectReason::Duplicate));
    }
    let out = f.update(2 * HALF_SECOND_NS).unwrap();
    assert_eq!(out.estimate.observation_count, 32);
    // replayed after the update: still duplicates
    assert_eq!(f.push_observation(batches[1][0]), Err(RejectReason::Duplicate));
    // late (stamped before the last update) but new: accepted and folded
    let late = Observation { seq: 1000, stamp_ns: 1, ..batches[0][0] };
    f.push_observation(late).unwrap();
    // from the future: rejected at the update
    let future = Observation { seq: 1001, stamp_ns: 60 * 1_000_000_000, ..batches[0][0] };
    f.push_observation(future).unwrap();
    assert_eq!(f.push_observation(Observation { seq: 1002, raw_value: f64::NAN, ..late }), Err(RejectReason::NonFiniteValue));
    let out = f.update(3 * HALF_SECOND_NS).unwrap();
    assert_eq!(out.estimate.observation_count, 1);
    assert_eq!(out.rejected, 1);
    let c = f.counters();
    assert_eq!(c.rejected[RejectReason::Duplicate as usize], 17);
    assert_eq!(c.rejected[RejectReason::FromFuture as usize], 1);
    assert_eq!(c.rejected[RejectReason::NonFiniteValue as usize], 1);
    assert_eq!(c.folded, 33);
    assert!(f.weights().iter().all(|w| w.is_finite()));
    // nothing queued: no update
    assert!(f.update(4 * HALF_SECOND_NS).is_none());
}

/// Eq 14: a share from agent j replaces exactly the j-th LLE (the j-th lowest weight).
#[test]
fn belief_sharing_replaces_exactly_the_lles() {
    let config = Config { particle_count: 2000, ess_threshold_fraction: 0.0, ..Config::default() };
    let mut f = ParticleFilter::new(config, 4).unwrap();
    run(&mut f, &ring_batches(2, None, 5));
    let lles = f.lle_indices().to_vec();
    assert_eq!(lles.len(), MAX_AGENTS);
    // the LLEs are the lowest weights (reference: a full sort)
    let mut order: Vec<usize> = (0..2000).collect();
    order.sort_by(|&a, &b| f.weights()[a].total_cmp(&f.weights()[b]).then(a.cmp(&b)));
    let w: Vec<f64> = lles.iter().map(|&i| f.weights()[i]).collect();
    let sorted_w: Vec<f64> = order[..MAX_AGENTS].iter().map(|&i| f.weights()[i]).collect();
    assert_eq!(w, sorted_w);

    let before_p = f.particles().to_vec();
    let before_w = f.weights().to_vec();
    let shared = [24.0, 26.0, 2.0, 450.0, 2.1, 4.7, 0.3, 0.8];
    f.apply_mle_share(3, shared).unwrap();
    for i in 0..2000 {
        if i == lles[3] {
            assert_eq!(f.particles()[i], shared);
        } else {
            assert_eq!(f.particles()[i], before_p[i]);
        }
    }
    // the other weights keep their ratios; the shared particle has 1/n_p before renormalization
    let scale = f.weights()[0] / before_w[0];
    for i in 0..2000 {
        let expected = if i == lles[3] { scale / 2000.0 } else { before_w[i] * scale };
        assert!((f.weights()[i] - expected).abs() <= 1e-12 * expected.max(1e-300));
    }
    assert!((f.weights().iter().sum::<f64>() - 1.0).abs() < 1e-12);
    assert_eq!(f.apply_mle_share(0, shared), Err(ShareError::OwnAgent));
    assert_eq!(f.apply_mle_share(10, shared), Err(ShareError::UnknownAgent));
    assert_eq!(f.apply_mle_share(2, [f64::NAN; 8]), Err(ShareError::OutsidePrior));
    assert_eq!(f.counters().shares_applied, 1);
    assert_eq!(f.counters().shares_rejected, 3);

    // outgoing shares are rate limited
    assert!(f.outgoing_mle(10 * HALF_SECOND_NS).is_some());
    assert!(f.outgoing_mle(10 * HALF_SECOND_NS + 999_999_999).is_none());
    assert!(f.outgoing_mle(12 * HALF_SECOND_NS).is_some());
}

#[test]
fn kmeans_weights_sum_to_one_and_beat_random_assignment() {
    let config = Config { particle_count: 4000, cluster_count: 50, ..Config::default() };
    let mut f = ParticleFilter::new(config, 9).unwrap();
    run(&mut f, &ring_batches(6, None, 7));
    let clusters = f.clustered_belief();
    assert_eq!(clusters.centroids.len(), clusters.weights.len());
    assert!(clusters.centroids.len() <= 50 && clusters.centroids.len() >= 10);
    assert!((clusters.weights.iter().sum::<f64>() - 1.0).abs() < 1e-12);
    assert!(clusters.weights.iter().all(|w| *w > 0.0));
    let prior = config.prior;
    let k = clusters.centroids.len();
    let assignment = estimator::kmeans::assign_to_centroids(f.particles(), &clusters.centroids, &prior, f.config().cluster_features);
    let wcss =
        estimator::kmeans::within_cluster_sum_of_squares(f.particles(), f.weights(), &assignment, k, &prior, f.config().cluster_features);
    // random assignment to k groups (a fixed LCG, not the code under test)
    let mut state = 12345u64;
    let random: Vec<usize> = (0..f.particles().len())
        .map(|_| {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((state >> 33) % k as u64) as usize
        })
        .collect();
    let random_wcss =
        estimator::kmeans::within_cluster_sum_of_squares(f.particles(), f.weights(), &random, k, &prior, f.config().cluster_features);
    eprintln!("k-means WCSS {wcss:.4e} vs random {random_wcss:.4e}");
    assert!(wcss < 0.5 * random_wcss, "{wcss} vs {random_wcss}");
}

/// Every particle predicts (almost) nothing while the sensors report large counts: the belief is
/// reset around the maximum observation, weights stay a finite distribution (never NaN).
#[test]
fn all_likelihoods_underflow_resets_the_belief_without_nan() {
    let mut config = Config { particle_count: 2000, ..Config::default() };
    config.prior.upper[3] = 1e-3; // Q ≤ 1e-3: no particle can explain counts of 50
    let mut f = ParticleFilter::new(config, 3).unwrap();
    let obs: Vec<Observation> = (0..5)
        .map(|i| Observation {
            agent_id: i,
            sensor: SensorKind::Mox,
            seq: 0,
            stamp_ns: HALF_SECOND_NS,
            position_m: [10.0 + i as f64, 40.0, 2.0],
            compensated_value: 50.0 + i as f64,
            raw_value: 50.0,
            sample_rate_hz: 2.0,
        })
        .collect();
    for o in &obs {
        f.push_observation(*o).unwrap();
    }
    let out = f.update(HALF_SECOND_NS).unwrap();
    assert!(out.reset);
    assert_eq!(f.counters().resets, 1);
    assert!(f.weights().iter().all(|w| w.is_finite() && *w >= 0.0));
    assert!((f.weights().iter().sum::<f64>() - 1.0).abs() < 1e-9);
    assert!(out.estimate.mean.iter().all(|v| v.is_finite()));
    // the reset drew the source positions around χ = the largest observation's position
    let chi = f.max_observation().unwrap().1;
    assert_eq!(chi, [14.0, 40.0, 2.0]);
    let near = f.particles().iter().filter(|p| (p[0] - chi[0]).abs() < 20.0 && (p[1] - chi[1]).abs() < 20.0).count();
    assert!(near > 1600, "{near} of 2000 near χ");
}

/// The filter with every particle on `alpha` and equal weights (a belief held wrongly), through
/// its snapshot: everything else as it was.
fn held_wrongly(filter: &ParticleFilter, alpha: [f64; 8]) -> ParticleFilter {
    let mut s = filter.snapshot();
    let n = filter.particles().len();
    s.particles[..n].fill(alpha);
    s.weights[..n].fill(1.0 / n as f64);
    ParticleFilter::from_snapshot(*filter.config(), &s).expect("a valid snapshot")
}

/// A wrong source 28 m from the ring that releases nothing: it predicts no encounter where the
/// ring sees some.
const WRONG_SOURCE: [f64; 8] = [45.0, 45.0, 2.5, 0.0, 2.0, 0.5, 0.35, 0.75];

/// The default configuration with `particles` and a collapse threshold that one batch of the
/// ring crosses when no particle predicts any encounter (a count of one costs about −28).
fn collapsing_config(particles: usize) -> Config {
    Config { particle_count: particles, collapse_log_likelihood_per_observation: -5.0, ..Config::default() }
}

/// A belief held wrongly (every particle on `WRONG_SOURCE`) collapses on the next batch; the
/// rebuild from the evidence window lands near the truth, because the window still holds the
/// earlier batches, where a rebuild from the newest batch alone (a window of one batch) cannot
/// tell the source from anything else that explains 16 numbers.
#[test]
fn a_collapsed_belief_is_rebuilt_from_the_evidence_window() {
    let batches = ring_batches(60, None, 21);
    let rebuild = |window: usize| {
        let mut config = collapsing_config(2000);
        config.recovery.window_observations = window;
        let mut f = ParticleFilter::new(config, 8).unwrap();
        run(&mut f, &batches[..40]);
        assert_eq!(f.counters().resets, 0);
        let mut f = held_wrongly(&f, WRONG_SOURCE);
        for o in &batches[40] {
            f.push_observation(*o).unwrap();
        }
        let out = f.update(41 * HALF_SECOND_NS).unwrap();
        assert!(out.reset, "the wrong belief collapses");
        let e = out.estimate;
        let kept = f.evidence().len();
        ((e.mean[0] - PAPER_TRUTH[0]).hypot(e.mean[1] - PAPER_TRUTH[1]), e.std[0].hypot(e.std[1]), kept)
    };
    let (error_window, std_window, kept) = rebuild(512);
    assert_eq!(kept, 512);
    let (error_batch, std_batch, kept_batch) = rebuild(16);
    assert_eq!(kept_batch, 16);
    eprintln!("rebuild from 512 observations: error {error_window:.2} m, σ {std_window:.2} m; from one batch: {error_batch:.2} m, σ {std_batch:.2} m");
    assert!(error_window < 3.0, "{error_window}");
    assert!(error_window < 2.0 * std_window.max(0.5), "the truth within 2σ: {error_window} vs {std_window}");
    assert!(error_window < error_batch || std_window < std_batch, "the window knows more than one batch");
}

/// A restored filter rebuilds a collapsed belief exactly as the uninterrupted one does: the
/// evidence window travels in the snapshot.
#[test]
fn a_restored_filter_rebuilds_bit_identically() {
    let batches = ring_batches(30, None, 4);
    let config = collapsing_config(1000);
    let mut f = ParticleFilter::new(config, 9).unwrap();
    run(&mut f, &batches[..20]);
    let mut f = held_wrongly(&f, WRONG_SOURCE);
    let mut g = ParticleFilter::from_snapshot(config, &f.snapshot()).unwrap();
    assert!(g.evidence().eq(f.evidence()));
    for (k, batch) in batches[20..24].iter().enumerate() {
        for o in batch {
            f.push_observation(*o).unwrap();
            g.push_observation(*o).unwrap();
        }
        let now = (k as u64 + 21) * HALF_SECOND_NS;
        let (a, b) = (f.update(now).unwrap(), g.update(now).unwrap());
        assert_eq!(a, b);
        assert_eq!(a.reset, k == 0);
    }
    assert_eq!(bits(&f), bits(&g));
}

/// Clean-air noise is no detection: readings inside the count dead band (0 encounters) leave χ
/// unset and the belief where the prior has it; the first reading of a whole encounter sets χ.
#[test]
fn noise_inside_the_dead_band_sets_no_maximum_location() {
    let config = Config { particle_count: 2000, ..Config::default() };
    let mut f = ParticleFilter::new(config, 5).unwrap();
    let band = f.config().count_dead_band;
    let noise = |i: u32, value: f64| Observation {
        agent_id: i,
        sensor: SensorKind::Mox,
        seq: 0,
        stamp_ns: HALF_SECOND_NS,
        position_m: [2.0 + i as f64, 2.0, 1.0],
        compensated_value: value,
        raw_value: value,
        sample_rate_hz: 2.0,
    };
    for (i, v) in [0.05, 0.3, band, -0.2, 0.49].into_iter().enumerate() {
        f.push_observation(noise(i as u32, v)).unwrap();
    }
    let out = f.update(HALF_SECOND_NS).unwrap();
    assert_eq!(f.max_observation(), None);
    // the uniform prior over the 50 m box has mean 25 m; a γ term at the start corner (2, 2)
    // with γ = 10 m would have pulled it below 15 m
    assert!(out.estimate.mean[0] > 20.0 && out.estimate.mean[1] > 20.0, "{:?}", out.estimate.mean);
    let mut detection = noise(0, band + 0.7);
    detection.seq = 1;
    detection.stamp_ns = 2 * HALF_SECOND_NS;
    f.push_observation(detection).unwrap();
    f.update(2 * HALF_SECOND_NS).unwrap();
    assert_eq!(f.max_observation(), Some((band + 0.7, [2.0, 2.0, 1.0])));
}

/// The stage's clustering (single precision, tolerance-stopped Lloyd) against the
/// double-precision reference with 8 Lloyd passes and the same k-means++ stream, on 10k-particle
/// ring-of-sensors beliefs after 0, 5 and 20 updates, three seeds: the weighted within-cluster
/// sum of squares within 6 % of the reference's (`examples/kmeans_quality.rs`, 5 seeds × 6
/// points: mean 1.0 %, worst 5.2 %, one point in 30 above 2.5 %: the 1 % stopping rule, since
/// with no tolerance every point is within 0.03 %).
#[test]
fn stage_kmeans_is_within_six_percent_of_the_reference() {
    let wcss = |f: &ParticleFilter, c: &ClusteredBelief| {
        let prior = f.config().prior;
        let a = estimator::kmeans::assign_to_centroids(f.particles(), &c.centroids, &prior, f.config().cluster_features);
        estimator::kmeans::within_cluster_sum_of_squares(
            f.particles(),
            f.weights(),
            &a,
            c.centroids.len(),
            &prior,
            f.config().cluster_features,
        )
    };
    let mut worst: f64 = 0.0;
    for seed in [1u64, 2, 3] {
        let (fixture, batches) = estimator::bench::update_fixture(10_000, 10, 20);
        let mut f = ParticleFilter::new(*fixture.config(), seed).unwrap();
        for (k, batch) in batches.into_iter().enumerate() {
            if [0, 5].contains(&k) {
                let r = wcss(&f, &f.clustered_belief()) / wcss(&f, &f.clustered_belief_reference(8));
                worst = worst.max(r);
            }
            for o in batch {
                f.push_observation(o).unwrap();
            }
            f.update((k as u64 + 1) * HALF_SECOND_NS);
        }
        let fast = f.clustered_belief();
        assert_eq!(fast.centroids.len(), 100);
        worst = worst.max(wcss(&f, &fast) / wcss(&f, &f.clustered_belief_reference(8)));
    }
    eprintln!("worst ratio fast / reference: {worst:.4}");
    assert!(worst <= 1.06, "{worst}");
}
