//! The controller stage in the in-process host, talking MAVLink through an in-memory link to the
//! simulator's emulated PX4 (`sim::autopilot`), driven by a small lockstep harness loop.
//!
//! The vehicle starts disarmed on the ground. A fake planner stage republishes one trajectory
//! (hover at 5 m, then a step 3 m east / 2 m north) every second. Checked: the OFFBOARD/arm
//! sequence completes, the hover and the step are flown to a stated tolerance, `VehicleState`
//! follows the autopilot's telemetry, then the watchdog's two degraded modes show in the health
//! counters: stale trajectory → hold (within 200 ms of the age limit), lost telemetry →
//! set-points withheld, after which the autopilot's own offboard-loss failsafe takes over.

use controller::stage::{ControllerStage, StageConfig};
use controller::transport::{memory_link_pair, MemoryLink};
use controller::SetpointMode;
use ipc_types::{StageKind, TrajectoryTopic, VehicleStateTopic};
use rand_chacha::rand_core::SeedableRng;
use runtime::link::DatagramLink;
use runtime::memory::InProcess;
use runtime::{Context, Output, PortDeclarations, Stage, StageError};
use sim::autopilot::{Autopilot, AutopilotConfig, FlightMode};
use sim::quadrotor::{Quadrotor, QuadrotorParams};

const MS: u64 = 1_000_000;
const S: u64 = 1_000_000_000;
const AGENT: u32 = 1;
const HOVER_M: [f64; 3] = [0.0, 0.0, 5.0];
const STEP_M: [f64; 3] = [3.0, 2.0, 5.0];
/// The step happens at this mission time.
const STEP_AT_S: f64 = 8.0;

/// A fake planner: republishes the same trajectory (fixed `start_ns` = 0) with a fresh stamp
/// every second until `stop_ns`.
struct Planner {
    out: Output<TrajectoryTopic>,
    next_ns: u64,
    stop_ns: u64,
    seq: u64,
}

impl Stage for Planner {
    fn kind(&self) -> StageKind {
        StageKind::TrajectoryPlanner
    }
    fn step(&mut self, ctx: &mut dyn Context) -> Result<(), StageError> {
        let now = ctx.now_ns();
        if now < self.next_ns || now >= self.stop_ns {
            return Ok(());
        }
        self.next_ns = now + S;
        self.seq += 1;
        let seq = self.seq;
        ctx.publish(self.out, |m| {
            m.header.agent = AGENT;
            m.header.seq = seq;
            m.header.stamp_ns = now;
            m.header.origin_ns = now;
            m.start_ns = 0;
            m.segment_count = 2;
            m.coefficient_count = 1;
            m.durations_s[0] = STEP_AT_S;
            m.durations_s[1] = 1.0;
            for axis in 0..3 {
                m.coefficients[0][axis][0] = HOVER_M[axis];
                m.coefficients[1][axis][0] = STEP_M[axis];
            }
        })?;
        Ok(())
    }
    fn next_wakeup_ns(&self) -> Option<u64> {
        (self.next_ns < self.stop_ns).then_some(self.next_ns)
    }
}

struct Harness {
    host: InProcess,
    autopilot: Autopilot,
    sim_end: MemoryLink,
    now_ns: u64,
    /// When false, autopilot bytes are not delivered to the controller (telemetry lost).
    deliver_telemetry: bool,
}

impl Harness {
    fn new(mode: SetpointMode, planner_stop_ns: u64) -> Self {
        let (controller_end, sim_end) = memory_link_pair();
        let mut host = InProcess::new();
        let mut ports = PortDeclarations::new();
        let planner = Planner { out: ports.output::<TrajectoryTopic>(AGENT), next_ns: 0, stop_ns: planner_stop_ns, seq: 0 };
        host.add(Box::new(planner), ports, 0);
        let mut ports = PortDeclarations::new();
        // The test planner publishes at 1 Hz, so its hold is three missed replans at that rate,
        // 3 s (the default, 6 s, is three at the MI planner's f_p = 0.5 Hz).
        let control = controller::Config { mode, trajectory_max_age_s: 3.0, ..controller::Config::default() };
        let config = StageConfig { control, ..StageConfig::default() };
        let stage = ControllerStage::new_with_link(config, AGENT, &mut ports, Box::new(controller_end)).expect("stage");
        host.add(Box::new(stage), ports, 0);
        // Navigation error off so the tolerance is about control, not the emulated EKF.
        let autopilot_config = AutopilotConfig {
            system_id: (AGENT + 1) as u8,
            navigation_error_horizontal_std_m: 0.0,
            navigation_error_vertical_std_m: 0.0,
            ..AutopilotConfig::default()
        };
        let quadrotor = Quadrotor::new(QuadrotorParams::default(), [0.0, 0.0, 0.0]);
        let autopilot = Autopilot::new(autopilot_config, quadrotor, rand_chacha::ChaCha8Rng::seed_from_u64(3));
        Self { host, autopilot, sim_end, now_ns: 0, deliver_telemetry: true }
    }

