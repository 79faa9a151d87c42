//! The estimator as a runtime stage: `Measurement`s in, `Belief` / `ClusteredBelief` /
//! `Estimate` / `MleShare` out (the adapter between `ipc_types` messages and the filter).
//!
//! One activation: take the robot's own and the team's measurements and the teammates' MLE
//! shares; apply the shares (eq 14: they replace the LLEs chosen at the end of the last update),
//! queue the observations and fold them as **one batch** (eq 12) — at once, or at most once per
//! `update_min_interval_s` (the paper's constant step Δ, section 2) — publish the `Estimate`, an
//! outgoing `MleShare` when the filter's rate limit allows, and the `Belief` and
//! `ClusteredBelief` when their rate limits allow (else a timer publishes them later).
//!
//! Restart: for `restore_window_s` after its first activation the stage holds its inputs back and
//! waits for the last `Belief` of its agent (from the service's history); if one arrives and
//! decodes under this configuration ([`crate::belief_state`]) the filter resumes from it. The
//! held measurements (which include the measurement services' replayed history) are then pushed:
//! those already folded before the kill are duplicates to the restored filter's per-source
//! sequence windows and are rejected, so nothing is counted twice; those that were not are
//! folded. Afterwards the stage drains and ignores its own `Belief` topic.
//!
//! Every output's `header.seq` is derived from the filter's counters (update count, shares
//! sent), which travel in the belief: sequence numbers continue across a restart.

use ipc_types::{
    BeliefTopic, ClusteredBeliefTopic, EstimateTopic, Measurement, MeasurementTopic, MleInTopic, MleOutTopic, StageKind,
    TeamMeasurementTopic, SOURCE_TERMS,
};
use runtime::{Context, Input, Output, PortDeclarations, Stage, StageError};
use serde::{Deserialize, Serialize};

use crate::belief_state::{self, MAX_QUEUE_IN_BELIEF};
use crate::config::{Config, ConfigError};
use crate::filter::{ParticleFilter, UpdateOutput};
use crate::observation::{Observation, RejectReason, SensorKind};
use crate::MAX_QUEUED_OBSERVATIONS;

/// The estimator stage's configuration: the filter's, plus publication rates and the restart
/// window.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StageConfig {
    /// The particle filter (see [`Config`]); `agent_id` is overridden by `--agent`, the seed by
    /// `--seed` when given.
    pub filter: Config,
    /// Minimum interval between two updates (s). 0 = fold whatever arrived at every activation
    /// (with a team's data that is 6–7 updates/s per robot of 1.3–1.4 observations each, measured
    /// in the 900 s mission). > 0 = observations queue in the filter and are folded as one batch
    /// when the interval has passed since the last update (the paper's constant Δ between steps,
    /// section 2), which divides the per-update work over all particles by the ratio of rates.
    /// The eq 7 random walk is applied per update, so a longer interval also diffuses the
    /// particles less per second unless `random_walk.per_interval_s` scales it to the interval
    /// (by default it does: the σ are per 0.15 s).
    /// Default 0.5 s, the MOX sample period: each update folds one own sample and what the team
    /// sent since (section 4.3). With f_p = 0.5 Hz it found as many leaks as every-arrival
    /// updates at f_p = 1 Hz in paired campaign A/Bs (100 against 99 of 100 trials of (a),
    /// 45 against 40 of 60 of (e)) for about half the CPU per trial (BENCHMARKS.md, "Why this
    /// default: f_p = 0.5 Hz"); 1 s batches lost 5 of 100 on (a) ("Why this default: the eq 7
    /// walk per 0.15 s").
    pub update_min_interval_s: f64,
    /// Minimum interval between two `ClusteredBelief` publications (s). 2 s: the waypoint
    /// optimizer replans at f_p = 0.5 Hz and reads only the newest clustered belief, while
    /// k-means is the costly part of the stage: 10k → 100 measured about 2.5–3× one 10k × 10
    /// update (`demait bench estimator`, `kmeans_10k_to_100` against `update_10k_x10`, same
    /// sitting). Clustering more often than the planner reads would be wasted work.
    pub clustered_belief_min_interval_s: f64,
    /// Minimum interval between two `Belief` publications (s). 0 = after every update: the
    /// belief is what a restarted estimator resumes from, and a belief older than the
    /// measurement services' history (512 own, 1024 team samples ≈ 2 min) would lose data.
    /// Writing 10k particles into the loaned sample measured 0.04 ms (`belief_write_10k`,
    /// same conditions), negligible next to the update.
    pub belief_min_interval_s: f64,
    /// After the first activation, inputs are held back this long (s) waiting for the last
    /// `Belief` to restore from. 0.5 s: in flight iceoryx2 hands history to a new subscriber only
    /// when the publisher next updates its connections, so the first activation (woken by a
    /// measurement) can run before the belief history is there; 0.5 s covers the supervisor's
    /// and sensor ingest's publication periods and delays a fresh start by one MPS half-period.
    /// 0 = look only at the first activation.
    pub restore_window_s: f64,
}

