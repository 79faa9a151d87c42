//! Raster scanning (paper 5.1, after He et al. 2019): the search area is split evenly among the
//! robots and each robot raster-scans its part with eight passes, its measurements going to the
//! same estimator as DeMAIT's.
//!
//! # Reading of the method
//! * **Split.** The area `[area_min_m, area_max_m]` is cut into `team_size` equal strips along x
//!   (east); robot `robot_index` takes strip `robot_index` (0 = westmost). The strips are
//!   disjoint except for shared edges and their union is the area.
//! * **Passes.** Each strip is scanned by `passes` (8) lanes parallel to y (north), at the
//!   centres of `passes` equal sub-strips, so every point of the strip is within half a lane
//!   spacing of a lane (the best coverage eight passes can give). Lanes run from
//!   `area_min_m[1] + edge_margin_m` to `area_max_m[1] − edge_margin_m`, alternating direction
//!   (boustrophedon), all at `altitude_m`.
//! * **Repeat.** After the last lane the robot flies the same lanes back in reverse order (no
//!   empty transit across the strip), then starts over: the scan is a cycle.
//! * **Waypoints.** The robot's route is the cycle of lane end points. A vertex counts as reached
//!   when the vehicle comes within `acceptance_radius_m` of it; the published waypoints are the
//!   next `horizon_steps` points toward the following vertices, legs cut every
//!   `waypoint_spacing_m` so the minimum-snap trajectory through them stays on the lanes.
//!   The paper does not say in which direction the area is split nor how the robots get to their
//!   strips: here they fly straight from their start to the first lane's start.

use crate::route::Route;
use serde::{Deserialize, Serialize};

/// Configuration of the raster planner of one robot.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// South-west corner of the search area (m, ENU x/y); the paper's 50 m × 50 m default,
    /// `demait mission` sets the scenario's.
    pub area_min_m: [f64; 2],
    /// North-east corner of the search area (m, ENU x/y).
    pub area_max_m: [f64; 2],
    /// Robots sharing the area (strips); 5: the paper's default team. The mission sets its team size.
    pub team_size: u32,
    /// This robot's strip, 0-based from the west; the mission sets the agent id (robots 0..n).
    pub robot_index: u32,
    /// Lanes (passes) per strip; 8: "a total of eight passes" (paper 5.1).
    pub passes: u32,
    /// Scanning altitude (m); 2 m: the middle of the paper's 1–3 m source heights, inside the
    /// MI planner's 1–4 m waypoint band, so both planners sample the same layer of the plume.
    pub altitude_m: f64,
    /// Distance kept from the area's south and north edges by the lanes' ends (m); 1 m keeps
    /// the turn inside the controller's geofence (the area) even with ~0.5 m tracking error.
    pub edge_margin_m: f64,
    /// Longest leg between two published waypoints (m); 5 m: with 5 waypoints the window reaches
    /// 25 m ahead, more than the ~10 m a 3.5 m/s vehicle needs to stop, so it never brakes on a lane.
    pub waypoint_spacing_m: f64,
    /// A lane end counts as reached within this distance (m); 1.5 m: three times the
    /// controller's typical tracking error, well below the smallest lane spacing (1.25 m between
    /// lanes only for 5 robots on 50 m: then a skipped vertex is caught on the next lane anyway).
    pub acceptance_radius_m: f64,
    /// Waypoints per message (T); 5, the MI planner's horizon, at most `MAX_HORIZON`.
    pub horizon_steps: usize,
    /// Publication rate (Hz); 1 Hz: the next lane points each second keep the trajectory ahead of a
    /// 3.5 m/s vehicle, and the baselines' campaign figures were taken at it (Table 2, with the MI
    /// planner at f_p = 1 Hz; the MI planner's default f_p is 0.5 Hz).
    pub replanning_rate_hz: f64,
}

impl Default for Config {
    fn default() -> Self {
        Self {
            area_min_m: [0.0, 0.0],
            area_max_m: [50.0, 50.0],
            team_size: 5,
            robot_index: 0,
            passes: 8,
            altitude_m: 2.0,
            edge_margin_m: 1.0,
            waypoint_spacing_m: 5.0,
            acceptance_radius_m: 1.5,
            horizon_steps: 5,
            replanning_rate_hz: 1.0,
        }
    }
}

