//! The whole simulated world: a [`Scenario`] and the [`World`] it builds (plume, one autopilot +
//! quadrotor per agent, their sensors, the radio channel and the ground truth).
//!
//! The world is stepped with a fixed physics step by [`World::step_to`]; bytes and samples go in
//! and out through per-agent methods, so the simulator process only moves them to and from
//! iceoryx2 / UDP. One seed gives the same world, bit for bit.

use gas_model::{term, SOURCE_TERM_COUNT};
use ipc_types::SensorKind;
use rand::{RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::autopilot::{Autopilot, AutopilotConfig, FlightMode};
use crate::geo::Geodetic;
use crate::plume::{AnyPlume, FilamentPlume, FilamentPlumeConfig, Plume, RatePlume, RatePlumeConfig};
use crate::quadrotor::{Quadrotor, QuadrotorParams};
use crate::radio::{Radio, RadioConfig, RadioCounters, RadioFrame};
use crate::sensors::{GasSensor, RawSample, SensorsConfig};

/// Which plume the world simulates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PlumeKind {
    /// Eq 8–9 with i.i.d. Poisson encounters (paper Fig 3b).
    Rate,
    /// GADEN-like filaments (paper Fig 3c, Table 1).
    Filament,
}

/// The true source terms, named (the TOML form of α).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SourceTerms {
    /// Source east x_s (m).
    pub x_m: f64,
    /// Source north y_s (m).
    pub y_m: f64,
    /// Source height z_s (m).
    pub z_m: f64,
    /// Release rate Q (eq 8's unit: encounters·m/s with the sensor radius a).
    pub release_rate: f64,
    /// Bulk wind speed v (m/s).
    pub wind_speed_m_s: f64,
    /// Bulk wind direction θ (degrees, the direction the wind blows toward, CCW from east).
    pub wind_direction_deg: f64,
    /// Diffusivity D (m²/s).
    pub diffusivity_m2_s: f64,
    /// Particle lifetime τ (s).
    pub lifetime_s: f64,
}

impl Default for SourceTerms {
    /// The paper's case (a): α = [25, 25, 2.5, 500, 2, 270°, 0.35, 0.75].
    fn default() -> Self {
        Self {
            x_m: 25.0,
            y_m: 25.0,
            z_m: 2.5,
            release_rate: 500.0,
            wind_speed_m_s: 2.0,
            wind_direction_deg: 270.0,
            diffusivity_m2_s: 0.35,
            lifetime_s: 0.75,
        }
    }
}

impl SourceTerms {
    /// α = [x, y, z, Q, v, θ (rad), D, τ] in the `ipc_types` order and units.
    pub fn alpha(&self) -> [f64; SOURCE_TERM_COUNT] {
        let mut a = [0.0; SOURCE_TERM_COUNT];
        a[term::X] = self.x_m;
        a[term::Y] = self.y_m;
        a[term::Z] = self.z_m;
        a[term::RATE] = self.release_rate;
        a[term::WIND_SPEED] = self.wind_speed_m_s;
        a[term::WIND_DIRECTION] = self.wind_direction_deg.to_radians();
        a[term::DIFFUSIVITY] = self.diffusivity_m2_s;
        a[term::LIFETIME] = self.lifetime_s;
        a
    }
}

/// One agent's start.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AgentStart {
    /// Start position (ENU, m). z = 0: on the ground, disarmed (unless `autopilot.start_airborne`).
    pub position_m: [f64; 3],
}

