//! The clustering method (Bourne et al. 2019, as summarized in the paper's section 5.1): the
//! belief clustered into as many clusters as robots, robots assigned to clusters, and
//! bio-inspired investigation of the assigned cluster.
//!
//! # Reading of the method (what this module does)
//! The paper gives one paragraph: "multiple agents coordinate their actions by clustering the
//! belief distribution according to the robot team size. Then, robots use bio-inspired actions
//! to investigate their specific cluster assignment". Filled in as follows.
//! * **Belief.** The robot's own estimator belief, as the estimator publishes it for the MI
//!   planner: `ClusteredBelief` (the particles compressed to n_cp = 100 weighted clusters by
//!   k-means in the 8-term space). Its centroids' source positions (x_s, y_s) with their
//!   weights are clustered again, in the horizontal plane only, into k = team size clusters by a
//!   deterministic weighted k-means ([`crate::kmeans`]). Clustering the 100 centroids rather than
//!   the 10 000 particles costs ~1 % as much and loses only detail finer than the belief's own
//!   compression; location is what the robots are sent to, so location alone is clustered.
//! * **Team.** The own robot plus every teammate heard (`NeighborState`) within
//!   `teammate_timeout_s`, in ascending agent id.
//! * **Assignment.** Cost = horizontal distance robot → cluster centroid; the Hungarian
//!   algorithm ([`crate::hungarian`]) minimises the total; this robot takes its row's cluster.
//!   Reassignment happens at the instants `t = n · reassignment_period_s` of mission time (the
//!   same instants on every robot) and whenever there is no target yet.
//! * **Agreement.** Every robot runs the same deterministic computation (no random numbers,
//!   canonical cluster order, agent-id row order) at the same instants, so robots with the same
//!   belief and the same view of the team positions compute the same assignment and take
//!   distinct clusters. The inputs are not exactly shared: each robot has its own belief (the
//!   beliefs are close, as every robot folds the whole team's relayed measurements and the MLE
//!   shares, but not equal) and sees teammates' positions ~0.1 s old. When they differ, two
//!   robots may pick the same cluster or leave one uninvestigated until the next reassignment;
//!   nothing breaks, the coordination is just weaker. That is part of the method being compared
//!   (the paper ascribes the clustering method's inconsistent results to its coordination).
//! * **Investigation** (a state machine, [`Behaviour`]):
//!   - *Transit*: fly straight to the assigned centroid.
//!   - *Search*: within `arrival_radius_m` of it, without detection: cast around it (below).
//!   - *Surge*: on a detection (an own `Measurement` with `value ≥ detection_threshold`), fly
//!     upwind — against the estimated wind, the `Estimate`'s posterior mean θ (the direction the
//!     wind blows toward), so upwind is θ + π — for as long as detections keep coming.
//!   - *Cast*: once no detection has come for `loss_timeout_s` after a surge, zig-zag crosswind
//!     about the last detection point with growing amplitude (`cast_initial_amplitude_m`,
//!     × `cast_amplitude_growth` per leg, up to `cast_max_amplitude_m`), the moth's response to
//!     losing the plume. A new detection surges again; a completed cast returns to Transit.
//!
//!   The estimator goes on folding every measurement: the estimate that decides success is the
//!   same as DeMAIT's.
//! * **Waypoints.** Every `1 / replanning_rate_hz` the next `horizon_steps` points of the
//!   current behaviour's path, legs cut every `waypoint_spacing_m`, at `altitude_m`, clamped to
//!   the area less `edge_margin_m`.

use crate::hungarian;
use crate::kmeans::{weighted_kmeans, Cluster};
use crate::route::{horizontal_distance, Route};
use serde::{Deserialize, Serialize};

/// A robot id.
pub type AgentId = u32;

