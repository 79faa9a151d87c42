//! Eq 23: informative waypoints for the whole team, `argmax_x I(x) − λ·D(x)`, with NLopt.
//!
//! # The decision vector
//! All T·R waypoints of the team (robots ordered by agent id, so every robot that has the same
//! belief and team computes the same assignment), robot-major: `x[(r·T + t)·3 + axis]`.
//!
//! # The distance term D
//! `D(x) = Σ_r Σ_{t=1..T} (sqrt(|x_{r,t} − x_{r,t−1}|² + δ²) − δ)` with `x_{r,0}` the robot's
//! current position (fixed): the team's flight length along straight legs current → wp1 → … →
//! wpT, each leg smoothed by δ ([`Config::path_smoothing_m`]) so D is differentiable when two
//! consecutive waypoints coincide (a leg of length ℓ ≫ δ costs ℓ − δ + O(δ²/ℓ)).
//!
//! # The initial guess ("the closest particle for each time-step", section 4.3.4)
//! For each robot, a nearest-neighbor chain over the cluster centroids' source positions:
//! waypoint t is the source position (x_s, y_s, z_s) of the usable cluster nearest (Euclidean,
//! 3-D) to waypoint t−1 (the current position for t = 1) among those this robot has not yet
//! been given (ties: lowest index; when the clusters run out the chain starts over, skipping the
//! cluster just visited), clamped into the bounds.
//!
//! The optimizer never returns a worse point than its initial guess: every evaluated point is
//! tracked and the best (clamped into the bounds and re-evaluated) is returned.

use crate::likelihood::SensorModel;
use crate::mutual_information::{ClusterBelief, Workspace};
use serde::{Deserialize, Serialize};
use std::panic::{catch_unwind, AssertUnwindSafe};

/// Identifier of a robot of the team.
pub type AgentId = u32;

/// The message capacities (most waypoints per robot, robots per team, clusters per belief):
/// the plan must fit a `Waypoints` message and the belief comes from a `ClusteredBelief`.
pub use ipc_types::{MAX_AGENTS, MAX_CLUSTERS, MAX_HORIZON};

/// The gradient-based NLopt algorithms offered (all accept bound constraints).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OptimizerAlgorithm {
    /// Method of moving asymptotes (Svanberg 2002), NLopt `LD_MMA`.
    Mma,
    /// Sequential least squares quadratic programming, NLopt `LD_SLSQP`.
    Slsqp,
    /// Low-storage BFGS with bounds, NLopt `LD_LBFGS`.
    Lbfgs,
    /// Conservative convex separable quadratic approximations, NLopt `LD_CCSAQ`.
    Ccsaq,
}

impl OptimizerAlgorithm {
    fn nlopt(self) -> nlopt::Algorithm {
        match self {
            Self::Mma => nlopt::Algorithm::Mma,
            Self::Slsqp => nlopt::Algorithm::Slsqp,
            Self::Lbfgs => nlopt::Algorithm::Lbfgs,
            Self::Ccsaq => nlopt::Algorithm::Ccsaq,
        }
    }
}