/// A simulation scenario (TOML; every field optional, defaults = the paper's case (a)).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Scenario {
    /// Name for reports.
    pub name: String,
    /// Search area lower-left corner (x, y; m).
    pub area_min_m: [f64; 2],
    /// Search area upper-right corner (x, y; m).
    pub area_max_m: [f64; 2],
    /// The true source terms α_true.
    pub source: SourceTerms,
    /// Which plume: `rate` or `filament`.
    pub plume: PlumeKind,
    /// Rate plume settings.
    pub rate_plume: RatePlumeConfig,
    /// Filament plume settings (Table 1); its source is `source`'s position, its bulk wind
    /// `source`'s v and θ.
    pub filament_plume: FilamentPlumeConfig,
    /// The agents, in id order (agent i has MAVLink system id i + 1).
    pub agents: Vec<AgentStart>,
    /// Geodetic origin of the local ENU frame.
    pub origin: Geodetic,
    /// Vehicle constants (all agents).
    pub vehicle: QuadrotorParams,
    /// Autopilot settings (all agents; `system_id` and `origin` are set per agent / from `origin`).
    pub autopilot: AutopilotConfig,
    /// Gas sensors on each agent.
    pub sensors: SensorsConfig,
    /// The radio channel.
    pub radio: RadioConfig,
    /// Physics / autopilot step (s). 4 ms (250 Hz, PX4's attitude loop rate).
    pub physics_step_s: f64,
    /// Mission length (s). 900 s = the paper's 15-minute flights.
    pub duration_s: f64,
    /// Default seed (the CLI's `--seed` overrides it).
    pub seed: u64,
}

impl Default for Scenario {
    fn default() -> Self {
        Self::paper_case_a()
    }
}

/// Why a scenario could not be used.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    /// The TOML did not parse or has unknown fields.
    #[error("scenario TOML: {0}")]
    Toml(#[from] toml::de::Error),
    /// A value is out of range.
    #[error("scenario field {field}: {reason}")]
    Invalid {
        /// Which field.
        field: &'static str,
        /// What is wrong.
        reason: &'static str,
    },
}

/// Why a scenario file could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioFileError {
    /// The file could not be read.
    #[error("cannot read scenario {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
    /// The file's contents are not a valid scenario.
    #[error("scenario {path}: {source}")]
    Scenario {
        /// The file.
        path: String,
        /// The cause.
        source: ScenarioError,
    },
}

/// Read and validate a scenario TOML file (for the simulator process and the mission CLI; the
/// world itself never touches files).
pub fn scenario_from_file(path: impl AsRef<std::path::Path>) -> Result<Scenario, ScenarioFileError> {
    let path = path.as_ref();
    let shown = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|source| ScenarioFileError::Io { path: shown.clone(), source })?;
    Scenario::from_toml_str(&text).map_err(|source| ScenarioFileError::Scenario { path: shown, source })
}

/// Start positions for `n` agents in the lower-left corner of the area (paper Fig 3a): a grid
/// with 3 m spacing starting 2 m in from the corner, on the ground.
pub fn lower_left_starts(n: usize, area_min_m: [f64; 2]) -> Vec<AgentStart> {
    let columns = (n as f64).sqrt().ceil().max(1.0) as usize;
    (0..n)
        .map(|i| AgentStart {
            position_m: [area_min_m[0] + 2.0 + 3.0 * (i % columns) as f64, area_min_m[1] + 2.0 + 3.0 * (i / columns) as f64, 0.0],
        })
        .collect()
}

impl Scenario {
    /// The paper's case (a): 50 × 50 m, α_true = [25, 25, 2.5, 500, 2, 270°, 0.35, 0.75], 5 robots
    /// in the lower-left corner, rate plume, seed 1.
    pub fn paper_case_a() -> Self {
        Self {
            name: "paper-case-a".to_string(),
            area_min_m: [0.0, 0.0],
            area_max_m: [50.0, 50.0],
            source: SourceTerms::default(),
            plume: PlumeKind::Rate,
            rate_plume: RatePlumeConfig::default(),
            filament_plume: FilamentPlumeConfig::default(),
            agents: lower_left_starts(5, [0.0, 0.0]),
            origin: Geodetic::default(),
            vehicle: QuadrotorParams::default(),
            autopilot: AutopilotConfig::default(),
            sensors: SensorsConfig::default(),
            radio: RadioConfig::default(),
            physics_step_s: 0.004,
            duration_s: 900.0,
            seed: 1,
        }
    }

    /// Parse a scenario from TOML (unknown fields are errors) and validate it.
    pub fn from_toml_str(text: &str) -> Result<Self, ScenarioError> {
        let s: Scenario = toml::from_str(text)?;
        s.validate()?;
        Ok(s)
    }