/// Why a raster configuration is invalid.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    /// The area is empty, inverted or not finite, or the margins leave no lane.
    #[error("area {min:?}..{max:?} with edge margin {margin} m leaves no lane")]
    Area {
        /// South-west corner.
        min: [f64; 2],
        /// North-east corner.
        max: [f64; 2],
        /// Edge margin.
        margin: f64,
    },
    /// `team_size` is 0 or `robot_index` is not below it.
    #[error("robot_index {robot_index} must be below team_size {team_size} (≥ 1)")]
    Team {
        /// Robot index.
        robot_index: u32,
        /// Team size.
        team_size: u32,
    },
    /// `passes` is 0 or absurdly large.
    #[error("passes {0} must be in 1..=1000")]
    Passes(u32),
    /// `horizon_steps` is 0 or beyond `MAX_HORIZON`.
    #[error("horizon_steps {0} must be in 1..={max}", max = ipc_types::MAX_HORIZON)]
    Horizon(usize),
    /// A length or rate is not finite and positive (or ≥ 0 for the margin).
    #[error("{name} = {value} must be finite and positive")]
    NotPositive {
        /// The field.
        name: &'static str,
        /// Its value.
        value: f64,
    },
}

impl Config {
    /// Checks every field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        for (name, value) in [
            ("altitude_m", self.altitude_m),
            ("waypoint_spacing_m", self.waypoint_spacing_m),
            ("acceptance_radius_m", self.acceptance_radius_m),
            ("replanning_rate_hz", self.replanning_rate_hz),
        ] {
            if !(value.is_finite() && value > 0.0) {
                return Err(ConfigError::NotPositive { name, value });
            }
        }
        let margin = self.edge_margin_m;
        let (min, max) = (self.area_min_m, self.area_max_m);
        let finite = min.iter().chain(&max).all(|v| v.is_finite());
        if !(finite && margin.is_finite() && margin >= 0.0 && max[0] > min[0] && max[1] - min[1] > 2.0 * margin) {
            return Err(ConfigError::Area { min, max, margin });
        }
        if self.team_size == 0 || self.robot_index >= self.team_size {
            return Err(ConfigError::Team { robot_index: self.robot_index, team_size: self.team_size });
        }
        if self.passes == 0 || self.passes > 1000 {
            return Err(ConfigError::Passes(self.passes));
        }
        if self.horizon_steps == 0 || self.horizon_steps > ipc_types::MAX_HORIZON {
            return Err(ConfigError::Horizon(self.horizon_steps));
        }
        Ok(())
    }

    /// The strip of robot `index` of the team: (south-west, north-east) corners (m).
    pub fn strip(&self, index: u32) -> ([f64; 2], [f64; 2]) {
        let width = (self.area_max_m[0] - self.area_min_m[0]) / f64::from(self.team_size.max(1));
        let west = self.area_min_m[0] + width * f64::from(index);
        // the last strip ends exactly on the area's edge (no rounding gap)
        let east = if index + 1 >= self.team_size { self.area_max_m[0] } else { self.area_min_m[0] + width * f64::from(index + 1) };
        ([west, self.area_min_m[1]], [east, self.area_max_m[1]])
    }

    /// The lanes of robot `index`: (start, end) in flight order for the first sweep.
    pub fn lanes(&self, index: u32) -> Vec<([f64; 3], [f64; 3])> {
        let (sw, ne) = self.strip(index);
        let spacing = (ne[0] - sw[0]) / f64::from(self.passes.max(1));
        let (south, north) = (self.area_min_m[1] + self.edge_margin_m, self.area_max_m[1] - self.edge_margin_m);
        (0..self.passes)
            .map(|k| {
                let x = sw[0] + spacing * (f64::from(k) + 0.5);
                let (a, b) = if k % 2 == 0 { (south, north) } else { (north, south) };
                ([x, a, self.altitude_m], [x, b, self.altitude_m])
            })
            .collect()
    }
}