impl Default for StageConfig {
    fn default() -> Self {
        Self {
            filter: Config::default(),
            update_min_interval_s: 0.5,
            clustered_belief_min_interval_s: 2.0,
            belief_min_interval_s: 0.0,
            restore_window_s: 0.5,
        }
    }
}

/// Why the stage could not be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StageBuildError {
    /// The filter configuration is invalid.
    #[error(transparent)]
    Filter(#[from] ConfigError),
    /// A stage interval is negative or non-finite.
    #[error("{0} must be finite and non-negative")]
    Interval(&'static str),
    /// The agent id is not below MAX_AGENTS.
    #[error("agent {0} out of range")]
    Agent(u32),
}

/// The stage's own counters (the filter counts the rest).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct StageCounters {
    /// Measurements with an unknown sensor code (never reach the filter).
    pub unknown_sensor: u64,
    /// 1 when the filter was restored from a belief.
    pub restored: u64,
    /// Beliefs that could not be restored from (wrong config, bad bytes).
    pub restore_failed: u64,
    /// Updates forced in mid-step because the filter's queue was full.
    pub queue_full_updates: u64,
    /// Belief publications skipped (state did not fit).
    pub belief_skipped: u64,
    /// Clustered beliefs not computed because nothing reads them (in-process host only).
    pub clustered_skipped: u64,
}

/// Converts a `Measurement` into the filter's `Observation` (`None`: unknown sensor code).
/// Range and finiteness checks are the filter's.
pub fn observation_from(m: &Measurement) -> Option<Observation> {
    let sensor = match ipc_types::SensorKind::from_code(m.sensor_kind)? {
        ipc_types::SensorKind::Mox => SensorKind::Mox,
        ipc_types::SensorKind::Mps => SensorKind::Mps,
    };
    Some(Observation {
        agent_id: m.header.agent,
        sensor,
        seq: m.header.seq,
        stamp_ns: m.header.stamp_ns,
        position_m: m.position_m,
        compensated_value: m.value,
        raw_value: m.raw_value,
        sample_rate_hz: m.sample_rate_hz,
    })
}

fn interval_ns(s: f64) -> u64 {
    (s * 1e9) as u64
}

/// The estimator stage of one robot.
pub struct EstimatorStage {
    agent: u32,
    config: StageConfig,
    filter: ParticleFilter,
    measurement_in: Input<MeasurementTopic>,
    team_measurement_in: Input<TeamMeasurementTopic>,
    mle_in: Input<MleInTopic>,
    belief_in: Input<BeliefTopic>,
    belief_out: Output<BeliefTopic>,
    clustered_out: Output<ClusteredBeliefTopic>,
    estimate_out: Output<EstimateTopic>,
    mle_out: Output<MleOutTopic>,
    /// `now` of the first activation.
    started_ns: Option<u64>,
    /// Still inside the restore window.
    awaiting_restore: bool,
    /// Observations (with origin stamps) and shares held back during the restore window.
    held: Vec<(Observation, u64)>,
    held_shares: Vec<(u32, [f64; SOURCE_TERMS])>,
    /// Origin stamp of the newest measurement folded.
    newest_origin_ns: u64,
    belief_pending: bool,
    last_belief_ns: Option<u64>,
    clustered_pending: bool,
    last_clustered_ns: Option<u64>,
    last_update: Option<UpdateOutput>,
    counters: StageCounters,
}

impl core::fmt::Debug for EstimatorStage {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("EstimatorStage").field("agent", &self.agent).field("counters", &self.counters).finish()
    }
}

