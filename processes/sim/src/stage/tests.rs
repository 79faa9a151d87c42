use super::*;
use crate::testing::ScriptedCompanion;
use crate::world::PlumeKind;
use ipc_types::SensorKind;
use runtime::link::memory_pair;
use runtime::memory::InProcess;

const MAX_STEP_NS: u64 = 100_000_000;

fn small_scenario(agents: usize, seconds: f64) -> Scenario {
    Scenario { duration_s: seconds, ..Scenario::paper_case_a().with_agent_count(agents) }
}

struct Run {
    samples: Vec<RawSensorSample>,
    truth: Vec<ipc_types::GroundTruth>,
    recording: crate::testing::Recording,
    end_ns: u64,
    counters: Vec<(&'static str, u64)>,
}

/// The simulator and a scripted companion in-process, linked by memory pairs; returns what a
/// probe saw.
fn run_in_process(scenario: Scenario, seed: u64, targets: Vec<[f64; 3]>) -> Run {
    let n = scenario.agents.len();
    let (mut sim_mav, mut comp_mav, mut sim_radio) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..n {
        let (a, b) = memory_pair();
        sim_mav.push(Box::new(a) as Box<dyn DatagramLink>);
        comp_mav.push(Box::new(b) as Box<dyn DatagramLink>);
        let (r, _) = memory_pair();
        sim_radio.push(Box::new(r) as Box<dyn DatagramLink>);
    }
    let mut host = InProcess::new();
    let mut ports = PortDeclarations::new();
    let sim = SimStage::new(scenario, seed, &mut ports, sim_mav, sim_radio).unwrap_or_else(|e| panic!("{e}"));
    let duration = sim.duration_ns();
    host.add(Box::new(sim), ports, 0);
    let mut ports = PortDeclarations::new();
    let companion = ScriptedCompanion::new(comp_mav, targets, &mut ports, false);
    let recording = companion.recording();
    host.add(Box::new(companion), ports, 0);
    let mut raw: Vec<_> = (0..n).map(|a| host.probe::<RawSensorTopic>(a as u32)).collect();
    let mut truth_probe = host.probe::<GroundTruthTopic>(0);
    let (mut samples, mut truth) = (Vec::new(), Vec::new());
    let end_ns = host
        .run(0, duration + 10 * MAX_STEP_NS, MAX_STEP_NS, |_, _| {
            for p in raw.iter_mut() {
                p.drain(|m| samples.push(*m));
            }
            truth_probe.drain(|m| truth.push(*m));
            true
        })
        .unwrap_or_else(|e| panic!("{e}"));
    let mut counters = Vec::new();
    if let Some(sim) = host.stages().next() {
        sim.counters(&mut |name, value| counters.push((name, value)));
    }
    let recording = recording.lock().unwrap_or_else(std::sync::PoisonError::into_inner).clone();
    Run { samples, truth, recording, end_ns, counters }
}

#[test]
fn vehicles_take_off_and_samples_come_at_the_sensor_rates() {
    let targets = vec![[10.0, 10.0, 2.5], [15.0, 8.0, 3.0]];
    let run = run_in_process(small_scenario(2, 20.0), 5, targets.clone());
    assert_eq!(run.end_ns, 20_000_000_000, "the run ends at the scenario's duration");
    // Lockstep wake-ups: the 50 Hz telemetry grid (20 ms multiples) carries everything else
    // (companion 20 ms, samples 0.5 s / 2 s, truth 1 s, all on it): 1000 ticks + the tick at 0.
    let ticks = &run.recording.activations;
    assert!(ticks.windows(2).all(|w| w[1] > w[0]));
    assert_eq!(ticks.len(), 1001, "first ticks {:?}", &ticks[..ticks.len().min(10)]);
    assert!(ticks.iter().all(|t| t % 20_000_000 == 0));
    // Telemetry reached the companion at 50 Hz (ATTITUDE) for the whole run.
    for a in 0..2 {
        let attitude = run.recording.attitude_messages[a];
        assert!((995..=1001).contains(&attitude), "agent {a}: {attitude} ATTITUDE in 20 s");
    }
    // Ground truth at 1 Hz from t = 0 to 20 s inclusive; the last one has both vehicles at
    // their targets, airborne.
    assert_eq!(run.truth.len(), 21);
    assert!(run.truth.windows(2).all(|w| w[1].header.seq == w[0].header.seq + 1));
    assert_eq!(run.truth[0].header.stamp_ns, 0);
    let last = run.truth[run.truth.len() - 1];
    assert_eq!(last.header.stamp_ns, 20_000_000_000);
    assert_eq!(last.agent_count, 2);
    assert_eq!(last.source, Scenario::paper_case_a().source.alpha());
    assert!(run.truth[0].positions_m[0][2].abs() < 0.05, "starts on the ground");
    for (a, target) in targets.iter().enumerate() {
        let p = last.positions_m[a];
        let d = ((p[0] - target[0]).powi(2) + (p[1] - target[1]).powi(2) + (p[2] - target[2]).powi(2)).sqrt();
        // within the navigation error (0.3 m / 0.5 m std) of the target
        assert!(d < 2.5, "agent {a} at {p:?}, target {target:?}");
        assert!(p[2] > 1.0, "agent {a} airborne");
    }
    // Raw samples: MOX every 0.5 s (40 in 20 s) and MPS every 2 s (10), per agent, each stamped
    // at its sample time, seq 1, 2, … per agent.
    for a in 0..2u32 {
        let mine: Vec<&RawSensorSample> = run.samples.iter().filter(|s| s.header.agent == a).collect();
        let stamps =
            |kind: SensorKind| -> Vec<u64> { mine.iter().filter(|s| s.sensor_kind == kind.code()).map(|s| s.header.stamp_ns).collect() };
        assert_eq!(stamps(SensorKind::Mox), (1..=40).map(|k| k * 500_000_000).collect::<Vec<_>>());
        assert_eq!(stamps(SensorKind::Mps), (1..=10).map(|k| k * 2_000_000_000).collect::<Vec<_>>());
        assert_eq!(mine.iter().map(|s| s.header.seq).collect::<Vec<_>>(), (1..=50).collect::<Vec<u64>>());
        for s in &mine {
            assert_eq!(s.header.origin_ns, s.header.stamp_ns);
            // published at the first activation at or after the sample time, never before
            assert!(s.header.sent_ns >= s.header.stamp_ns && s.header.sent_ns < s.header.stamp_ns + MAX_STEP_NS);
            assert!(s.raw_value.is_finite());
            assert_eq!(s.sensor_id, if s.sensor_kind == SensorKind::Mox.code() { 1 } else { 2 });
            // 600 s of power-up before the epoch: past sensor ingest's 300 s MOX warm-up
            assert_eq!(s.sensor_clock_ns, s.header.stamp_ns + 600_000_000_000);
        }
    }
    let counter = |name: &str| run.counters.iter().find(|c| c.0 == name).map(|c| c.1);
    assert_eq!(counter("raw_samples_published"), Some(100));
    assert_eq!(counter("ground_truth_published"), Some(21));
    assert_eq!(counter("link_errors"), Some(0));
    assert_eq!(counter("offboard_failsafes"), Some(0));
    assert!(counter("mavlink_datagrams_in").is_some_and(|n| n > 2 * 300));
}

#[test]
fn same_seed_gives_identical_raw_samples_and_another_seed_does_not() {
    let targets = vec![[24.0, 21.0, 2.5]];
    let scenario = small_scenario(1, 30.0);
    let a = run_in_process(scenario.clone(), 9, targets.clone());
    let b = run_in_process(scenario.clone(), 9, targets.clone());
    let bytes = |r: &Run| r.samples.iter().flat_map(|s| ipc_types::as_bytes(s).to_vec()).collect::<Vec<u8>>();
    assert_eq!(a.samples.len(), 60 + 15);
    assert_eq!(bytes(&a), bytes(&b), "same seed, different raw samples");
    let truth_bytes = |r: &Run| r.truth.iter().flat_map(|s| ipc_types::as_bytes(s).to_vec()).collect::<Vec<u8>>();
    assert_eq!(truth_bytes(&a), truth_bytes(&b));
    // The vehicle hovers 4 m downwind of the source: the samples carry plume signal.
    assert!(a.samples.iter().any(|s| s.raw_value > 1.0), "no plume signal");
    let c = run_in_process(scenario, 10, targets);
    assert_ne!(bytes(&a), bytes(&c), "the seed must matter");
}

#[test]
fn filament_plume_runs_through_the_stage() {
    let scenario = Scenario { plume: PlumeKind::Filament, ..small_scenario(1, 4.0) };
    let run = run_in_process(scenario, 1, vec![[25.0, 20.0, 2.5]]);
    assert_eq!(run.samples.len(), 8 + 2);
}

#[test]
fn mavlink_frames_split_a_stream_and_keep_every_byte() {
    use crate::autopilot::companion::{arm, encode, position_target_enu};
    let a = encode(&arm(1, true), 1);
    let b = encode(&position_target_enu(1, [1.0, 2.0, 3.0], 0.0), 2);
    let mut stream = a.clone();
    stream.extend_from_slice(&b);
    stream.extend_from_slice(&[0xFD, 200, 0]); // a truncated frame
    let frames = mavlink_frames(&stream);
    assert_eq!(frames, vec![&a[..], &b[..], &[0xFD, 200, 0][..]]);
    assert!(mavlink_frames(&[]).is_empty());
    assert_eq!(mavlink_frames(&[1, 2, 3]), vec![&[1u8, 2, 3][..]]);
}

#[test]
fn ports_and_link_counts() {
    assert_eq!(udp_port(14_000, 0, false), Some(14_000));
    assert_eq!(udp_port(14_000, 3, true), Some(14_007));
    assert_eq!(udp_port(65_535, 1, false), None);
    let mut ports = PortDeclarations::new();
    let err = SimStage::new(small_scenario(2, 1.0), 1, &mut ports, Vec::new(), Vec::new());
    assert!(matches!(err, Err(SimStageError::LinkCount { what: "mavlink", expected: 2, got: 0 })));
    let mut ports = PortDeclarations::new();
    let links = || (0..1).map(|_| Box::new(memory_pair().0) as Box<dyn DatagramLink>).collect::<Vec<_>>();
    let sim = SimStage::new(small_scenario(1, 1.0), 1, &mut ports, links(), links()).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(ports.output_names(), vec![ipc_types::service_name::<RawSensorTopic>(0), ipc_types::service_name::<GroundTruthTopic>(0)]);
    assert_eq!(sim.kind(), StageKind::Simulator);
    assert!(!sim.finished());
    // first wake-up: ground truth at 0
    assert_eq!(sim.next_wakeup_ns(), Some(0));
}

#[test]
fn participant_lists() {
    assert_eq!(all_participants(2).len(), 12);
    assert_eq!(all_participants(1)[0], (0, StageKind::SensorIngest));
    assert!(parse_participants("", 3).unwrap_or_else(|e| panic!("{e}")).is_empty());
    assert!(parse_participants(" , ", 3).unwrap_or_else(|e| panic!("{e}")).is_empty());
    let p =
        parse_participants("1:estimator, 0:sensor_ingest,*:controller,0:test,0:estimator,1:estimator", 2).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(
        p,
        vec![
            (0, StageKind::SensorIngest),
            (0, StageKind::Estimator),
            (0, StageKind::Controller),
            (0, StageKind::Test),
            (1, StageKind::Estimator),
            (1, StageKind::Controller),
        ]
    );
    assert!(matches!(parse_participants("estimator", 2), Err(ParticipantsError::Syntax(_))));
    assert!(matches!(parse_participants("2:estimator", 2), Err(ParticipantsError::Agent { .. })));
    assert!(matches!(parse_participants("x:estimator", 2), Err(ParticipantsError::Agent { .. })));
    assert!(matches!(parse_participants("0:sim", 2), Err(ParticipantsError::Stage(_))));
}