/// Configuration of the waypoint stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// Horizon T (waypoints per robot); 5: the team size of the paper's trials with T = 5 gives
    /// 75 decision variables, solved in well under the 2 s replanning period (see BENCHMARKS).
    pub horizon_steps: usize,
    /// λ of eq 23 (nats per metre of team flight); 0.005: 100 m of extra flight (about one
    /// crossing of the 100 m area) must buy at least 0.5 nat, a tenth of H(w) for 100 clusters.
    pub distance_weight_per_m: f64,
    /// The NLopt algorithm; MMA: on the n_cp = 100, T = R = 5 bench problem it reaches 95 % of
    /// its 120-evaluation objective gain in 30 evaluations; SLSQP needs ~4× more evaluations,
    /// LBFGS stalls at the initial guess, CCSAQ is comparable to MMA (`bench::sweep`).
    pub algorithm: OptimizerAlgorithm,
    /// Most NLopt objective evaluations per solve; 30: one MI + gradient evaluation for
    /// n_cp = 100, T = R = 5 takes 0.28-0.55 ms on one core of a 2 GHz Zen 1 (AMD EPYC family 23;
    /// BENCHMARKS.md, "Stage kernels"), so a solve stays within its 20 ms budget, and MMA
    /// has by then gained 0.82 of the 0.94 nat it gains in 120 evaluations (`bench::sweep`).
    pub max_evaluations: u32,
    /// Wall-clock safety limit inside NLopt (s); 0.1 s: a twentieth of the replanning period, only
    /// reached on a loaded machine (the evaluation cap normally ends the solve first).
    pub max_time_s: f64,
    /// NLopt relative tolerance on x and on the objective; 1e-4: waypoints to ~1 cm on a 100 m area.
    pub relative_tolerance: f64,
    /// South-west corner of the search area (m, ENU x/y); the paper's 50 m × 50 m default area.
    pub area_min_m: [f64; 2],
    /// North-east corner of the search area (m).
    pub area_max_m: [f64; 2],
    /// Lowest waypoint altitude (m); 1 m: ground clearance of the small multirotors.
    pub altitude_min_m: f64,
    /// Highest waypoint altitude (m); 4 m: the source heights of the paper's trials are 1–3 m, a
    /// plume is not sensed much above it.
    pub altitude_max_m: f64,
    /// Replanning rate f_p (Hz); 0.5 Hz. The paper does not give f_p. With the estimator's 0.5 s
    /// batches, 0.5 Hz found as many leaks as 1 Hz in paired campaign A/Bs (100 against 98 of
    /// 100 trials of (a), 45 against 38 of 60 of (e)), with half the planning work (BENCHMARKS.md,
    /// "Why this default: f_p = 0.5 Hz").
    pub replanning_rate_hz: f64,
    /// A teammate not heard from for longer than this is left out of R (s); 5 s: two and a half
    /// replanning periods, longer than a few dropped radio packets.
    pub teammate_timeout_s: f64,
    /// Smoothing length δ of each leg of D (m); 0.1 m: far below a waypoint spacing, large
    /// enough that the Hessian of D stays bounded (1/δ) when two waypoints meet.
    pub path_smoothing_m: f64,
    /// The planning likelihood; chemical (eq 15) for the mission, range/bearing for Fig 4.
    pub sensor: SensorModel,
}

impl Default for Config {
    fn default() -> Self {
        Self {
            horizon_steps: 5,
            distance_weight_per_m: 0.005,
            algorithm: OptimizerAlgorithm::Mma,
            max_evaluations: 30,
            max_time_s: 0.1,
            relative_tolerance: 1e-4,
            area_min_m: [0.0, 0.0],
            area_max_m: [50.0, 50.0],
            altitude_min_m: 1.0,
            altitude_max_m: 4.0,
            replanning_rate_hz: 0.5,
            teammate_timeout_s: 5.0,
            path_smoothing_m: 0.1,
            sensor: SensorModel::default(),
        }
    }
}

/// Why a configuration is unusable.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    /// Horizon outside 1..=MAX_HORIZON.
    #[error("horizon {0} outside 1..={MAX_HORIZON}")]
    Horizon(usize),
    /// Bounds empty or not finite.
    #[error("search area / altitude bounds are empty or not finite")]
    Bounds,
    /// A non-finite or negative weight, rate, tolerance or timeout.
    #[error("parameter {0} must be finite and non-negative (rates positive)")]
    Parameter(&'static str),
}

