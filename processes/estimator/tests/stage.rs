//! The estimator stage in-process (`runtime::memory::InProcess`): a fake measurement producer
//! around the paper's ground truth, convergence, determinism, output rates and headers, and a
//! restart from the published belief that continues bit-identically.

use estimator::scenario::{self, PAPER_TRUTH};
use estimator::stage::{EstimatorStage, StageConfig};
use estimator::{Config, Observation, SensorKind};
use ipc_types::*;
use runtime::memory::InProcess;
use runtime::{Context, Output, PortDeclarations, Stage, StageError};

const AGENT: u32 = 0;
const PERIOD_NS: u64 = 500_000_000;
const STEPS: usize = 120;

/// Converts a scenario observation into the message sensor ingest / the radio would publish.
pub fn measurement(o: &Observation, m: &mut Measurement) {
    m.header.agent = o.agent_id;
    m.header.seq = o.seq;
    m.header.stamp_ns = o.stamp_ns;
    m.header.origin_ns = o.stamp_ns;
    m.sensor_kind = match o.sensor {
        SensorKind::Mox => ipc_types::SensorKind::Mox.code(),
        SensorKind::Mps => ipc_types::SensorKind::Mps.code(),
    };
    m.flags = MEASUREMENT_COMPENSATED;
    m.position_m = o.position_m;
    m.value = o.compensated_value;
    m.raw_value = o.raw_value;
    m.sample_rate_hz = o.sample_rate_hz;
}

/// The ring of sensors of the filter's convergence test (16 sensors, 4 m around the source,
/// 2 sensors per step), as batches of observations stamped k · 0.5 s.
fn batches() -> Vec<Vec<Observation>> {
    let sensors = scenario::ring([25.0, 25.0], 4.0, 2.5, 16);
    let all = scenario::ring_observations(&PAPER_TRUTH, &gas_model::PlumeModel::default(), &sensors, STEPS, 2.0, None, 21);
    all.into_iter().enumerate().map(|(k, b)| b.into_iter().enumerate().filter(|(i, _)| i % 8 == k % 8).map(|(_, o)| o).collect()).collect()
}

/// Publishes batch k at its stamp: this robot's sensors on `measurement`, the others on
/// `team_measurement` (as the radio gateway would). `skip_until` replays nothing before it.
struct Producer {
    own: Output<MeasurementTopic>,
    team: Output<TeamMeasurementTopic>,
    batches: Vec<Vec<Observation>>,
    next: usize,
}

impl Producer {
    fn new(batches: Vec<Vec<Observation>>, ports: &mut PortDeclarations) -> Self {
        Self { own: ports.output(AGENT), team: ports.output(AGENT), batches, next: 0 }
    }
    fn stamp(&self, k: usize) -> u64 {
        self.batches.get(k).and_then(|b| b.first()).map_or(u64::MAX, |o| o.stamp_ns)
    }
}

impl Stage for Producer {
    fn kind(&self) -> StageKind {
        StageKind::Test
    }
    fn step(&mut self, ctx: &mut dyn Context) -> Result<(), StageError> {
        while self.next < self.batches.len() && self.stamp(self.next) <= ctx.now_ns() {
            for o in self.batches[self.next].clone() {
                if o.agent_id == AGENT {
                    ctx.publish(self.own, |m| measurement(&o, m))?;
                } else {
                    ctx.publish(self.team, |m| measurement(&o, m))?;
                }
            }
            self.next += 1;
        }
        Ok(())
    }
    fn next_wakeup_ns(&self) -> Option<u64> {
        (self.next < self.batches.len()).then(|| self.stamp(self.next))
    }
}

/// Publishes one message once, at its first activation (a belief keeper, a teammate's share).
struct Once<T: Topic> {
    out: Output<T>,
    message: Option<Box<T::Msg>>,
}

impl<T: Topic> Stage for Once<T> {
    fn kind(&self) -> StageKind {
        StageKind::Test
    }
    fn step(&mut self, ctx: &mut dyn Context) -> Result<(), StageError> {
        if let Some(m) = self.message.take() {
            ctx.publish(self.out, |out| *out = *m)?;
        }
        Ok(())
    }
}