/// The raster planner of one robot: its cyclic route and the publication timer.
#[derive(Debug, Clone)]
pub struct RasterPlanner {
    config: Config,
    route: Route,
    last_plan_ns: Option<u64>,
}

impl RasterPlanner {
    /// Builds the route of robot `config.robot_index`.
    pub fn new(config: Config) -> Result<Self, ConfigError> {
        config.validate()?;
        let lanes = config.lanes(config.robot_index);
        let forward: Vec<[f64; 3]> = lanes.iter().flat_map(|(a, b)| [*a, *b]).collect();
        // there and back: the reverse sweep, without repeating the turning vertex at either end
        let mut cycle = forward.clone();
        cycle.extend(forward.iter().rev().skip(1).take(forward.len().saturating_sub(2)));
        Ok(Self { config, route: Route::new(cycle, true), last_plan_ns: None })
    }

    /// The configuration.
    pub fn config(&self) -> &Config {
        &self.config
    }

    /// The route (lane end points of one full cycle, there and back).
    pub fn route(&self) -> &Route {
        &self.route
    }

    /// Marks the lane ends reached from the vehicle's `position`; returns how many.
    pub fn advance(&mut self, position: [f64; 3]) -> usize {
        self.route.advance(position, self.config.acceptance_radius_m)
    }

    /// The waypoints to publish from `position` (T of them).
    pub fn waypoints(&self, position: [f64; 3]) -> Vec<[f64; 3]> {
        self.route.window(position, self.config.waypoint_spacing_m, self.config.horizon_steps)
    }

    fn period_ns(&self) -> u64 {
        (1e9 / self.config.replanning_rate_hz).round().max(1.0) as u64
    }

    /// Whether a publication is due at `now_ns`; if so it is recorded.
    pub fn poll_replan(&mut self, now_ns: u64) -> bool {
        let due = self.last_plan_ns.is_none_or(|last| now_ns.saturating_sub(last) >= self.period_ns());
        if due {
            self.last_plan_ns = Some(now_ns);
        }
        due
    }