impl Config {
    /// Check the configuration.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.horizon_steps == 0 || self.horizon_steps > MAX_HORIZON {
            return Err(ConfigError::Horizon(self.horizon_steps));
        }
        let (lo, hi) = self.bounds_corners();
        if !(0..3).all(|a| lo[a].is_finite() && hi[a].is_finite() && lo[a] <= hi[a]) {
            return Err(ConfigError::Bounds);
        }
        let nonneg = |x: f64| x.is_finite() && x >= 0.0;
        if !nonneg(self.distance_weight_per_m) {
            return Err(ConfigError::Parameter("distance_weight_per_m"));
        }
        if !(nonneg(self.max_time_s) && nonneg(self.relative_tolerance)) {
            return Err(ConfigError::Parameter("max_time_s / relative_tolerance"));
        }
        if !(self.replanning_rate_hz.is_finite() && self.replanning_rate_hz > 0.0) {
            return Err(ConfigError::Parameter("replanning_rate_hz"));
        }
        if !nonneg(self.teammate_timeout_s) || !nonneg(self.path_smoothing_m) {
            return Err(ConfigError::Parameter("teammate_timeout_s / path_smoothing_m"));
        }
        Ok(())
    }

    fn bounds_corners(&self) -> ([f64; 3], [f64; 3]) {
        ([self.area_min_m[0], self.area_min_m[1], self.altitude_min_m], [self.area_max_m[0], self.area_max_m[1], self.altitude_max_m])
    }
}

/// Why a plan could not be made.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlanError {
    /// The configuration is invalid.
    #[error("invalid config: {0}")]
    Config(#[from] ConfigError),
    /// The own agent is not among the team positions.
    #[error("own agent {0} not in the team positions")]
    OwnAgentMissing(AgentId),
    /// More robots than MAX_AGENTS.
    #[error("{0} robots exceed MAX_AGENTS = {MAX_AGENTS}")]
    TooManyAgents(usize),
    /// More clusters than MAX_CLUSTERS.
    #[error("{0} clusters exceed MAX_CLUSTERS = {MAX_CLUSTERS}")]
    TooManyClusters(usize),
    /// No cluster with a finite source and a positive weight.
    #[error("belief has no usable cluster")]
    EmptyBelief,
    /// A robot's current position is not finite.
    #[error("position of agent {0} is not finite")]
    BadPosition(AgentId),
}

/// The result of one solve of eq 23.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Plan {
    /// Robots in decision-vector order (ascending agent id).
    pub agents: Vec<AgentId>,
    /// `waypoints[r][t]`: waypoint t of robot `agents[r]` (m, ENU).
    pub waypoints: Vec<Vec<[f64; 3]>>,
    /// Index of the own agent in `agents`.
    pub own_index: usize,
    /// I − λ·D at the returned waypoints (nats).
    pub objective: f64,
    /// I at the returned waypoints (nats).
    pub mutual_information_nats: f64,
    /// D at the returned waypoints (m).
    pub distance_m: f64,
    /// The objective at the initial guess (nats); `objective ≥ initial_objective`.
    pub initial_objective: f64,
    /// Objective evaluations: NLopt's, plus one for the initial guess and one (two if the
    /// initial guess is returned) to re-evaluate the returned point.
    pub evaluations: u32,
    /// NLopt's termination status (or why NLopt was not run).
    pub status: String,
}

impl Plan {
    /// The own robot's T waypoints.
    pub fn own_waypoints(&self) -> &[[f64; 3]] {
        self.waypoints.get(self.own_index).map(Vec::as_slice).unwrap_or(&[])
    }
}

/// A teammate as last heard (from `NeighborState`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Teammate {
    /// The teammate's id.
    pub agent: AgentId,
    /// Its last reported position (m, ENU).
    pub position: [f64; 3],
    /// When it was last heard (ns since mission epoch).
    pub heard_ns: u64,
}

/// The waypoint stage (a plain struct; time comes in as `now_ns`).
#[derive(Debug, Clone)]
pub struct WaypointOptimizer {
    config: Config,
    last_plan_ns: Option<u64>,
}

/// State threaded through the NLopt callback.
struct Solve<'a> {
    belief: &'a ClusterBelief,
    likelihood: &'a SensorModel,
    starts: &'a [[f64; 3]],
    horizon: usize,
    lambda: f64,
    delta: f64,
    workspace: Workspace,
    positions: Vec<[f64; 3]>,
    gradient: Vec<[f64; 3]>,
    evaluations: u32,
    best_x: Vec<f64>,
    best_objective: f64,
    panicked: bool,
}