/// Configuration of the clustering planner of one robot.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// South-west corner of the search area (m, ENU x/y); the paper's 50 m × 50 m default,
    /// `demait mission` sets the scenario's.
    pub area_min_m: [f64; 2],
    /// North-east corner of the search area (m, ENU x/y).
    pub area_max_m: [f64; 2],
    /// Flight altitude (m); 2 m: the middle of the paper's 1–3 m source heights (as the raster).
    pub altitude_m: f64,
    /// Waypoints are kept this far inside the area (m); 1 m, as the raster's lane ends.
    pub edge_margin_m: f64,
    /// Waypoints per message (T); 5, the MI planner's horizon, at most `MAX_HORIZON`.
    pub horizon_steps: usize,
    /// Longest leg between two published waypoints (m); 3 m: surge and cast legs are short
    /// (2–20 m), and 5 × 3 m = 15 m ahead still lets a 3.5 m/s vehicle keep its speed.
    pub waypoint_spacing_m: f64,
    /// Publication rate (Hz); 1 Hz: a surge reacts within 1 s of a detection. Independent of the
    /// MI planner's f_p (0.5 Hz by default); Table 2's baseline figures were taken at 1 Hz.
    pub replanning_rate_hz: f64,
    /// Period of the cluster reassignment (s), on the shared mission clock; 10 s: the belief
    /// changes little in 10 s without detections, and reassigning every second would make the
    /// targets of robots moving between clusters chatter.
    pub reassignment_period_s: f64,
    /// A teammate not heard from for longer is left out of the team (s); 5 s, as the MI planner.
    pub teammate_timeout_s: f64,
    /// Most Lloyd iterations of the k-means; 50: 100 points into ≤ 10 clusters converge in
    /// fewer than 20 (test `kmeans::deterministic_and_a_lloyd_fixed_point`), 50 bounds the cost.
    pub kmeans_max_iterations: usize,
    /// The assigned centroid counts as reached within this horizontal distance (m); 2 m.
    pub arrival_radius_m: f64,
    /// A cast vertex counts as reached within this distance (m); 1.5 m, as the raster's lane ends.
    pub acceptance_radius_m: f64,
    /// An own measurement at or above this value is a detection (the estimator's unit: encounters
    /// per sample window for the rate plume); 0.6: one encounter reads ≈ 1, the compensated MOX
    /// noise floor has std ≈ 0.18 (0.05 × 3.6, sensor_ingest's compensation gain), so 0.6 is
    /// 3.3 σ: a false detection about once per 1000 s of flight.
    pub detection_threshold: f64,
    /// No detection for this long ends a surge (s); 5 s: 2.5 MPS periods and 10 MOX samples,
    /// as encounters 10 m downwind are a few per 10 s.
    pub loss_timeout_s: f64,
    /// First cast half-width (m); 2 m: about the plume's width a few metres downwind.
    pub cast_initial_amplitude_m: f64,
    /// Amplitude factor per cast leg; 1.5: six legs from 2 m to 15 m.
    pub cast_amplitude_growth: f64,
    /// Largest cast half-width (m); 20 m: beyond it the plume is lost and the cluster should be
    /// revisited instead.
    pub cast_max_amplitude_m: f64,
}

impl Default for Config {
    fn default() -> Self {
        Self {
            area_min_m: [0.0, 0.0],
            area_max_m: [50.0, 50.0],
            altitude_m: 2.0,
            edge_margin_m: 1.0,
            horizon_steps: 5,
            waypoint_spacing_m: 3.0,
            replanning_rate_hz: 1.0,
            reassignment_period_s: 10.0,
            teammate_timeout_s: 5.0,
            kmeans_max_iterations: 50,
            arrival_radius_m: 2.0,
            acceptance_radius_m: 1.5,
            detection_threshold: 0.6,
            loss_timeout_s: 5.0,
            cast_initial_amplitude_m: 2.0,
            cast_amplitude_growth: 1.5,
            cast_max_amplitude_m: 20.0,
        }
    }
}

/// Why a clustering configuration is invalid.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    /// The area is empty, inverted or not finite, or the margin leaves nothing.
    #[error("area {min:?}..{max:?} with edge margin {margin} m is empty")]
    Area {
        /// South-west corner.
        min: [f64; 2],
        /// North-east corner.
        max: [f64; 2],
        /// Edge margin.
        margin: f64,
    },
    /// `horizon_steps` is 0 or beyond `MAX_HORIZON`.
    #[error("horizon_steps {0} must be in 1..={max}", max = ipc_types::MAX_HORIZON)]
    Horizon(usize),
    /// A length, rate or time is not finite and positive.
    #[error("{name} = {value} must be finite and positive")]
    NotPositive {
        /// The field.
        name: &'static str,
        /// Its value.
        value: f64,
    },
    /// The cast growth is ≤ 1 (the cast would never end) or not finite.
    #[error("cast_amplitude_growth = {0} must be finite and > 1")]
    Growth(f64),
}