/// The ports of an estimator stage, in the order [`EstimatorStage::new`] declares them.
struct Ports {
    measurement_in: Input<MeasurementTopic>,
    team_measurement_in: Input<TeamMeasurementTopic>,
    mle_in: Input<MleInTopic>,
    belief_in: Input<BeliefTopic>,
    belief_out: Output<BeliefTopic>,
    clustered_out: Output<ClusteredBeliefTopic>,
    estimate_out: Output<EstimateTopic>,
    mle_out: Output<MleOutTopic>,
}

impl Ports {
    fn declare(agent: u32, ports: &mut PortDeclarations) -> Self {
        Self {
            measurement_in: ports.input::<MeasurementTopic>(agent),
            team_measurement_in: ports.input::<TeamMeasurementTopic>(agent),
            mle_in: ports.input::<MleInTopic>(agent),
            // its own last belief, from the service's history: the restart snapshot
            belief_in: ports.input::<BeliefTopic>(agent),
            belief_out: ports.output::<BeliefTopic>(agent),
            clustered_out: ports.output::<ClusteredBeliefTopic>(agent),
            estimate_out: ports.output::<EstimateTopic>(agent),
            mle_out: ports.output::<MleOutTopic>(agent),
        }
    }
}

impl EstimatorStage {
    /// Declares into `ports` the ports the stage of robot `agent` has, as [`new`](Self::new)
    /// does, without building a filter: for tools that check a launch's stage graph.
    pub fn declare_ports(agent: u32, ports: &mut PortDeclarations) {
        Ports::declare(agent, ports);
    }