fn stage_config(particles: usize) -> StageConfig {
    StageConfig { filter: Config { particle_count: particles, ..Config::default() }, ..StageConfig::default() }
}

/// Everything the estimator published over one run.
#[derive(Default)]
struct Outputs {
    estimates: Vec<Estimate>,
    clustered: Vec<(Header, u32, f64)>,
    beliefs: Vec<Header>,
    last_belief: Option<Box<Belief>>,
    shares: Vec<MleShare>,
    /// The stage's `observations_accepted` and `observations_folded` counters at the end.
    accepted: u64,
    folded: u64,
}

fn run(config: StageConfig, seed: u64, steps: usize) -> Outputs {
    let mut host = InProcess::new();
    let mut ports = PortDeclarations::new();
    let producer = Producer::new(batches()[..steps].to_vec(), &mut ports);
    host.add(Box::new(producer), ports, 0);
    let mut ports = PortDeclarations::new();
    let stage = EstimatorStage::new(config, AGENT, Some(seed), &mut ports).unwrap();
    host.add(Box::new(stage), ports, 0);
    let mut estimates = host.probe::<EstimateTopic>(AGENT);
    let mut clustered = host.probe::<ClusteredBeliefTopic>(AGENT);
    let mut beliefs = host.probe::<BeliefTopic>(AGENT);
    let mut shares = host.probe::<MleOutTopic>(AGENT);
    let mut out = Outputs::default();
    // Lockstep at the sample period, then 3 s more for pending timers.
    let mut now = PERIOD_NS;
    let end = (steps as u64 + 8) * PERIOD_NS;
    while now <= end {
        let outcome = host.tick(now).unwrap();
        estimates.drain(|e| out.estimates.push(*e));
        clustered.drain(|c| out.clustered.push((c.header, c.cluster_count, c.weights[..c.cluster_count as usize].iter().sum())));
        beliefs.drain(|b| {
            out.beliefs.push(b.header);
            let mut copy = boxed_zeroed::<Belief>();
            (*copy).clone_from(b);
            out.last_belief = Some(copy);
        });
        shares.drain(|s| out.shares.push(*s));
        // the next tick: the next sample or the stage's own timer, whichever first
        now = outcome.next_wakeup_ns.map_or(now + PERIOD_NS, |w| w.max(now + 1)).min(now + PERIOD_NS);
    }
    if let Some(stage) = host.stages().nth(1) {
        stage.counters(&mut |name, v| match name {
            "observations_accepted" => out.accepted = v,
            "observations_folded" => out.folded = v,
            _ => {}
        });
    }
    out
}

fn horizontal_error(e: &Estimate) -> f64 {
    ((e.mean[0] - PAPER_TRUTH[0]).powi(2) + (e.mean[1] - PAPER_TRUTH[1]).powi(2)).sqrt()
}