impl Solve<'_> {
    /// Returns (objective, MI, D) and writes ∂objective/∂x into `grad` if given.
    fn evaluate(&mut self, x: &[f64], grad: Option<&mut [f64]>) -> (f64, f64, f64) {
        self.evaluations = self.evaluations.saturating_add(1);
        self.positions.clear();
        self.positions.extend(x.chunks_exact(3).map(|c| [c[0], c[1], c[2]]));
        self.gradient.resize(self.positions.len(), [0.0; 3]);
        let want = grad.is_some();
        let mi = self.workspace.evaluate(self.belief, &self.positions, self.likelihood, if want { Some(&mut self.gradient) } else { None });
        let (d, dgrad) = path_length(&self.positions, self.starts, self.horizon, self.delta, want);
        let objective = mi - self.lambda * d;
        if let Some(g) = grad {
            for (p, out) in g.chunks_exact_mut(3).enumerate() {
                for a in 0..3 {
                    let v = self.gradient[p][a] - self.lambda * dgrad.get(p).map_or(0.0, |v| v[a]);
                    out[a] = if v.is_finite() { v } else { 0.0 };
                }
            }
        }
        let objective = if objective.is_finite() { objective } else { f64::MIN };
        if objective > self.best_objective {
            self.best_objective = objective;
            self.best_x.clear();
            self.best_x.extend_from_slice(x);
        }
        (objective, mi, d)
    }
}

/// D(x) of the module docs and (if `want_gradient`) its gradient per waypoint.
/// `positions` robot-major (r·T + t), `starts[r]` the current position of robot r.
pub fn path_length(
    positions: &[[f64; 3]],
    starts: &[[f64; 3]],
    horizon: usize,
    smoothing_m: f64,
    want_gradient: bool,
) -> (f64, Vec<[f64; 3]>) {
    let mut grad = if want_gradient { vec![[0.0; 3]; positions.len()] } else { Vec::new() };
    let mut total = 0.0;
    if horizon == 0 {
        return (0.0, grad);
    }
    let d2 = smoothing_m * smoothing_m;
    for (r, start) in starts.iter().enumerate() {
        for t in 0..horizon {
            let idx = r * horizon + t;
            let Some(&here) = positions.get(idx) else { break };
            let prev = if t == 0 { *start } else { positions[idx - 1] };
            let s = [here[0] - prev[0], here[1] - prev[1], here[2] - prev[2]];
            let len = (s[0] * s[0] + s[1] * s[1] + s[2] * s[2] + d2).sqrt();
            total += len - smoothing_m;
            if want_gradient && len > 0.0 {
                for a in 0..3 {
                    grad[idx][a] += s[a] / len;
                    if t > 0 {
                        grad[idx - 1][a] -= s[a] / len;
                    }
                }
            }
        }
    }
    (total, grad)
}

fn clamp3(p: [f64; 3], lo: [f64; 3], hi: [f64; 3]) -> [f64; 3] {
    [p[0].clamp(lo[0], hi[0]), p[1].clamp(lo[1], hi[1]), p[2].clamp(lo[2], hi[2])]
}