impl Config {
    /// Checks every field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        for (name, value) in [
            ("altitude_m", self.altitude_m),
            ("waypoint_spacing_m", self.waypoint_spacing_m),
            ("replanning_rate_hz", self.replanning_rate_hz),
            ("reassignment_period_s", self.reassignment_period_s),
            ("teammate_timeout_s", self.teammate_timeout_s),
            ("arrival_radius_m", self.arrival_radius_m),
            ("acceptance_radius_m", self.acceptance_radius_m),
            ("detection_threshold", self.detection_threshold),
            ("loss_timeout_s", self.loss_timeout_s),
            ("cast_initial_amplitude_m", self.cast_initial_amplitude_m),
            ("cast_max_amplitude_m", self.cast_max_amplitude_m),
        ] {
            if !(value.is_finite() && value > 0.0) {
                return Err(ConfigError::NotPositive { name, value });
            }
        }
        if !(self.cast_amplitude_growth.is_finite() && self.cast_amplitude_growth > 1.0) {
            return Err(ConfigError::Growth(self.cast_amplitude_growth));
        }
        let (min, max, margin) = (self.area_min_m, self.area_max_m, self.edge_margin_m);
        let finite = min.iter().chain(&max).all(|v| v.is_finite());
        if !(finite && margin.is_finite() && margin >= 0.0 && max[0] - min[0] > 2.0 * margin && max[1] - min[1] > 2.0 * margin) {
            return Err(ConfigError::Area { min, max, margin });
        }
        if self.horizon_steps == 0 || self.horizon_steps > ipc_types::MAX_HORIZON {
            return Err(ConfigError::Horizon(self.horizon_steps));
        }
        Ok(())
    }
}

/// What the robot is doing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Behaviour {
    /// No belief yet: nothing to do, nothing published.
    Idle = 0,
    /// Flying to the assigned cluster.
    Transit = 1,
    /// Casting around the assigned cluster (arrived, nothing detected).
    Search = 2,
    /// Flying upwind after a detection.
    Surge = 3,
    /// Casting crosswind after losing the plume.
    Cast = 4,
}

/// A teammate's last known position.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Teammate {
    /// Its id.
    pub agent: AgentId,
    /// Its position (m, ENU).
    pub position_m: [f64; 3],
    /// When it was heard (ns since mission epoch).
    pub heard_ns: u64,
}

/// The planner's counters.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Counters {
    /// Reassignments computed.
    pub reassignments: u64,
    /// Own measurements at or above the threshold.
    pub detections: u64,
    /// Surges started.
    pub surges: u64,
    /// Casts started after a loss.
    pub casts: u64,
    /// Searches started at the assigned cluster.
    pub searches: u64,
}

/// One plan.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    /// The waypoints (m, ENU), at most `horizon_steps`.
    pub waypoints: Vec<[f64; 3]>,
    /// The behaviour they serve.
    pub behaviour: Behaviour,
    /// The assigned cluster's centroid (m), if any.
    pub target_m: Option<[f64; 2]>,
}

/// The result of one assignment.
#[derive(Debug, Clone, PartialEq)]
pub struct Assignment {
    /// Team in row order (ascending id).
    pub agents: Vec<AgentId>,
    /// The clusters, canonical order.
    pub clusters: Vec<Cluster>,
    /// Cluster index of each agent.
    pub cluster_of: Vec<usize>,
}

/// Clusters `belief` into `team.len()` clusters and assigns the team (sorted by id) to them,
/// minimising the summed horizontal distance. With fewer distinct clusters than robots (a
/// degenerate belief) each robot takes its nearest cluster.
pub fn assign_team(points: &[[f64; 2]], weights: &[f64], team: &[(AgentId, [f64; 3])], max_iterations: usize) -> Option<Assignment> {
    let mut team: Vec<(AgentId, [f64; 3])> = team.to_vec();
    team.sort_by_key(|(a, _)| *a);
    team.dedup_by_key(|(a, _)| *a);
    let clusters = weighted_kmeans(points, weights, team.len(), max_iterations);
    if clusters.is_empty() || team.is_empty() {
        return None;
    }
    let cost: Vec<Vec<f64>> = team
        .iter()
        .map(|(_, p)| clusters.iter().map(|c| horizontal_distance(*p, [c.centroid_m[0], c.centroid_m[1], 0.0])).collect())
        .collect();
    let cluster_of = match hungarian::assign(&cost) {
        Ok(a) => a,
        Err(_) => cost
            .iter()
            .map(|row| row.iter().enumerate().fold((0, f64::INFINITY), |b, (j, &d)| if d < b.1 { (j, d) } else { b }).0)
            .collect(),
    };
    Some(Assignment { agents: team.iter().map(|(a, _)| *a).collect(), clusters, cluster_of })
}