    /// One 10 ms harness tick: physics, telemetry to the controller, the stages, set-points back.
    fn tick(&mut self) {
        self.now_ns += 10 * MS;
        let t = self.now_ns;
        self.autopilot.step_to(t);
        let telemetry = self.autopilot.poll_outgoing(t);
        if self.deliver_telemetry {
            self.sim_end.send(&telemetry).expect("memory link");
        }
        self.host.tick(t).expect("tick");
        while let Some(commands) = self.sim_end.try_recv().expect("memory link") {
            self.autopilot.feed(&commands, t);
        }
    }

    fn run_until(&mut self, t_ns: u64) {
        while self.now_ns < t_ns {
            self.tick();
        }
    }

    fn counter(&self, name: &str) -> u64 {
        let stage = self.host.stages().nth(1).expect("controller stage");
        let mut value = None;
        stage.counters(&mut |n, v| {
            if n == name {
                value = Some(v);
            }
        });
        value.unwrap_or_else(|| panic!("no counter {name}"))
    }

    fn position(&self) -> [f64; 3] {
        self.autopilot.estimated_position_m()
    }
}

fn distance(a: [f64; 3], b: [f64; 3]) -> f64 {
    (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f64>().sqrt()
}

fn speed(h: &Harness) -> f64 {
    h.autopilot.quadrotor().state().velocity_m_s.iter().map(|v| v * v).sum::<f64>().sqrt()
}

/// Flies the hover and the step; `max_overshoot_m` is the mode's bound on passing the step target.
fn fly_hover_and_step(mode: SetpointMode, max_overshoot_m: f64) -> Harness {
    let mut h = Harness::new(mode, 18 * S);
    let mut probe = h.host.probe::<VehicleStateTopic>(AGENT);
    // OFFBOARD is requested after 1.5 s of set-points (PX4 wants > 1 s), then arm.
    h.run_until(3 * S);
    assert_eq!(h.autopilot.mode(), FlightMode::Offboard, "{:?}", h.autopilot);
    assert!(h.autopilot.armed());
    assert_eq!(h.counter("offboard_phase"), 3);
    assert_eq!(h.counter("safety_mode"), 0, "tracking");

    // Hover: 5 s after the 3 s sequence. Tolerance 0.2 m and 0.1 m/s.
    h.run_until((STEP_AT_S * 1e9) as u64);
    let hover_error = distance(h.position(), HOVER_M);
    eprintln!("{mode:?}: hover error {hover_error:.3} m, speed {:.3} m/s", speed(&h));
    assert!(hover_error < 0.2, "hover error {hover_error} m at {:?}", h.position());
    assert!(speed(&h) < 0.1);

    // Step of 3.6 m: settled within 8 s to 0.2 m and 0.1 m/s, overshoot bounded per mode.
    let mut overshoot: f64 = 0.0;
    let direction = [STEP_M[0] - HOVER_M[0], STEP_M[1] - HOVER_M[1], 0.0];
    let length = distance(STEP_M, HOVER_M);
    while h.now_ns < 16 * S {
        h.tick();
        let p = h.position();
        let along = (0..3).map(|k| (p[k] - HOVER_M[k]) * direction[k]).sum::<f64>() / length;
        overshoot = overshoot.max(along - length);
    }
    let step_error = distance(h.position(), STEP_M);
    eprintln!("{mode:?}: step error {step_error:.3} m, overshoot {overshoot:.3} m, speed {:.3} m/s", speed(&h));
    assert!(step_error < 0.2, "step error {step_error} m at {:?}", h.position());
    assert!(overshoot < max_overshoot_m, "overshoot {overshoot} m");
    assert!(speed(&h) < 0.1);

    // VehicleState follows the telemetry: stamps increase, the last one is where the autopilot is
    // (GPS at 10 Hz: within 100 ms of motion, < 1 cm when hovering).
    let mut count = 0;
    let mut last_stamp = 0;
    let mut last_position = [f64::NAN; 3];
    let mut armed_seen = false;
    probe.drain(|m| {
        assert!(m.header.stamp_ns >= last_stamp);
        assert_eq!(m.header.agent, AGENT);
        last_stamp = m.header.stamp_ns;
        last_position = m.position_m;
        armed_seen |= m.armed == 1 && m.offboard == 1;
        count += 1;
    });
    // 50 Hz attitude telemetry for 16 s: about 800 changes.
    assert!(count > 700, "{count} vehicle states");
    assert!(armed_seen);
    assert!(distance(last_position, h.position()) < 0.05, "{last_position:?} vs {:?}", h.position());
    assert!(h.now_ns - last_stamp <= 100 * MS);
    h
}

#[test]
fn attitude_rate_mode_flies_hover_and_step_then_degrades_safely() {
    // Our cascade (ζ = 0.89 by design): measured overshoot 0.004 m; bound 0.1 m.
    let mut h = fly_hover_and_step(SetpointMode::AttitudeRates, 0.1);

    // The planner stopped at 18 s; its last trajectory was stamped 17 s. Age limit 3 s → hold
    // from 20 s, detected at the first control step after (≤ 20 ms later; issue: ≤ 200 ms).
    let last_stamp_ns = 17 * S;
    let limit_ns = last_stamp_ns + 3 * S;
    let holds_before = h.counter("hold_entries");
    let mut hold_at = None;
    while h.now_ns < 22 * S {
        h.tick();
        if hold_at.is_none() && h.counter("hold_entries") == holds_before + 1 {
            hold_at = Some(h.now_ns);
        }
    }
    let hold_at = hold_at.expect("hold entered");
    assert!(hold_at > limit_ns && hold_at <= limit_ns + 200 * MS, "hold at {hold_at} ns, limit {limit_ns} ns");
    assert_eq!(h.counter("safety_mode"), 1);
    assert!(h.counter("hold_steps") >= 90, "{}", h.counter("hold_steps"));
    // Holding where it was: still at the step target.
    assert!(distance(h.position(), STEP_M) < 0.2);
    assert_eq!(h.autopilot.mode(), FlightMode::Offboard);

    // Telemetry lost: from 22 s nothing reaches the controller. The telemetry stamp is the older
    // of position (GPS, 10 Hz) and attitude, so its age passes 0.5 s between 0.4 s and 0.5 s after
    // the cut, seen at the next 20 ms control step. Then set-points stop; after PX4's 1 s
    // offboard-loss timeout the autopilot holds on its own.
    h.deliver_telemetry = false;
    let withheld_before = h.counter("setpoints_withheld");
    let losses_before = h.counter("telemetry_lost_entries");
    let mut lost_at = None;
    while h.now_ns < 22 * S + 600 * MS {
        h.tick();
        if lost_at.is_none() && h.counter("telemetry_lost_entries") == losses_before + 1 {
            lost_at = Some(h.now_ns);
        }
    }
    let lost_at = lost_at.expect("telemetry loss detected");
    assert!((22 * S + 400 * MS..=22 * S + 520 * MS).contains(&lost_at), "loss detected at {lost_at} ns");
    assert_eq!(h.counter("safety_mode"), 2);
    h.run_until(24 * S);
    assert!(h.counter("setpoints_withheld") - withheld_before >= 70, "{}", h.counter("setpoints_withheld"));
    assert!(h.counter("telemetry_lost_steps") >= 70);
    assert_eq!(h.autopilot.mode(), FlightMode::Hold);
    assert_eq!(h.autopilot.counters().offboard_loss_failsafes, 1);
    // The autopilot's hold keeps the vehicle in place.
    assert!(distance(h.position(), STEP_M) < 0.5, "{:?}", h.position());
    assert_eq!(h.counter("mavlink_bad_frames"), 0);
}

#[test]
fn position_target_mode_flies_hover_and_step() {
    // PX4's own position loop (emulated: MPC_XY_P 0.95, MPC_XY_VEL_P_ACC 1.8) behind our
    // v⋆ ≈ c_p·e feed-forward makes the loop ẍ ≈ 1.8(1.3 e − ẋ): ζ ≈ 0.6, ~10 % overshoot before
    // the speed and tilt limits. Measured 0.548 m on the 3.6 m step; bound 0.75 m.
    fly_hover_and_step(SetpointMode::PositionTarget, 0.75);
}

#[test]
fn default_origin_agrees_with_the_simulator() {
    let ours = controller::mavlink_link::LinkConfig::default().origin;
    let sim = sim::geo::Geodetic::default();
    assert_eq!((ours.latitude_deg, ours.longitude_deg, ours.height_m), (sim.latitude_deg, sim.longitude_deg, sim.height_m));
}

#[test]
fn same_inputs_give_bit_identical_vehicle_states() {
    let run = || {
        let mut h = Harness::new(SetpointMode::AttitudeRates, 18 * S);
        let mut probe = h.host.probe::<VehicleStateTopic>(AGENT);
        h.run_until(10 * S);
        let mut bytes = Vec::new();
        probe.drain(|m| bytes.extend_from_slice(ipc_types::as_bytes(m)));
        bytes
    };
    let (a, b) = (run(), run());
    assert!(a.len() > 100 * std::mem::size_of::<ipc_types::VehicleState>());
    assert!(a == b, "two runs differ");
}

/// A fake planner for one agent: a constant-position trajectory, republished every second.
struct HoverPlanner {
    agent: u32,
    target_m: [f64; 3],
    out: Output<TrajectoryTopic>,
    next_ns: u64,
    seq: u64,
}

impl Stage for HoverPlanner {
    fn kind(&self) -> StageKind {
        StageKind::TrajectoryPlanner
    }
    fn step(&mut self, ctx: &mut dyn Context) -> Result<(), StageError> {
        let now = ctx.now_ns();
        if now < self.next_ns {
            return Ok(());
        }
        self.next_ns = now + S;
        self.seq += 1;
        let (agent, seq, target) = (self.agent, self.seq, self.target_m);
        ctx.publish(self.out, |m| {
            m.header.agent = agent;
            m.header.seq = seq;
            m.header.stamp_ns = now;
            m.header.origin_ns = now;
            m.segment_count = 1;
            m.coefficient_count = 1;
            m.durations_s[0] = 1.0;
            for (axis, value) in target.iter().enumerate() {
                m.coefficients[0][axis][0] = *value;
            }
        })?;
        Ok(())
    }
    fn next_wakeup_ns(&self) -> Option<u64> {
        Some(self.next_ns)
    }
}

#[test]
fn two_agents_take_off_under_the_simulators_stage_in_the_in_process_host() {
    use sim::stage::SimStage;
    let mut scenario = sim::world::Scenario::paper_case_a().with_agent_count(2);
    scenario.duration_s = 12.0;
    scenario.autopilot.navigation_error_horizontal_std_m = 0.0;
    scenario.autopilot.navigation_error_vertical_std_m = 0.0;
    let starts: Vec<[f64; 3]> = scenario.agents.iter().map(|a| a.position_m).collect();
    let (mut sim_ends, mut controller_ends) = (Vec::new(), Vec::new());
    let (mut radio_sim_ends, mut _radio_peers) = (Vec::new(), Vec::new());
    for _ in 0..starts.len() {
        let (sim_end, controller_end) = memory_link_pair();
        sim_ends.push(Box::new(sim_end) as Box<dyn DatagramLink>);
        controller_ends.push(controller_end);
        let (radio_sim, radio_peer) = memory_link_pair();
        radio_sim_ends.push(Box::new(radio_sim) as Box<dyn DatagramLink>);
        _radio_peers.push(radio_peer);
    }
    let mut host = InProcess::new();
    let mut ports = PortDeclarations::new();
    let sim_stage = SimStage::new(scenario, 5, &mut ports, sim_ends, radio_sim_ends).expect("sim stage");
    host.add(Box::new(sim_stage), ports, 0);
    let mut probes = Vec::new();
    for (agent, (start, link)) in starts.iter().zip(controller_ends).enumerate() {
        let agent = agent as u32;
        let target_m = [start[0], start[1], 5.0];
        let mut ports = PortDeclarations::new();
        let out = ports.output::<TrajectoryTopic>(agent);
        host.add(Box::new(HoverPlanner { agent, target_m, out, next_ns: 0, seq: 0 }), ports, 0);
        let mut ports = PortDeclarations::new();
        let stage = ControllerStage::new_with_link(StageConfig::default(), agent, &mut ports, Box::new(link)).expect("controller");
        host.add(Box::new(stage), ports, 0);
        probes.push((host.probe::<VehicleStateTopic>(agent), target_m));
    }
    let end = host.run(0, 12 * S, 20 * MS, |_, _| true).expect("run");
    assert!(end >= 12 * S - 20 * MS, "ended at {end}");
    for (agent, (probe, target_m)) in probes.iter_mut().enumerate() {
        let mut last = None;
        probe.drain(|m| last = Some((m.position_m, m.armed, m.offboard)));
        let (position, armed, offboard) = last.expect("vehicle states");
        eprintln!("agent {agent}: {position:?} (target {target_m:?})");
        assert_eq!((armed, offboard), (1, 1), "agent {agent}");
        assert!(distance(position, *target_m) < 0.2, "agent {agent} at {position:?}, target {target_m:?}");
    }
}