/// The initial guess of the module docs, robot-major.
pub fn initial_guess(belief: &ClusterBelief, starts: &[[f64; 3]], horizon: usize, lower: [f64; 3], upper: [f64; 3]) -> Vec<[f64; 3]> {
    let (idx, _) = belief.usable();
    let sources: Vec<[f64; 3]> = idx
        .iter()
        .map(|&i| {
            let a = &belief.centroids[i];
            [a[0], a[1], a[2]]
        })
        .collect();
    let mut out = Vec::with_capacity(starts.len() * horizon);
    for start in starts {
        let mut used = vec![false; sources.len()];
        let mut prev = *start;
        let mut last_chosen: Option<usize> = None;
        for _ in 0..horizon {
            if used.iter().all(|&u| u) {
                // start over, but not at the cluster just visited (unless it is the only one)
                let last = last_chosen;
                used.iter_mut().for_each(|u| *u = false);
                if let (Some(l), true) = (last, sources.len() > 1) {
                    used[l] = true;
                }
            }
            let mut best: Option<(usize, f64)> = None;
            for (c, s) in sources.iter().enumerate() {
                if used[c] {
                    continue;
                }
                let d = (s[0] - prev[0]).powi(2) + (s[1] - prev[1]).powi(2) + (s[2] - prev[2]).powi(2);
                if best.is_none_or(|(_, bd)| d < bd) {
                    best = Some((c, d));
                }
            }
            let wp = match best {
                Some((c, _)) => {
                    used[c] = true;
                    last_chosen = Some(c);
                    clamp3(sources[c], lower, upper)
                }
                None => clamp3(prev, lower, upper),
            };
            out.push(wp);
            prev = wp;
        }
    }
    out
}

impl WaypointOptimizer {
    /// A new stage; the config is checked.
    pub fn new(config: Config) -> Result<Self, ConfigError> {
        config.validate()?;
        Ok(Self { config, last_plan_ns: None })
    }

    /// The configuration.
    pub fn config(&self) -> &Config {
        &self.config
    }

    /// The replanning period 1/f_p (ns).
    pub fn replanning_period_ns(&self) -> u64 {
        (1e9 / self.config.replanning_rate_hz) as u64
    }

    /// When the next replan is due (ns since mission epoch): one period after the last one
    /// recorded by [`Self::poll_replan`], `None` before the first.
    pub fn next_replan_ns(&self) -> Option<u64> {
        self.last_plan_ns.map(|last| last.saturating_add(self.replanning_period_ns()))
    }

    /// Whether a replan is due at `now_ns` (f_p); if so it is recorded as started.
    pub fn poll_replan(&mut self, now_ns: u64) -> bool {
        let period_ns = self.replanning_period_ns();
        let due = self.last_plan_ns.is_none_or(|last| now_ns.saturating_sub(last) >= period_ns);
        if due {
            self.last_plan_ns = Some(now_ns);
        }
        due
    }

    /// The team R at `now_ns`: the own robot plus every teammate heard within the timeout
    /// (`heard_ns` in the future counts as just heard).
    pub fn select_team(&self, own: (AgentId, [f64; 3]), teammates: &[Teammate], now_ns: u64) -> Vec<(AgentId, [f64; 3])> {
        let timeout_ns = (self.config.teammate_timeout_s * 1e9) as u64;
        let mut team = vec![own];
        for m in teammates {
            if m.agent != own.0 && now_ns.saturating_sub(m.heard_ns) <= timeout_ns {
                team.push((m.agent, m.position));
            }
        }
        team
    }