    /// The scenario as TOML.
    pub fn to_toml_string(&self) -> Result<String, toml::ser::Error> {
        toml::to_string(self)
    }

    /// Replace the agents by `n` agents in the lower-left corner.
    pub fn with_agent_count(mut self, n: usize) -> Self {
        self.agents = lower_left_starts(n, self.area_min_m);
        self
    }

    /// Check ranges.
    pub fn validate(&self) -> Result<(), ScenarioError> {
        let bad = |field, reason| Err(ScenarioError::Invalid { field, reason });
        if !(self.area_max_m[0] > self.area_min_m[0] && self.area_max_m[1] > self.area_min_m[1]) {
            return bad("area_max_m", "must exceed area_min_m");
        }
        if self.agents.is_empty() || self.agents.len() > ipc_types::MAX_AGENTS {
            return bad("agents", "need 1..=MAX_AGENTS agents");
        }
        if !(self.physics_step_s > 1e-5 && self.physics_step_s <= 0.05) {
            return bad("physics_step_s", "must be in (1e-5, 0.05] s");
        }
        if !self.source.alpha().iter().all(|v| v.is_finite()) {
            return bad("source", "must be finite");
        }
        if !self.agents.iter().all(|a| a.position_m.iter().all(|v| v.is_finite())) {
            return bad("agents", "positions must be finite");
        }
        if !(self.duration_s.is_finite() && self.duration_s > 0.0) {
            return bad("duration_s", "must be > 0");
        }
        Ok(())
    }
}

/// One agent's simulated hardware.
#[derive(Debug)]
struct AgentSim {
    autopilot: Autopilot,
    sensors: Vec<GasSensor>,
    samples: Vec<RawSample>,
}

/// What only the report and tests may read.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GroundTruth {
    /// World time (ns since epoch).
    pub time_ns: u64,
    /// True source terms α (radians).
    pub alpha: [f64; SOURCE_TERM_COUNT],
    /// Each agent's true state.
    pub agents: Vec<AgentTruth>,
    /// Current wind (speed m/s, direction rad) of the filament plume; the bulk values for the
    /// rate plume.
    pub wind_speed_m_s: f64,
    /// See `wind_speed_m_s`.
    pub wind_direction_rad: f64,
}

/// One agent's true state.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AgentTruth {
    /// True position (ENU, m).
    pub position_m: [f64; 3],
    /// True velocity (ENU, m/s).
    pub velocity_m_s: [f64; 3],
    /// True attitude (w, x, y, z), world_from_body.
    pub attitude: [f64; 4],
    /// Motors armed.
    pub armed: bool,
    /// In OFFBOARD.
    pub offboard: bool,
}

/// The simulated world.
pub struct World {
    scenario: Scenario,
    alpha: [f64; SOURCE_TERM_COUNT],
    plume: AnyPlume,
    agents: Vec<AgentSim>,
    radio: Radio,
    time_ns: u64,
    step_ns: u64,
}

impl std::fmt::Debug for World {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("World").field("scenario", &self.scenario.name).field("time_ns", &self.time_ns).finish()
    }
}