/// (1) Fed the paper's ground truth through the message path, the stage's estimates converge:
/// posterior mean within 2 m, spread shrinking. Also checks the output contract: headers,
/// rates, counts.
#[test]
fn stage_converges_on_the_paper_ground_truth() {
    let config = stage_config(10_000);
    let clustered_interval_s = config.clustered_belief_min_interval_s;
    let out = run(config, 3, STEPS);
    let first = out.estimates.first().unwrap();
    let last = out.estimates.last().unwrap();
    let err = horizontal_error(last);
    let spread = |e: &Estimate| (e.std[0].powi(2) + e.std[1].powi(2)).sqrt();
    eprintln!(
        "{} estimates, horizontal error {err:.3} m, xy std {:.3} → {:.3} m, mean {:.2?}",
        out.estimates.len(),
        spread(first),
        spread(last),
        last.mean
    );
    assert!(err < 2.0, "posterior mean {err} m from the truth");
    assert!(spread(last) < 0.5 * spread(first));

    // one update per batch (the first batch waits out the restore window, then folds alone)
    assert_eq!(out.estimates.len(), STEPS);
    for (k, e) in out.estimates.iter().enumerate() {
        assert_eq!(e.header.agent, AGENT);
        assert_eq!(e.update_count as usize, k + 1);
        assert_eq!(e.header.seq, k as u64 + 1, "seq increments");
        assert_eq!(e.particle_count, 10_000);
        assert!(e.header.origin_ns <= e.header.stamp_ns, "origin after the update");
        assert!(e.effective_sample_size > 0.0 && e.effective_sample_size <= 10_000.0 + 1e-6);
    }
    // origin = the newest measurement folded: batch k is stamped (k + 1) · 0.5 s
    assert_eq!(out.estimates.last().unwrap().header.origin_ns, STEPS as u64 * PERIOD_NS);
    // belief after every update (default), clustered belief at most once per its interval
    assert_eq!(out.beliefs.len(), STEPS);
    let span_s = (STEPS as u64 + 8) as f64 * 0.5;
    let clustered = out.clustered.len() as f64;
    assert!(clustered <= span_s / clustered_interval_s + 1.0, "{clustered} clustered beliefs in {span_s} s");
    assert!(clustered >= STEPS as f64 * 0.5 / clustered_interval_s * 0.9, "{clustered} clustered beliefs");
    let interval_ns = (clustered_interval_s * 1e9) as u64;
    for pair in out.clustered.windows(2) {
        assert!(pair[1].0.sent_ns >= pair[0].0.sent_ns + interval_ns, "clustered beliefs closer than the interval");
    }
    for (h, count, sum) in &out.clustered {
        assert!(*count > 0 && *count <= 100);
        assert!((sum - 1.0).abs() < 1e-9, "cluster weights sum to {sum}");
        assert_eq!(h.agent, AGENT);
    }
    // the last clustered belief describes the last update (the timer published it)
    assert_eq!(out.clustered.last().unwrap().0.seq, STEPS as u64);
    // MLE shares: at most one per second, seq = shares sent
    assert!(!out.shares.is_empty());
    for (i, s) in out.shares.iter().enumerate() {
        assert_eq!(s.header.seq, i as u64 + 1);
        assert_eq!(s.header.agent, AGENT);
    }
    for pair in out.shares.windows(2) {
        assert!(pair[1].header.stamp_ns >= pair[0].header.stamp_ns + 1_000_000_000);
    }
    let b = out.last_belief.unwrap();
    assert_eq!(b.particle_count, 10_000);
    let total: f64 = b.weights[..10_000].iter().sum();
    assert!((total - 1.0).abs() < 1e-9);
}

/// Batched updates (`update_min_interval_s` = 2 s against a batch every 0.5 s): at most one update
/// per 2 s of simulated time, four batches in each, every accepted observation folded by the end,
/// and the same convergence as folding every batch at once. With 0 the stage folds each batch.
#[test]
fn batched_updates_fold_everything_at_the_interval() {
    let every = run(stage_config(10_000), 3, STEPS);
    let config = StageConfig { update_min_interval_s: 2.0, ..stage_config(10_000) };
    let batched = run(config, 3, STEPS);
    let distinct: usize = batches()[..STEPS].iter().map(Vec::len).sum();
    for out in [&every, &batched] {
        assert_eq!(out.accepted as usize, distinct);
        assert_eq!(out.folded as usize, distinct, "every observation folded once");
    }
    assert_eq!(every.estimates.len(), STEPS);
    // 60 s of batches (the first waits out the 0.5 s restore window): one update per 2 s
    let n = batched.estimates.len();
    assert!((STEPS / 4..=STEPS / 4 + 1).contains(&n), "{n} updates");
    for pair in batched.estimates.windows(2) {
        assert!(pair[1].header.stamp_ns >= pair[0].header.stamp_ns + 2_000_000_000, "updates closer than 2 s");
    }
    let (e_every, e_batched) = (horizontal_error(every.estimates.last().unwrap()), horizontal_error(batched.estimates.last().unwrap()));
    eprintln!("final horizontal error: every batch {e_every:.3} m, batched {e_batched:.3} m");
    assert!(e_batched < 2.0, "batched posterior mean {e_batched} m from the truth");
}