    /// Solve eq 23 for the team (`team_positions` includes the own robot; duplicates of an
    /// agent id keep the first entry).
    pub fn plan(&self, belief: &ClusterBelief, team_positions: &[(AgentId, [f64; 3])], own_agent: AgentId) -> Result<Plan, PlanError> {
        let cfg = &self.config;
        cfg.validate()?;
        if belief.len() > MAX_CLUSTERS {
            return Err(PlanError::TooManyClusters(belief.len()));
        }
        if belief.usable().0.is_empty() {
            return Err(PlanError::EmptyBelief);
        }
        let mut team: Vec<(AgentId, [f64; 3])> = Vec::new();
        for &(agent, pos) in team_positions {
            if team.iter().any(|(a, _)| *a == agent) {
                tracing::warn!(agent, "duplicate agent in team positions; first kept");
                continue;
            }
            if !pos.iter().all(|v| v.is_finite()) {
                return Err(PlanError::BadPosition(agent));
            }
            team.push((agent, pos));
        }
        team.sort_by_key(|(a, _)| *a);
        if team.len() > MAX_AGENTS {
            return Err(PlanError::TooManyAgents(team.len()));
        }
        let own_index = team.iter().position(|(a, _)| *a == own_agent).ok_or(PlanError::OwnAgentMissing(own_agent))?;
        let horizon = cfg.horizon_steps;
        let starts: Vec<[f64; 3]> = team.iter().map(|(_, p)| *p).collect();
        let (lower, upper) = cfg.bounds_corners();
        let guess = initial_guess(belief, &starts, horizon, lower, upper);
        let x0: Vec<f64> = guess.iter().flatten().copied().collect();
        let n_dims = x0.len();

        let mut solve = Solve {
            belief,
            likelihood: &cfg.sensor,
            starts: &starts,
            horizon,
            lambda: cfg.distance_weight_per_m,
            delta: cfg.path_smoothing_m,
            workspace: Workspace::new(),
            positions: Vec::with_capacity(guess.len()),
            gradient: Vec::with_capacity(guess.len()),
            evaluations: 0,
            best_x: x0.clone(),
            best_objective: f64::NEG_INFINITY,
            panicked: false,
        };
        let (initial_objective, _, _) = solve.evaluate(&x0, None);

        let lower_v: Vec<f64> = (0..n_dims).map(|i| lower[i % 3]).collect();
        let upper_v: Vec<f64> = (0..n_dims).map(|i| upper[i % 3]).collect();
        let mut opt = nlopt::Nlopt::new(
            cfg.algorithm.nlopt(),
            n_dims,
            |x: &[f64], grad: Option<&mut [f64]>, s: &mut Solve| -> f64 {
                // a panic unwinding into C would abort: contain it and stop improving
                match catch_unwind(AssertUnwindSafe(|| s.evaluate(x, grad))) {
                    Ok((f, _, _)) => f,
                    Err(_) => {
                        s.panicked = true;
                        f64::MIN
                    }
                }
            },
            nlopt::Target::Maximize,
            solve,
        );
        let setup = [
            opt.set_lower_bounds(&lower_v),
            opt.set_upper_bounds(&upper_v),
            opt.set_maxeval(cfg.max_evaluations),
            opt.set_maxtime(cfg.max_time_s),
            opt.set_xtol_rel(cfg.relative_tolerance),
            opt.set_ftol_rel(cfg.relative_tolerance),
        ];
        let mut x = x0.clone();
        let status = if let Some(e) = setup.iter().find_map(|r| r.err()) {
            format!("nlopt setup failed: {e:?}")
        } else if cfg.max_evaluations <= 1 {
            "initial guess only (max_evaluations ≤ 1)".to_string()
        } else {
            match opt.optimize(&mut x) {
                Ok((s, _)) => format!("{s:?}"),
                Err((e, _)) => format!("{e:?}"),
            }
        };
        let mut solve = opt.recover_user_data();
        if solve.panicked {
            tracing::error!("objective panicked inside NLopt; best point so far kept");
        }
        // best evaluated point, clamped into the bounds and re-evaluated for the report
        let best: Vec<f64> = solve.best_x.iter().enumerate().map(|(i, v)| v.clamp(lower_v[i], upper_v[i])).collect();
        let (mut objective, mut mi, mut distance) = solve.evaluate(&best, None);
        let mut chosen = best;
        if objective < initial_objective {
            let (o, m, d) = solve.evaluate(&x0, None);
            (objective, mi, distance, chosen) = (o, m, d, x0);
        }
        let waypoints =
            chosen.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect::<Vec<_>>().chunks(horizon).map(<[[f64; 3]]>::to_vec).collect();
        Ok(Plan {
            agents: team.iter().map(|(a, _)| *a).collect(),
            waypoints,
            own_index,
            objective,
            mutual_information_nats: mi,
            distance_m: distance,
            initial_objective,
            evaluations: solve.evaluations,
            status,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    pub(crate) fn random_belief(rng: &mut ChaCha8Rng, n: usize) -> ClusterBelief {
        let centroids = (0..n)
            .map(|_| {
                [
                    rng.gen_range(5.0..45.0),
                    rng.gen_range(5.0..45.0),
                    rng.gen_range(1.0..4.0),
                    rng.gen_range(50.0..800.0),
                    rng.gen_range(0.5..4.0),
                    rng.gen_range(0.0..std::f64::consts::TAU),
                    rng.gen_range(0.2..2.0),
                    rng.gen_range(0.5..5.0),
                ]
            })
            .collect();
        ClusterBelief { centroids, weights: (0..n).map(|_| rng.gen_range(0.05..1.0)).collect() }
    }

    #[test]
    fn path_length_gradient_matches_finite_differences() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let starts = [[0.0, 0.0, 1.0], [10.0, 5.0, 2.0]];
        let pos: Vec<[f64; 3]> = (0..6).map(|_| [rng.gen_range(0.0..20.0), rng.gen_range(0.0..20.0), 2.0]).collect();
        let (d, g) = path_length(&pos, &starts, 3, 0.1, true);
        // straight legs: D is close to the polyline length
        let mut poly = 0.0;
        for r in 0..2 {
            let mut prev = starts[r];
            for t in 0..3 {
                let p = pos[r * 3 + t];
                poly += ((p[0] - prev[0]).powi(2) + (p[1] - prev[1]).powi(2) + (p[2] - prev[2]).powi(2)).sqrt();
                prev = p;
            }
        }
        assert!((d - (poly - 6.0 * 0.1)).abs() < 0.01, "{d} {poly}");
        for p in 0..6 {
            for a in 0..3 {
                let (mut up, mut dn) = (pos.clone(), pos.clone());
                up[p][a] += 1e-6;
                dn[p][a] -= 1e-6;
                let fd = (path_length(&up, &starts, 3, 0.1, false).0 - path_length(&dn, &starts, 3, 0.1, false).0) / 2e-6;
                assert!((fd - g[p][a]).abs() < 1e-6);
            }
        }
    }

    #[test]
    fn initial_guess_is_nearest_cluster_chain() {
        let mk = |x: f64, y: f64| [x, y, 2.0, 100.0, 1.0, 0.0, 1.0, 1.0];
        let belief = ClusterBelief { centroids: vec![mk(40.0, 0.0), mk(10.0, 0.0), mk(20.0, 0.0)], weights: vec![1.0; 3] };
        let g = initial_guess(&belief, &[[0.0, 0.0, 2.0]], 4, [0.0, 0.0, 1.0], [50.0, 50.0, 4.0]);
        assert_eq!(g, vec![[10.0, 0.0, 2.0], [20.0, 0.0, 2.0], [40.0, 0.0, 2.0], [20.0, 0.0, 2.0]]);
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(8))]

        /// Never worse than the initial guess, always inside the bounds, one row per robot.
        #[test]
        fn never_worse_than_initial_guess_and_within_bounds(seed in any::<u64>(), n in 2usize..30, t in 1usize..6, r in 1usize..4, algo in 0usize..4) {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let belief = random_belief(&mut rng, n);
            let algorithm = [OptimizerAlgorithm::Mma, OptimizerAlgorithm::Slsqp, OptimizerAlgorithm::Lbfgs, OptimizerAlgorithm::Ccsaq][algo];
            let config = Config { horizon_steps: t, algorithm, max_evaluations: 30, ..Config::default() };
            let opt = WaypointOptimizer::new(config.clone()).unwrap();
            // robots may start outside the area
            let team: Vec<(AgentId, [f64; 3])> = (0..r).map(|i| (10 - i as u32, [rng.gen_range(-10.0..60.0), rng.gen_range(-10.0..60.0), rng.gen_range(0.0..6.0)])).collect();
            let plan = opt.plan(&belief, &team, 10).unwrap();
            prop_assert!(plan.objective >= plan.initial_objective);
            prop_assert!(plan.objective.is_finite() && plan.mutual_information_nats >= 0.0);
            prop_assert_eq!(plan.waypoints.len(), r);
            prop_assert_eq!(plan.agents[plan.own_index], 10);
            for row in &plan.waypoints {
                prop_assert_eq!(row.len(), t);
                for wp in row {
                    prop_assert!(wp[0] >= 0.0 && wp[0] <= 50.0 && wp[1] >= 0.0 && wp[1] <= 50.0);
                    prop_assert!(wp[2] >= config.altitude_min_m && wp[2] <= config.altitude_max_m);
                }
            }
        }
    }