/// The clustering planner of one robot.
#[derive(Debug, Clone)]
pub struct ClusteringPlanner {
    config: Config,
    belief: Option<(Vec<[f64; 2]>, Vec<f64>)>,
    wind_direction_rad: Option<f64>,
    last_detection: Option<(u64, [f64; 3])>,
    target_m: Option<[f64; 2]>,
    next_reassignment_ns: u64,
    behaviour: Behaviour,
    pattern: Option<Route>,
    search_anchor_m: Option<[f64; 2]>,
    last_plan_ns: Option<u64>,
    counters: Counters,
    last_assignment: Option<Assignment>,
}

impl ClusteringPlanner {
    /// A planner with nothing known yet.
    pub fn new(config: Config) -> Result<Self, ConfigError> {
        config.validate()?;
        Ok(Self {
            config,
            belief: None,
            wind_direction_rad: None,
            last_detection: None,
            target_m: None,
            next_reassignment_ns: 0,
            behaviour: Behaviour::Idle,
            pattern: None,
            search_anchor_m: None,
            last_plan_ns: None,
            counters: Counters::default(),
            last_assignment: None,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &Config {
        &self.config
    }

    /// The counters.
    pub fn counters(&self) -> Counters {
        self.counters
    }

    /// The current behaviour.
    pub fn behaviour(&self) -> Behaviour {
        self.behaviour
    }

    /// The last assignment computed.
    pub fn last_assignment(&self) -> Option<&Assignment> {
        self.last_assignment.as_ref()
    }

    /// The newest belief: source positions (x, y) (m) and their weights.
    pub fn set_belief(&mut self, points: Vec<[f64; 2]>, weights: Vec<f64>) {
        self.belief = Some((points, weights));
    }

    /// The newest wind-direction estimate θ (rad, toward, CCW from east); non-finite is ignored.
    pub fn set_wind_direction(&mut self, theta_rad: f64) {
        if theta_rad.is_finite() {
            self.wind_direction_rad = Some(theta_rad);
        }
    }

    /// An own measurement: a detection when `value ≥ detection_threshold`. Returns whether it was one.
    pub fn observe(&mut self, stamp_ns: u64, position_m: [f64; 3], value: f64) -> bool {
        let detection = value.is_finite() && value >= self.config.detection_threshold && position_m.iter().all(|v| v.is_finite());
        if detection {
            self.counters.detections += 1;
            if self.last_detection.is_none_or(|(t, _)| stamp_ns >= t) {
                self.last_detection = Some((stamp_ns, position_m));
            }
        }
        detection
    }

    fn period_ns(&self) -> u64 {
        (1e9 / self.config.replanning_rate_hz).round().max(1.0) as u64
    }

    /// Whether a plan is due at `now_ns`; if so it is recorded.
    pub fn poll_replan(&mut self, now_ns: u64) -> bool {
        let due = self.last_plan_ns.is_none_or(|last| now_ns.saturating_sub(last) >= self.period_ns());
        if due {
            self.last_plan_ns = Some(now_ns);
        }
        due
    }

    /// The next plan instant (none before the first).
    pub fn next_replan_ns(&self) -> Option<u64> {
        self.last_plan_ns.map(|last| last.saturating_add(self.period_ns()))
    }

    fn clamp(&self, p: [f64; 2]) -> [f64; 3] {
        let (lo, hi, m) = (self.config.area_min_m, self.config.area_max_m, self.config.edge_margin_m);
        [p[0].clamp(lo[0] + m, hi[0] - m), p[1].clamp(lo[1] + m, hi[1] - m), self.config.altitude_m]
    }

    /// The cast zig-zag about `anchor`: crosswind vertices of alternating side and growing
    /// half-width, from `cast_initial_amplitude_m` up to `cast_max_amplitude_m`.
    pub fn cast_pattern(&self, anchor: [f64; 2]) -> Vec<[f64; 3]> {
        // crosswind unit: the wind direction turned by 90°; +x when the wind is not known yet
        let crosswind = self.wind_direction_rad.map_or([1.0, 0.0], |t| [-t.sin(), t.cos()]);
        let mut amplitude = self.config.cast_initial_amplitude_m;
        let mut side = 1.0;
        let mut out = Vec::new();
        while amplitude <= self.config.cast_max_amplitude_m * (1.0 + 1e-12) && out.len() < 64 {
            out.push(self.clamp([anchor[0] + side * amplitude * crosswind[0], anchor[1] + side * amplitude * crosswind[1]]));
            side = -side;
            amplitude *= self.config.cast_amplitude_growth;
        }
        out
    }

    fn team(&self, own: (AgentId, [f64; 3]), teammates: &[Teammate], now_ns: u64) -> Vec<(AgentId, [f64; 3])> {
        let timeout_ns = (self.config.teammate_timeout_s * 1e9) as u64;
        let mut team = vec![own];
        for m in teammates {
            if m.agent != own.0 && now_ns.saturating_sub(m.heard_ns) <= timeout_ns && !team.iter().any(|(a, _)| *a == m.agent) {
                team.push((m.agent, m.position_m));
            }
        }
        team
    }

    /// Updates the behaviour at `now_ns` from the own position and the teammates heard, and
    /// returns the waypoints to publish (empty while idle).
    pub fn plan(&mut self, now_ns: u64, own: (AgentId, [f64; 3]), teammates: &[Teammate]) -> Plan {
        let position = own.1;
        // reassignment on the shared schedule (or at once when there is no target)
        if let Some((points, weights)) = &self.belief {
            if self.target_m.is_none() || now_ns >= self.next_reassignment_ns {
                let team = self.team(own, teammates, now_ns);
                if let Some(a) = assign_team(points, weights, &team, self.config.kmeans_max_iterations) {
                    let row = a.agents.iter().position(|&id| id == own.0);
                    if let Some(cluster) = row.and_then(|r| a.cluster_of.get(r)).and_then(|&c| a.clusters.get(c)) {
                        self.target_m = Some(cluster.centroid_m);
                    }
                    self.counters.reassignments += 1;
                    self.last_assignment = Some(a);
                }
                let period_ns = ((self.config.reassignment_period_s * 1e9) as u64).max(1);
                self.next_reassignment_ns = (now_ns / period_ns + 1).saturating_mul(period_ns);
            }
        }
        let detecting = self.last_detection.is_some_and(|(t, _)| now_ns.saturating_sub(t) as f64 * 1e-9 <= self.config.loss_timeout_s);
        let accept = self.config.acceptance_radius_m;
        // transitions
        if detecting && self.wind_direction_rad.is_some() {
            if self.behaviour != Behaviour::Surge {
                self.counters.surges += 1;
            }
            self.behaviour = Behaviour::Surge;
            self.pattern = None;
        } else if self.behaviour == Behaviour::Surge {
            // plume lost: cast about where it was last detected
            let anchor = self.last_detection.map_or([position[0], position[1]], |(_, p)| [p[0], p[1]]);
            self.pattern = Some(Route::new(self.cast_pattern(anchor), false));
            self.behaviour = Behaviour::Cast;
            self.counters.casts += 1;
        }
        if matches!(self.behaviour, Behaviour::Cast | Behaviour::Search) {
            if let Some(p) = self.pattern.as_mut() {
                p.advance(position, accept);
            }
            let done = self.pattern.as_ref().is_none_or(Route::finished);
            // a search whose cluster moved away is abandoned for the new target
            let moved = self.behaviour == Behaviour::Search
                && self
                    .target_m
                    .zip(self.search_anchor_m)
                    .is_some_and(|(t, a)| horizontal_distance([t[0], t[1], 0.0], [a[0], a[1], 0.0]) > self.config.arrival_radius_m);
            if done || moved {
                self.behaviour = Behaviour::Transit;
                self.pattern = None;
            }
        }
        if matches!(self.behaviour, Behaviour::Idle | Behaviour::Transit) {
            match self.target_m {
                None => self.behaviour = Behaviour::Idle,
                Some(t) if horizontal_distance(position, [t[0], t[1], 0.0]) <= self.config.arrival_radius_m => {
                    self.pattern = Some(Route::new(self.cast_pattern(t), false));
                    self.search_anchor_m = Some(t);
                    self.behaviour = Behaviour::Search;
                    self.counters.searches += 1;
                }
                Some(_) => self.behaviour = Behaviour::Transit,
            }
        }
        let (spacing, horizon) = (self.config.waypoint_spacing_m, self.config.horizon_steps);
        let waypoints = match self.behaviour {
            Behaviour::Idle => Vec::new(),
            Behaviour::Transit => match self.target_m {
                Some(t) => Route::new(vec![self.clamp(t)], false).window(position, spacing, horizon),
                None => Vec::new(),
            },
            Behaviour::Search | Behaviour::Cast => self.pattern.as_ref().map_or_else(Vec::new, |p| p.window(position, spacing, horizon)),
            Behaviour::Surge => {
                let theta = self.wind_direction_rad.unwrap_or(0.0);
                let upwind = [-theta.cos(), -theta.sin()];
                (1..=horizon)
                    .map(|k| {
                        let d = spacing * k as f64;
                        self.clamp([position[0] + d * upwind[0], position[1] + d * upwind[1]])
                    })
                    .collect()
            }
        };
        Plan { waypoints, behaviour: self.behaviour, target_m: self.target_m }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const S: u64 = 1_000_000_000;

    fn blob_belief() -> (Vec<[f64; 2]>, Vec<f64>) {
        // two clusters of belief: a heavy one in the south-west, a light one in the north-east
        let mut points = Vec::new();
        let mut weights = Vec::new();
        for i in 0..10 {
            points.push([10.0 + 0.1 * i as f64, 10.0]);
            weights.push(0.07);
            points.push([40.0, 40.0 + 0.1 * i as f64]);
            weights.push(0.03);
        }
        (points, weights)
    }

    #[test]
    fn robots_take_distinct_clusters_minimising_total_distance() {
        let (p, w) = blob_belief();
        // robot 3 is near the north-east blob, robot 1 near the south-west one
        let team = [(3, [38.0, 38.0, 2.0]), (1, [12.0, 12.0, 2.0])];
        let a = assign_team(&p, &w, &team, 50).unwrap();
        assert_eq!(a.agents, vec![1, 3]);
        let c1 = a.clusters[a.cluster_of[0]].centroid_m;
        let c3 = a.clusters[a.cluster_of[1]].centroid_m;
        assert!(c1[0] < 20.0 && c3[0] > 30.0, "{a:?}");
        // the same inputs in another order give the same assignment (agreement)
        let b = assign_team(&p, &w, &[team[1], team[0]], 50).unwrap();
        assert_eq!(a, b);
    }

    #[test]
    fn transit_search_surge_cast_transit() {
        let mut planner = ClusteringPlanner::new(Config::default()).unwrap();
        let own = |p: [f64; 3]| (1, p);
        assert_eq!(planner.plan(0, own([2.0, 2.0, 0.0]), &[]).behaviour, Behaviour::Idle);
        let (p, w) = blob_belief();
        planner.set_belief(p, w);
        planner.set_wind_direction(-std::f64::consts::FRAC_PI_2); // blowing toward −y (south)
                                                                  // alone: one cluster, the weighted mean
        let plan = planner.plan(S, own([2.0, 2.0, 0.0]), &[]);
        assert_eq!(plan.behaviour, Behaviour::Transit);
        let target = plan.target_m.unwrap();
        // 0.7 × (10.45, 10) + 0.3 × (40, 40.45)
        assert!((target[0] - 19.315).abs() < 1e-9 && (target[1] - 19.135).abs() < 1e-9, "{target:?}");
        assert_eq!(plan.waypoints.len(), 5);
        // straight toward the target, 3 m apart, at the altitude
        let d0 = horizontal_distance([2.0, 2.0, 0.0], plan.waypoints[0]);
        assert!(d0 <= 3.0 + 1e-9 && d0 > 2.5);
        let direction = [target[0] - 2.0, target[1] - 2.0];
        // (climbing from the ground to the altitude on the way)
        assert!(plan.waypoints.iter().all(|w| ((w[0] - 2.0) * direction[1] - (w[1] - 2.0) * direction[0]).abs() < 1e-9));
        // arrival: search (cast about the centroid, crosswind = ±x here)
        let plan = planner.plan(2 * S, own([target[0] + 1.0, target[1], 2.0]), &[]);
        assert_eq!(plan.behaviour, Behaviour::Search);
        assert_eq!(planner.counters().searches, 1);
        // a detection: surge upwind (+y), from the current position
        assert!(!planner.observe(2 * S, [20.0, 20.0, 2.0], 0.5));
        assert!(planner.observe(3 * S, [20.0, 20.0, 2.0], 2.0));
        let plan = planner.plan(3 * S, own([20.0, 20.0, 2.0]), &[]);
        assert_eq!(plan.behaviour, Behaviour::Surge);
        for (k, w) in plan.waypoints.iter().enumerate() {
            assert!((w[0] - 20.0).abs() < 1e-9 && (w[1] - (20.0 + 3.0 * (k + 1) as f64)).abs() < 1e-9, "{w:?}");
        }
        // still within the loss timeout: surging
        assert_eq!(planner.plan(7 * S, own([20.0, 30.0, 2.0]), &[]).behaviour, Behaviour::Surge);
        // lost: cast about the last detection, crosswind (±x), growing amplitude
        let plan = planner.plan(9 * S, own([20.0, 35.0, 2.0]), &[]);
        assert_eq!(plan.behaviour, Behaviour::Cast);
        let pattern = planner.cast_pattern([20.0, 20.0]);
        assert_eq!(pattern.len(), 6);
        let mut previous = 0.0;
        for (i, v) in pattern.iter().enumerate() {
            assert!((v[1] - 20.0).abs() < 1e-9);
            let offset = v[0] - 20.0;
            assert_eq!(offset > 0.0, i % 2 == 0, "alternating sides");
            assert!(offset.abs() > previous);
            previous = offset.abs();
        }
        // fly the cast to its end: back to transit
        let mut behaviour = Behaviour::Cast;
        for (i, v) in pattern.iter().enumerate() {
            behaviour = planner.plan((10 + i as u64) * S, own(*v), &[]).behaviour;
        }
        assert_eq!(behaviour, Behaviour::Transit);
        assert_eq!(planner.counters().surges, 1);
        assert_eq!(planner.counters().casts, 1);
    }

    #[test]
    fn reassignment_follows_the_shared_schedule() {
        let mut planner = ClusteringPlanner::new(Config::default()).unwrap();
        let (p, w) = blob_belief();
        planner.set_belief(p, w);
        planner.plan(3 * S, (1, [0.0; 3]), &[]);
        assert_eq!(planner.counters().reassignments, 1);
        planner.plan(9 * S, (1, [0.0; 3]), &[]);
        assert_eq!(planner.counters().reassignments, 1);
        planner.plan(10 * S, (1, [0.0; 3]), &[]);
        assert_eq!(planner.counters().reassignments, 2);
        // a stale teammate is not in the team, a fresh one is
        let mates = [
            Teammate { agent: 4, position_m: [40.0, 40.0, 2.0], heard_ns: 18 * S },
            Teammate { agent: 5, position_m: [0.0; 3], heard_ns: 0 },
        ];
        planner.plan(20 * S, (1, [0.0; 3]), &mates);
        assert_eq!(planner.last_assignment().unwrap().agents, vec![1, 4]);
    }

    #[test]
    fn config_is_strict_and_validated() {
        assert!(toml::from_str::<Config>("detection_threshold = 1.0\n").is_ok());
        assert!(toml::from_str::<Config>("threshold = 1.0\n").is_err());
        assert!(ClusteringPlanner::new(Config { cast_amplitude_growth: 1.0, ..Config::default() }).is_err());
        assert!(ClusteringPlanner::new(Config { horizon_steps: 0, ..Config::default() }).is_err());
        assert!(ClusteringPlanner::new(Config { loss_timeout_s: -1.0, ..Config::default() }).is_err());
        assert!(ClusteringPlanner::new(Config { area_max_m: [1.0, 50.0], ..Config::default() }).is_err());
    }
}