fn estimate_bits(out: &Outputs) -> Vec<Vec<u64>> {
    out.estimates
        .iter()
        .map(|e| {
            let mut v: Vec<u64> = e.mean.iter().chain(&e.std).chain(&e.mle).map(|x| x.to_bits()).collect();
            v.extend([e.effective_sample_size.to_bits(), e.update_count as u64, e.header.seq, e.header.stamp_ns, e.header.sent_ns]);
            v
        })
        .collect()
}

/// (3) Same seed → the identical Estimate sequence, bit for bit; another seed differs.
#[test]
fn same_seed_gives_identical_estimates() {
    let config = stage_config(2_000);
    let a = run(config, 8, 40);
    let b = run(config, 8, 40);
    let c = run(config, 9, 40);
    assert_eq!(a.estimates.len(), 40);
    assert_eq!(estimate_bits(&a), estimate_bits(&b));
    assert_ne!(estimate_bits(&a), estimate_bits(&c));
    let clustered = |o: &Outputs| o.clustered.iter().map(|c| (c.0, c.1, c.2.to_bits())).collect::<Vec<_>>();
    assert_eq!(clustered(&a), clustered(&b));
}

/// Restart in-process: an estimator rebuilt from the last published belief, fed the whole
/// measurement history again plus the rest of the stream, ends bit-identical to the one that was
/// never interrupted, with its update count continuing and every measurement folded once.
#[test]
fn restart_from_belief_continues_bit_identically() {
    let config = StageConfig { restore_window_s: 0.0, ..stage_config(2_000) };
    let steps = 40;
    let cut = 25;
    let full = run(config, 5, steps);
    let first_part = run(config, 5, cut);
    let belief = first_part.last_belief.unwrap();
    assert_eq!(belief.header.seq, cut as u64);

    let mut host = InProcess::new();
    let mut ports = PortDeclarations::new();
    let keeper = Once::<BeliefTopic> { out: ports.output(AGENT), message: Some(belief) };
    host.add(Box::new(keeper), ports, 0);
    let mut ports = PortDeclarations::new();
    let producer = Producer::new(batches()[..steps].to_vec(), &mut ports);
    host.add(Box::new(producer), ports, 0);
    let mut estimates = host.probe::<EstimateTopic>(AGENT);
    // The history up to the kill is on the services before the new instance attaches.
    host.tick(cut as u64 * PERIOD_NS).unwrap();
    let mut ports = PortDeclarations::new();
    let stage = EstimatorStage::new(config, AGENT, Some(5), &mut ports).unwrap();
    host.add(Box::new(stage), ports, 0);
    let mut now = cut as u64 * PERIOD_NS + 1;
    let mut after = Vec::new();
    let end = (steps as u64 + 8) * PERIOD_NS;
    while now <= end {
        let outcome = host.tick(now).unwrap();
        estimates.drain(|e| after.push(*e));
        now = outcome.next_wakeup_ns.map_or(now + PERIOD_NS, |w| w.max(now + 1)).min(now + PERIOD_NS);
    }
    let counts: Vec<u32> = after.iter().map(|e| e.update_count).collect();
    assert_eq!(counts.first(), Some(&(cut as u32 + 1)), "update count restarts: {counts:?}");
    let last_full = full.estimates.last().unwrap();
    let last_after = after.last().unwrap();
    assert_eq!(last_after.update_count, last_full.update_count);
    assert_eq!(
        (last_after.mean, last_after.std, last_after.mle, last_after.effective_sample_size.to_bits()),
        (last_full.mean, last_full.std, last_full.mle, last_full.effective_sample_size.to_bits())
    );
    let restored = host.stages().nth(2).unwrap();
    let mut folded = 0;
    let mut duplicates = 0;
    let mut restored_flag = 0;
    restored.counters(&mut |name, v| match name {
        "observations_folded" => folded = v,
        "duplicates" => duplicates = v,
        "restored" => restored_flag = v,
        _ => {}
    });
    let distinct: usize = batches()[..steps].iter().map(Vec::len).sum();
    let replayed: usize = batches()[..cut].iter().map(Vec::len).sum();
    assert_eq!(restored_flag, 1);
    assert_eq!(folded as usize, distinct, "every measurement folded exactly once");
    assert_eq!(duplicates as usize, replayed, "the replayed history was recognized");
}