    #[test]
    fn optimization_improves_a_typical_problem() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let belief = random_belief(&mut rng, 40);
        let opt = WaypointOptimizer::new(Config::default()).unwrap();
        let team: Vec<(AgentId, [f64; 3])> = (0..3).map(|i| (i, [5.0 + 10.0 * i as f64, 2.0, 2.0])).collect();
        let plan = opt.plan(&belief, &team, 1).unwrap();
        assert!(plan.objective > plan.initial_objective, "{plan:?}");
        assert!(plan.evaluations > 2);
    }

    #[test]
    fn degenerate_inputs_give_errors_or_plans_never_panics() {
        let opt = WaypointOptimizer::new(Config::default()).unwrap();
        let base = [25.0, 25.0, 2.5, 500.0, 2.0, 1.5 * std::f64::consts::PI, 0.35, 0.75];
        let coincident = ClusterBelief { centroids: vec![base; 5], weights: vec![1.0; 5] };
        // robots exactly on the source, coincident clusters
        let plan = opt.plan(&coincident, &[(1, [25.0, 25.0, 2.5]), (2, [25.0, 25.0, 2.5])], 2).unwrap();
        assert!(plan.objective.is_finite());
        let zero = ClusterBelief { centroids: vec![base; 2], weights: vec![0.0; 2] };
        assert_eq!(opt.plan(&zero, &[(1, [0.0; 3])], 1), Err(PlanError::EmptyBelief));
        assert_eq!(opt.plan(&coincident, &[(1, [0.0; 3])], 7), Err(PlanError::OwnAgentMissing(7)));
        assert_eq!(opt.plan(&coincident, &[(1, [f64::NAN; 3])], 1), Err(PlanError::BadPosition(1)));
    }

    #[test]
    fn team_selection_drops_stale_teammates_and_replans_at_f_p() {
        let mut opt = WaypointOptimizer::new(Config::default()).unwrap();
        let mates = [
            Teammate { agent: 2, position: [1.0; 3], heard_ns: 9_000_000_000 },
            Teammate { agent: 3, position: [2.0; 3], heard_ns: 1_000_000_000 },
        ];
        let team = opt.select_team((1, [0.0; 3]), &mates, 10_000_000_000);
        assert_eq!(team.iter().map(|t| t.0).collect::<Vec<_>>(), vec![1, 2]);
        let period_ns = (1e9 / Config::default().replanning_rate_hz).round() as u64;
        assert_eq!(opt.next_replan_ns(), None);
        assert!(opt.poll_replan(0));
        assert_eq!(opt.next_replan_ns(), Some(period_ns));
        assert!(!opt.poll_replan(period_ns - 1));
        assert!(opt.poll_replan(period_ns));
        assert_eq!(opt.next_replan_ns(), Some(2 * period_ns));
    }

    #[test]
    fn plan_identical_for_one_and_two_threads() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let belief = random_belief(&mut rng, 30);
        let opt = WaypointOptimizer::new(Config { max_time_s: 10.0, ..Config::default() }).unwrap();
        let team: Vec<(AgentId, [f64; 3])> = (0..2).map(|i| (i, [5.0 + 10.0 * i as f64, 2.0, 2.0])).collect();
        let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
        let two = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
        let a = one.install(|| opt.plan(&belief, &team, 0)).unwrap();
        let b = two.install(|| opt.plan(&belief, &team, 0)).unwrap();
        assert_eq!(a, b);
    }
}