    /// Declares the ports of robot `agent` and draws the prior with `seed` (else the config's).
    pub fn new(mut config: StageConfig, agent: u32, seed: Option<u64>, ports: &mut PortDeclarations) -> Result<Self, StageBuildError> {
        if agent as usize >= crate::MAX_AGENTS {
            return Err(StageBuildError::Agent(agent));
        }
        for (name, v) in [
            ("update_min_interval_s", config.update_min_interval_s),
            ("clustered_belief_min_interval_s", config.clustered_belief_min_interval_s),
            ("belief_min_interval_s", config.belief_min_interval_s),
            ("restore_window_s", config.restore_window_s),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(StageBuildError::Interval(name));
            }
        }
        config.filter.agent_id = agent;
        let filter = ParticleFilter::new(config.filter, seed.unwrap_or(config.filter.seed))?;
        let Ports { measurement_in, team_measurement_in, mle_in, belief_in, belief_out, clustered_out, estimate_out, mle_out } =
            Ports::declare(agent, ports);
        Ok(Self {
            agent,
            config,
            filter,
            measurement_in,
            team_measurement_in,
            mle_in,
            belief_in,
            belief_out,
            clustered_out,
            estimate_out,
            mle_out,
            started_ns: None,
            awaiting_restore: true,
            held: Vec::new(),
            held_shares: Vec::new(),
            newest_origin_ns: 0,
            belief_pending: false,
            last_belief_ns: None,
            clustered_pending: false,
            last_clustered_ns: None,
            last_update: None,
            counters: StageCounters::default(),
        })
    }

    /// The filter (tests, tools).
    pub fn filter(&self) -> &ParticleFilter {
        &self.filter
    }

    /// The stage's own counters.
    pub fn stage_counters(&self) -> &StageCounters {
        &self.counters
    }

    /// The last update's output.
    pub fn last_update(&self) -> Option<&UpdateOutput> {
        self.last_update.as_ref()
    }

    fn restore_window_end_ns(&self) -> Option<u64> {
        let started = self.started_ns?;
        self.awaiting_restore.then(|| started.saturating_add(interval_ns(self.config.restore_window_s)))
    }

    fn try_restore(&mut self, belief: &ipc_types::Belief) {
        if belief.header.agent != self.agent {
            self.counters.restore_failed += 1;
            tracing::warn!(agent = belief.header.agent, "belief of another agent on this robot's topic: ignored");
            return;
        }
        match belief_state::restore_from_belief(self.config.filter, belief) {
            Ok(filter) => {
                tracing::info!(
                    updates = filter.counters().updates,
                    folded = filter.counters().folded,
                    "filter restored from the last published belief"
                );
                self.newest_origin_ns = belief.header.origin_ns;
                self.filter = filter;
                self.counters.restored = 1;
            }
            Err(e) => {
                self.counters.restore_failed += 1;
                tracing::warn!(error = %e, "cannot restore from the last belief: starting from the prior");
            }
        }
    }

    fn header(&self, seq: u64, stamp_ns: u64) -> ipc_types::Header {
        ipc_types::Header { agent: self.agent, seq, stamp_ns, origin_ns: self.newest_origin_ns, ..Default::default() }
    }

    fn publish_estimate(&mut self, ctx: &mut dyn Context, out: &UpdateOutput) -> Result<(), StageError> {
        let e = out.estimate;
        let header = self.header(e.update_count, e.stamp_ns);
        let particle_count = self.filter.particles().len() as u32;
        ctx.publish(self.estimate_out, |m| {
            m.header = header;
            m.mean = e.mean;
            m.std = e.std;
            m.mle = e.mle;
            m.effective_sample_size = e.effective_sample_size;
            m.particle_count = particle_count;
            m.update_count = u32::try_from(e.update_count).unwrap_or(u32::MAX);
        })?;
        let latency_ns = ctx.now_ns().saturating_sub(self.newest_origin_ns);
        ctx.record_latency("measurement_to_estimate", latency_ns);
        Ok(())
    }

    fn publish_belief(&mut self, ctx: &mut dyn Context, now: u64) -> Result<(), StageError> {
        self.belief_pending = false;
        self.last_belief_ns = Some(now);
        if self.filter.queued() > MAX_QUEUE_IN_BELIEF {
            self.counters.belief_skipped += 1;
            return Ok(());
        }
        let stamp = self.filter.last_update_stamp_ns().unwrap_or(now);
        let header = self.header(self.filter.counters().updates, stamp);
        let filter = &self.filter;
        let mut failed = false;
        ctx.publish(self.belief_out, |b| {
            b.header = header;
            if belief_state::write_belief(filter, b).is_err() {
                // unreachable after the check above; never publish half a state
                b.particle_count = 0;
                b.filter_state_len = 0;
                failed = true;
            }
        })?;
        self.counters.belief_skipped += u64::from(failed);
        Ok(())
    }

    fn publish_clustered(&mut self, ctx: &mut dyn Context, now: u64) -> Result<(), StageError> {
        self.clustered_pending = false;
        self.last_clustered_ns = Some(now);
        if !ctx.wanted(self.clustered_out) {
            // e.g. under the raster planner in-process: k-means is a quarter of such a trial
            self.counters.clustered_skipped += 1;
            return Ok(());
        }
        let clusters = self.filter.clustered_belief();
        let stamp = self.filter.last_update_stamp_ns().unwrap_or(now);
        let header = self.header(self.filter.counters().updates, stamp);
        ctx.publish(self.clustered_out, |m| {
            let k = clusters.centroids.len().min(clusters.weights.len()).min(ipc_types::MAX_CLUSTERS);
            m.header = header;
            m.cluster_count = k as u32;
            m.centroids[..k].copy_from_slice(&clusters.centroids[..k]);
            m.weights[..k].copy_from_slice(&clusters.weights[..k]);
        })?;
        Ok(())
    }

    fn due(last: Option<u64>, interval_s: f64, now: u64) -> bool {
        last.is_none_or(|l| now >= l.saturating_add(interval_ns(interval_s)))
    }
}

impl Stage for EstimatorStage {
    fn kind(&self) -> StageKind {
        StageKind::Estimator
    }

    /// Folds when measurements or shares arrive; the restore window, a batched update and the
    /// rate-limited publications are timers (`next_wakeup_ns`).
    fn needs_every_tick(&self) -> bool {
        false
    }