impl World {
    /// Build the world of `scenario` with randomness from `seed` (the scenario's own `seed` is
    /// only the CLI default). Sub-streams are drawn from one master generator in a fixed order:
    /// plume, radio, then per agent autopilot, MOX, MPS.
    pub fn new(scenario: Scenario, seed: u64) -> Result<Self, ScenarioError> {
        scenario.validate()?;
        let mut master = ChaCha8Rng::seed_from_u64(seed);
        let child = |m: &mut ChaCha8Rng| ChaCha8Rng::seed_from_u64(m.next_u64());
        let alpha = scenario.source.alpha();
        let plume_rng = child(&mut master);
        let plume = match scenario.plume {
            PlumeKind::Rate => AnyPlume::Rate(RatePlume::new(alpha, scenario.rate_plume)),
            PlumeKind::Filament => AnyPlume::Filament(FilamentPlume::new(
                scenario.filament_plume,
                [alpha[term::X], alpha[term::Y], alpha[term::Z]],
                alpha[term::WIND_SPEED],
                alpha[term::WIND_DIRECTION],
                scenario.area_min_m,
                scenario.area_max_m,
                plume_rng,
            )),
        };
        let radio = Radio::new(scenario.radio.clone(), scenario.agents.len(), child(&mut master));
        let mut agents = Vec::with_capacity(scenario.agents.len());
        for (i, start) in scenario.agents.iter().enumerate() {
            let config = AutopilotConfig {
                system_id: (i + 1) as u8,
                origin: scenario.origin,
                control_step_s: scenario.physics_step_s,
                ..scenario.autopilot
            };
            let quad = Quadrotor::new(scenario.vehicle, start.position_m);
            let autopilot = Autopilot::new(config, quad, child(&mut master));
            let mox = GasSensor::new(SensorKind::Mox, scenario.sensors.mox, i, child(&mut master));
            let mps = GasSensor::new(SensorKind::Mps, scenario.sensors.mps, i, child(&mut master));
            agents.push(AgentSim { autopilot, sensors: vec![mox, mps], samples: Vec::new() });
        }
        let step_ns = ((scenario.physics_step_s * 1e9).round() as u64).max(1);
        let mut world = Self { scenario, alpha, plume, agents, radio, time_ns: 0, step_ns };
        world.update_radio_positions();
        Ok(world)
    }

    /// The scenario.
    pub fn scenario(&self) -> &Scenario {
        &self.scenario
    }

    /// Number of agents.
    pub fn agent_count(&self) -> usize {
        self.agents.len()
    }

    /// World time (ns since epoch).
    pub fn time_ns(&self) -> u64 {
        self.time_ns
    }

    /// The physics step (ns).
    pub fn step_ns(&self) -> u64 {
        self.step_ns
    }

    /// Advance physics, plume and sensors in fixed steps up to `now_ns` (a time between steps
    /// runs to the last whole step before it).
    pub fn step_to(&mut self, now_ns: u64) {
        while self.time_ns + self.step_ns <= now_ns {
            let t = self.time_ns + self.step_ns;
            self.plume.advance(t);
            for agent in &mut self.agents {
                agent.autopilot.step_to(t);
                let position = agent.autopilot.quadrotor().state().position_m;
                for sensor in &mut agent.sensors {
                    while sensor.next_sample_ns() <= t {
                        let sample = sensor.sample(&self.plume, position);
                        agent.samples.push(sample);
                    }
                }
            }
            self.time_ns = t;
            self.update_radio_positions();
        }
    }

    fn update_radio_positions(&mut self) {
        let positions: Vec<[f64; 3]> = self.agents.iter().map(|a| a.autopilot.quadrotor().state().position_m).collect();
        self.radio.set_positions(&positions);
    }

    /// Bytes from agent `agent`'s companion (controller) to its autopilot. Unknown agents are
    /// ignored (returns false).
    pub fn feed_mavlink(&mut self, agent: usize, bytes: &[u8], now_ns: u64) -> bool {
        match self.agents.get_mut(agent) {
            Some(a) => {
                a.autopilot.feed(bytes, now_ns);
                true
            }
            None => false,
        }
    }

    /// Bytes from agent `agent`'s autopilot to its companion, stamped ≤ `now_ns`.
    pub fn poll_mavlink(&mut self, agent: usize, now_ns: u64) -> Vec<u8> {
        self.agents.get_mut(agent).map(|a| a.autopilot.poll_outgoing(now_ns)).unwrap_or_default()
    }

    /// The raw sensor samples taken since the last call, for agent `agent`, in time order.
    pub fn take_sensor_samples(&mut self, agent: usize) -> Vec<RawSample> {
        self.agents.get_mut(agent).map(|a| std::mem::take(&mut a.samples)).unwrap_or_default()
    }

    /// Earliest pending sensor sample time over all agents (for event-driven lockstep).
    pub fn next_sensor_sample_ns(&self) -> u64 {
        self.agents.iter().flat_map(|a| a.sensors.iter().map(|s| s.next_sample_ns())).min().unwrap_or(u64::MAX)
    }