/// MLE shares from teammates replace LLEs; the robot's own share (echoed back) is ignored.
#[test]
fn incoming_shares_apply_except_our_own() {
    let mut host = InProcess::new();
    let mut ports = PortDeclarations::new();
    let mut share = boxed_zeroed::<MleShare>();
    share.header.agent = 4;
    share.particle = PAPER_TRUTH;
    host.add(Box::new(Once::<MleInTopic> { out: ports.output(AGENT), message: Some(share) }), ports, 0);
    let mut ports = PortDeclarations::new();
    let mut own = boxed_zeroed::<MleShare>();
    own.header.agent = AGENT;
    own.particle = PAPER_TRUTH;
    host.add(Box::new(Once::<MleInTopic> { out: ports.output(AGENT), message: Some(own) }), ports, 0);
    let mut ports = PortDeclarations::new();
    let producer = Producer::new(batches()[..4].to_vec(), &mut ports);
    host.add(Box::new(producer), ports, 0);
    let mut ports = PortDeclarations::new();
    let stage = EstimatorStage::new(StageConfig { restore_window_s: 0.0, ..stage_config(500) }, AGENT, Some(1), &mut ports).unwrap();
    host.add(Box::new(stage), ports, 0);
    for k in 1..=6 {
        host.tick(k * PERIOD_NS).unwrap();
    }
    let mut applied = 0;
    let mut rejected = 0;
    host.stages().nth(3).unwrap().counters(&mut |name, v| match name {
        "shares_applied" => applied = v,
        "shares_rejected" => rejected = v,
        _ => {}
    });
    assert_eq!((applied, rejected), (1, 0));
}

/// Malformed measurements (unknown sensor code, NaN, far away) are counted, never folded.
#[test]
fn malformed_measurements_are_counted() {
    struct Bad(Output<MeasurementTopic>, bool);
    impl Stage for Bad {
        fn kind(&self) -> StageKind {
            StageKind::Test
        }
        fn step(&mut self, ctx: &mut dyn Context) -> Result<(), StageError> {
            if std::mem::replace(&mut self.1, true) {
                return Ok(());
            }
            let o = batches()[0][0];
            let cases: [fn(&mut Measurement); 4] =
                [|m| m.sensor_kind = 77, |m| m.value = f64::NAN, |m| m.position_m = [1e5, 0.0, 2.0], |m| m.sample_rate_hz = f64::INFINITY];
            for (i, mutate) in cases.iter().enumerate() {
                ctx.publish(self.0, |m| {
                    measurement(&o, m);
                    m.header.seq = i as u64;
                    mutate(m);
                })?;
            }
            Ok(())
        }
    }
    let mut host = InProcess::new();
    let mut ports = PortDeclarations::new();
    host.add(Box::new(Bad(ports.output(AGENT), false)), ports, 0);
    let mut ports = PortDeclarations::new();
    let stage = EstimatorStage::new(StageConfig { restore_window_s: 0.0, ..stage_config(500) }, AGENT, Some(1), &mut ports).unwrap();
    host.add(Box::new(stage), ports, 0);
    let mut estimates = host.probe::<EstimateTopic>(AGENT);
    for k in 1..=3 {
        host.tick(k * PERIOD_NS).unwrap();
    }
    let mut n = 0;
    estimates.drain(|_| n += 1);
    assert_eq!(n, 0, "nothing valid, nothing to publish");
    let mut c = std::collections::BTreeMap::new();
    host.stages().nth(1).unwrap().counters(&mut |name, v| {
        c.insert(name, v);
    });
    assert_eq!(c["observations_rejected"], 4);
    assert_eq!(c["observations_folded"], 0);
}