    fn step(&mut self, ctx: &mut dyn Context) -> Result<(), StageError> {
        let now = ctx.now_ns();
        let started = *self.started_ns.get_or_insert(now);

        if self.awaiting_restore {
            if let Some(belief) = ctx.take_latest(self.belief_in) {
                self.try_restore(&belief);
                self.awaiting_restore = false;
            } else if now >= started.saturating_add(interval_ns(self.config.restore_window_s)) {
                self.awaiting_restore = false;
            }
        } else {
            // Our own publications come back here; only the first one after a restart mattered.
            ctx.take(self.belief_in, |_| {});
        }

        let mut incoming = std::mem::take(&mut self.held);
        let mut unknown = 0;
        let mut convert = |m: &Measurement| match observation_from(m) {
            Some(o) => incoming.push((o, m.header.origin_ns)),
            None => unknown += 1,
        };
        ctx.take(self.measurement_in, &mut convert);
        ctx.take(self.team_measurement_in, &mut convert);
        self.counters.unknown_sensor += unknown;
        let mut shares = std::mem::take(&mut self.held_shares);
        let agent = self.agent;
        ctx.take(self.mle_in, |s| {
            if s.header.agent != agent {
                shares.push((s.header.agent, s.particle));
            }
        });
        if self.awaiting_restore {
            self.held = incoming;
            self.held_shares = shares;
            return Ok(());
        }

        for (from, particle) in shares {
            // refusals are counted by the filter
            let _ = self.filter.apply_mle_share(from, particle);
        }
        let mut newest_origin = None::<u64>;
        let mut update = None;
        for (obs, origin) in incoming {
            if self.filter.queued() >= MAX_QUEUED_OBSERVATIONS {
                // A backlog larger than the queue (e.g. a late start with full history): fold
                // what is queued and go on, rather than drop data.
                self.counters.queue_full_updates += 1;
                update = self.filter.update(now).or(update);
            }
            if self.filter.push_observation(obs).is_ok() {
                newest_origin = Some(newest_origin.map_or(origin, |n: u64| n.max(origin)));
            }
        }
        if let Some(origin) = newest_origin {
            self.newest_origin_ns = self.newest_origin_ns.max(origin);
        }
        if Self::due(self.filter.last_update_stamp_ns(), self.config.update_min_interval_s, now) {
            update = self.filter.update(now).or(update);
        }
        if let Some(out) = update {
            self.publish_estimate(ctx, &out)?;
            self.last_update = Some(out);
            self.belief_pending = true;
            self.clustered_pending = true;
            if let Some(mle) = self.filter.outgoing_mle(now) {
                let header = self.header(self.filter.counters().shares_sent, now);
                ctx.publish(self.mle_out, |m| {
                    m.header = header;
                    m.particle = mle;
                })?;
            }
        }
        if self.belief_pending && Self::due(self.last_belief_ns, self.config.belief_min_interval_s, now) {
            self.publish_belief(ctx, now)?;
        }
        if self.clustered_pending && Self::due(self.last_clustered_ns, self.config.clustered_belief_min_interval_s, now) {
            self.publish_clustered(ctx, now)?;
        }
        Ok(())
    }

    fn next_wakeup_ns(&self) -> Option<u64> {
        let at = |pending: bool, last: Option<u64>, interval_s: f64| {
            pending.then(|| last.map_or(0, |l| l.saturating_add(interval_ns(interval_s))))
        };
        let update_due = (self.filter.queued() > 0)
            .then(|| self.filter.last_update_stamp_ns().map_or(0, |l| l.saturating_add(interval_ns(self.config.update_min_interval_s))));
        [
            self.restore_window_end_ns(),
            update_due,
            at(self.belief_pending, self.last_belief_ns, self.config.belief_min_interval_s),
            at(self.clustered_pending, self.last_clustered_ns, self.config.clustered_belief_min_interval_s),
        ]
        .into_iter()
        .flatten()
        .min()
    }

    fn counters(&self, out: &mut dyn FnMut(&'static str, u64)) {
        let c = self.filter.counters();
        let duplicates = c.rejected[RejectReason::Duplicate as usize] + c.rejected[RejectReason::TooOld as usize];
        // Most important first: the health message has 16 slots shared with the host's counters.
        out("observations_folded", c.folded);
        out("observations_accepted", c.accepted);
        out("observations_rejected", c.rejected_total() + self.counters.unknown_sensor);
        out("duplicates", duplicates);
        out("updates", c.updates);
        out("restored", self.counters.restored);
        out("restore_failed", self.counters.restore_failed);
        out("belief_resets", c.resets);
        out("resamples", c.resamples);
        out("shares_applied", c.shares_applied);
        out("shares_rejected", c.shares_rejected);
        out("shares_sent", c.shares_sent);
    }
}