    /// When the next telemetry message of any agent's autopilot is produced (ns since the
    /// epoch): the first future physics step at or after the earliest one due (`u64::MAX`
    /// without agents).
    pub fn next_telemetry_ns(&self) -> u64 {
        let due = self.agents.iter().map(|a| a.autopilot.next_telemetry_ns()).min().unwrap_or(u64::MAX);
        self.next_step_at_or_after(due)
    }

    /// The first physics step that has not run yet and is at or after `t_ns`: what `step_to`
    /// must reach to process an event due at `t_ns`. Never earlier than the next step (an
    /// event already due is handled by the next step), and `u64::MAX` stays `u64::MAX`.
    pub fn next_step_at_or_after(&self, t_ns: u64) -> u64 {
        if t_ns == u64::MAX {
            return u64::MAX;
        }
        let next_step = self.time_ns.saturating_add(self.step_ns);
        t_ns.div_ceil(self.step_ns).saturating_mul(self.step_ns).max(next_step)
    }

    /// A radio frame broadcast by agent `from`'s gateway.
    pub fn radio_send(&mut self, from: usize, bytes: &[u8], now_ns: u64) {
        self.radio.send(from, bytes, now_ns);
    }

    /// Radio frames arriving at or before `now_ns`.
    pub fn radio_deliver(&mut self, now_ns: u64) -> Vec<RadioFrame> {
        self.radio.deliver(now_ns)
    }

    /// When the next radio frame arrives.
    pub fn next_radio_delivery_ns(&self) -> Option<u64> {
        self.radio.next_delivery_ns()
    }

    /// Radio counters.
    pub fn radio_counters(&self) -> &RadioCounters {
        self.radio.counters()
    }

    /// Change the radio settings mid-mission (blackout tests).
    pub fn set_radio_config(&mut self, config: RadioConfig) {
        self.radio.set_config(config);
    }

    /// The autopilot of agent `agent`.
    pub fn autopilot(&self, agent: usize) -> Option<&Autopilot> {
        self.agents.get(agent).map(|a| &a.autopilot)
    }

    /// The plume (maps: `expected(position)`).
    pub fn plume(&self) -> &AnyPlume {
        &self.plume
    }

    /// The true source terms α.
    pub fn alpha(&self) -> &[f64; SOURCE_TERM_COUNT] {
        &self.alpha
    }