    /// The next publication instant (none before the first).
    pub fn next_replan_ns(&self) -> Option<u64> {
        self.last_plan_ns.map(|last| last.saturating_add(self.period_ns()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn config(n: u32, index: u32) -> Config {
        Config { area_min_m: [-10.0, 5.0], area_max_m: [90.0, 65.0], team_size: n, robot_index: index, ..Config::default() }
    }

    proptest! {
        /// Every point of the area lies in some strip, and within half a lane spacing (in x) of
        /// a lane of that strip whose y-extent covers it up to the edge margin.
        #[test]
        fn strips_cover_the_area_and_lanes_cover_the_strips(n in 1u32..=10, u in 0.0f64..=1.0, v in 0.0f64..=1.0) {
            let c = config(n, 0);
            let p = [c.area_min_m[0] + u * 100.0, c.area_min_m[1] + v * 60.0];
            let owners: Vec<u32> = (0..n).filter(|&i| {
                let (sw, ne) = c.strip(i);
                p[0] >= sw[0] && p[0] <= ne[0] && p[1] >= sw[1] && p[1] <= ne[1]
            }).collect();
            prop_assert!(!owners.is_empty());
            let owner = owners[0];
            let half_spacing = 100.0 / f64::from(n) / 8.0 / 2.0;
            let lanes = c.lanes(owner);
            let near = lanes.iter().any(|(a, _)| (a[0] - p[0]).abs() <= half_spacing + 1e-9);
            prop_assert!(near);
            for (a, b) in &lanes {
                prop_assert!((a[1].min(b[1]) - (c.area_min_m[1] + c.edge_margin_m)).abs() < 1e-12);
                prop_assert!((a[1].max(b[1]) - (c.area_max_m[1] - c.edge_margin_m)).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn eight_lanes_per_strip_inside_it_and_strips_tile_the_area() {
        for n in 1..=10 {
            let c = config(n, 0);
            let mut east = c.area_min_m[0];
            let mut width_sum = 0.0;
            for i in 0..n {
                let (sw, ne) = c.strip(i);
                assert_eq!(sw[0], east, "strips are contiguous");
                east = ne[0];
                width_sum += ne[0] - sw[0];
                assert!(((ne[0] - sw[0]) - 100.0 / f64::from(n)).abs() < 1e-9, "strips are equal");
                let lanes = c.lanes(i);
                assert_eq!(lanes.len(), 8);
                for (k, (a, b)) in lanes.iter().enumerate() {
                    assert!(a[0] > sw[0] && a[0] < ne[0] && a[0] == b[0]);
                    assert_eq!(a[2], 2.0);
                    // boustrophedon: lanes alternate direction
                    assert_eq!(b[1] > a[1], k % 2 == 0);
                }
            }
            assert_eq!(east, c.area_max_m[0]);
            assert!((width_sum - 100.0).abs() < 1e-9);
        }
    }

    #[test]
    fn route_is_there_and_back_and_advances_as_the_vehicle_reaches_vertices() {
        let mut p = RasterPlanner::new(config(4, 2)).unwrap();
        let lanes = config(4, 2).lanes(2);
        let v = p.route().vertices().to_vec();
        assert_eq!(v.len(), 16 + 14);
        assert_eq!(v[0], lanes[0].0);
        assert_eq!(v[15], lanes[7].1);
        assert_eq!(v[16], lanes[7].0);
        assert_eq!(*v.last().unwrap(), lanes[0].1);
        // far away: the window heads for the first lane start, nothing reached
        let start = [0.0, 0.0, 0.0];
        assert_eq!(p.advance(start), 0);
        let w = p.waypoints(start);
        assert_eq!(w.len(), 5);
        // fly the whole cycle twice, vertex by vertex
        for lap in 0..2 {
            for (i, vertex) in v.iter().enumerate() {
                let near = [vertex[0] + 0.5, vertex[1], vertex[2]];
                assert_eq!(p.route().next_index(), i, "lap {lap}");
                // not yet reached: the window starts at this vertex
                assert_eq!(p.waypoints(near)[0], *vertex);
                assert_eq!(p.advance(near), 1);
                // reached: the window heads for the following vertex, legs ≤ the spacing
                let after = p.waypoints(near);
                let following = v[(i + 1) % v.len()];
                assert_eq!(after.len(), 5);
                assert!(!after.contains(vertex));
                let leg = crate::route::distance(near, following);
                let step = crate::route::distance(near, after[0]);
                assert!(step <= 5.0 + 1e-9 && step <= leg + 1e-9);
                assert!(crate::route::distance(after[0], following) < leg);
                assert!(after.iter().all(|w| w[2] == 2.0));
            }
        }
        assert_eq!(p.route().reached_count(), 2 * v.len() as u64);
    }

    #[test]
    fn config_is_strict_and_validated() {
        assert!(toml::from_str::<Config>("passes = 8\nteam_size = 3\nrobot_index = 2\n").is_ok());
        assert!(toml::from_str::<Config>("pases = 8\n").is_err());
        assert!(RasterPlanner::new(Config { robot_index: 5, ..Config::default() }).is_err());
        assert!(RasterPlanner::new(Config { team_size: 0, ..Config::default() }).is_err());
        assert!(RasterPlanner::new(Config { horizon_steps: 11, ..Config::default() }).is_err());
        assert!(RasterPlanner::new(Config { area_max_m: [50.0, 1.5], ..Config::default() }).is_err());
        assert!(RasterPlanner::new(Config { altitude_m: f64::NAN, ..Config::default() }).is_err());
    }

    #[test]
    fn publishes_at_the_configured_rate() {
        let mut p = RasterPlanner::new(Config::default()).unwrap();
        assert_eq!(p.next_replan_ns(), None);
        assert!(p.poll_replan(5));
        assert!(!p.poll_replan(999_999_999));
        assert!(p.poll_replan(1_000_000_005));
        assert_eq!(p.next_replan_ns(), Some(2_000_000_005));
    }
}