    /// The ground truth now.
    pub fn ground_truth(&self) -> GroundTruth {
        let (wind_speed_m_s, wind_direction_rad) = match &self.plume {
            AnyPlume::Filament(f) => (f.wind().speed_m_s(), f.wind().direction_rad()),
            AnyPlume::Rate(_) => (self.alpha[term::WIND_SPEED], self.alpha[term::WIND_DIRECTION]),
        };
        GroundTruth {
            time_ns: self.time_ns,
            alpha: self.alpha,
            agents: self
                .agents
                .iter()
                .map(|a| {
                    let s = a.autopilot.quadrotor().state();
                    AgentTruth {
                        position_m: s.position_m,
                        velocity_m_s: s.velocity_m_s,
                        attitude: s.attitude,
                        armed: a.autopilot.armed(),
                        offboard: a.autopilot.mode() == FlightMode::Offboard,
                    }
                })
                .collect(),
            wind_speed_m_s,
            wind_direction_rad,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::autopilot::companion::*;
    use crate::autopilot::PX4_MAIN_MODE_OFFBOARD;

    /// Fly every agent of a world to a point 4 m downwind of the source via MAVLink, collect
    /// everything that comes out. Returns a digest-like transcript.
    fn run(scenario: Scenario, seed: u64, seconds: u64) -> (Vec<u8>, Vec<RawSample>, GroundTruth) {
        let mut world = World::new(scenario, seed).unwrap_or_else(|e| panic!("{e}"));
        let n = world.agent_count();
        let mut mavlink_out = Vec::new();
        let mut samples = Vec::new();
        let step = 50_000_000u64;
        let mut t = 0;
        while t < seconds * 1_000_000_000 {
            t += step;
            world.step_to(t);
            for a in 0..n {
                let target = [22.0 + a as f64, 21.0, 2.5];
                world.feed_mavlink(a, &encode(&position_target_enu((a + 1) as u8, target, 0.0), 0), t);
                if t == 1_500_000_000 {
                    world.feed_mavlink(a, &encode(&set_mode((a + 1) as u8, PX4_MAIN_MODE_OFFBOARD, 0), 1), t);
                    world.feed_mavlink(a, &encode(&arm((a + 1) as u8, true), 2), t);
                }
                mavlink_out.extend(world.poll_mavlink(a, t));
                samples.extend(world.take_sensor_samples(a));
                world.radio_send(a, &[a as u8; 40], t);
            }
            for f in world.radio_deliver(t) {
                mavlink_out.extend(f.bytes);
            }
        }
        (mavlink_out, samples, world.ground_truth())
    }

    #[test]
    fn same_seed_same_world_and_seed_matters() {
        for kind in [PlumeKind::Rate, PlumeKind::Filament] {
            let scenario = Scenario { plume: kind, ..Scenario::paper_case_a() };
            let a = run(scenario.clone(), 3, 20);
            let b = run(scenario.clone(), 3, 20);
            assert_eq!(a.0, b.0);
            assert_eq!(a.1, b.1);
            assert_eq!(a.2, b.2);
            let c = run(scenario, 4, 20);
            assert_ne!(a.1, c.1, "a different seed must change the samples");
        }
    }

    #[test]
    fn agents_fly_into_the_plume_and_sense_it() {
        let (_, samples, truth) = run(Scenario::paper_case_a(), 1, 40);
        for (a, agent) in truth.agents.iter().enumerate() {
            assert!(agent.armed && agent.offboard);
            let target = [22.0 + a as f64, 21.0, 2.5];
            let d: f64 = agent.position_m.iter().zip(target).map(|(p, t)| (p - t).powi(2)).sum::<f64>().sqrt();
            // within the navigation error (0.3 m / 0.5 m std) of the target
            assert!(d < 2.5, "agent {a} at {:?}", agent.position_m);
        }
        // Agent 3 hovers 4 m downwind on the plume axis (x = 25): eq 8 ≈ 11/s there, i.e.
        // ≈ 5.5 encounters per 0.5 s MOX sample window; the lagged MOX reading rises toward it.
        let mox: Vec<&RawSample> = samples.iter().filter(|s| s.agent == 3 && s.sensor_kind() == Some(SensorKind::Mox)).collect();
        assert_eq!(mox.len(), 80);
        let last = mox.last().map(|s| s.true_lagged).unwrap_or(0.0);
        assert!(last > 2.0, "MOX reading {last}");
        // Agent 0 at x = 22 (3 m off-axis) sees far less.
        let mox0 = samples.iter().rfind(|s| s.agent == 0 && s.sensor_kind() == Some(SensorKind::Mox));
        assert!(mox0.map(|s| s.true_lagged).unwrap_or(1.0) < last);
    }

    #[test]
    fn scenario_toml_roundtrip_and_unknown_fields() {
        let s = Scenario::paper_case_a();
        let text = s.to_toml_string().unwrap_or_else(|e| panic!("{e}"));
        let back = Scenario::from_toml_str(&text).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(back, s);
        let partial = Scenario::from_toml_str("plume = \"filament\"\n[source]\nx_m = 10.0\n").unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(partial.plume, PlumeKind::Filament);
        assert_eq!(partial.source.x_m, 10.0);
        assert_eq!(partial.source.y_m, 25.0);
        assert!(Scenario::from_toml_str("bogus = 1").is_err());
        assert!(Scenario::from_toml_str("agents = []").is_err());
        let alpha = s.source.alpha();
        assert!((alpha[term::WIND_DIRECTION] - 1.5 * std::f64::consts::PI).abs() < 1e-12);
        assert_eq!(s.agents.len(), 5);
        assert!(s.agents.iter().all(|a| a.position_m[0] < 10.0 && a.position_m[1] < 10.0));
    }
}
