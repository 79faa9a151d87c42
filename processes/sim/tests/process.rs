//! The simulator as a process: `demait-sim` as the lockstep master over iceoryx2, a scripted
//! companion (a test participant in this process) flying the vehicles over UDP, and the same
//! mission in-process for comparison.

use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::{Duration, Instant};

use ipc_types::{GroundTruthTopic, RawSensorSample, RawSensorTopic};
use runtime::ipc::{HostOptions, IpcHost, TimeSource};
use runtime::link::{memory_pair, DatagramLink, UdpLink};
use runtime::memory::InProcess;
use runtime::PortDeclarations;
use sim::stage::{udp_port, SimStage};
use sim::testing::{Recording, ScriptedCompanion};
use sim::Scenario;

const SEED: u64 = 3;
const DURATION_S: f64 = 20.0;

fn targets() -> Vec<[f64; 3]> {
    vec![[12.0, 10.0, 2.5], [24.0, 21.0, 2.5]]
}

/// Base ports unique to this test process (several engineers run tests on one machine).
fn base_ports() -> (u16, u16) {
    let slot = (std::process::id() % 2000) as u16;
    let mavlink = 20_000 + slot * 8;
    (mavlink, mavlink + 4)
}

fn wait_timeout(child: &mut Child, timeout: Duration) -> Option<i32> {
    let start = Instant::now();
    loop {
        if let Ok(Some(status)) = child.try_wait() {
            return status.code();
        }
        if start.elapsed() > timeout {
            let _ = child.kill();
            let _ = child.wait();
            return None;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

fn spawn_sim(prefix: &str, mavlink: u16, radio: u16, extra: &[&str]) -> Child {
    Command::new(env!("CARGO_BIN_EXE_demait-sim"))
        .env("RUST_LOG", "warn")
        .args(["--seed", &SEED.to_string(), "--agents", "2", "--iox-prefix", prefix])
        .args(["--mavlink-base-port", &mavlink.to_string(), "--radio-base-port", &radio.to_string()])
        .args(extra)
        .stdin(Stdio::null())
        .spawn()
        .unwrap_or_else(|e| panic!("spawn demait-sim: {e}"))
}

/// Hosts the scripted companion as a lockstep participant (agent 0, kind Test) in a thread;
/// returns its recording once the simulator's shutdown tick ended it.
fn companion_thread(prefix: String, mavlink: u16) -> std::thread::JoinHandle<Arc<Mutex<Recording>>> {
    std::thread::spawn(move || {
        let links: Vec<Box<dyn DatagramLink>> = (0..2)
            .map(|a| {
                let local = udp_port(mavlink, a, true).unwrap_or_else(|| unreachable!());
                let peer = udp_port(mavlink, a, false).unwrap_or_else(|| unreachable!());
                let link = UdpLink::bind(([127, 0, 0, 1], local).into(), Some(([127, 0, 0, 1], peer).into()))
                    .unwrap_or_else(|e| panic!("bind {local}: {e}"));
                Box::new(link) as Box<dyn DatagramLink>
            })
            .collect();
        let mut ports = PortDeclarations::new();
        let companion = ScriptedCompanion::new(links, targets(), &mut ports, true);
        let recording = companion.recording();
        let options =
            HostOptions { agent: 0, epoch: 0, iox_prefix: Some(prefix), time: TimeSource::Lockstep, health_period_ns: 1_000_000_000 };
        let host = IpcHost::new(Box::new(companion), ports, options).unwrap_or_else(|e| panic!("{e}"));
        host.run().unwrap_or_else(|e| panic!("{e}"));
        recording
    })
}

fn in_process() -> Recording {
    let scenario = Scenario { duration_s: DURATION_S, ..Scenario::paper_case_a().with_agent_count(2) };
    let (mut sim_mav, mut comp_mav, mut radio) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..2 {
        let (a, b) = memory_pair();
        sim_mav.push(Box::new(a) as Box<dyn DatagramLink>);
        comp_mav.push(Box::new(b) as Box<dyn DatagramLink>);
        radio.push(Box::new(memory_pair().0) as Box<dyn DatagramLink>);
    }
    let mut host = InProcess::new();
    let mut ports = PortDeclarations::new();
    let sim = SimStage::new(scenario, SEED, &mut ports, sim_mav, radio).unwrap_or_else(|e| panic!("{e}"));
    let end = sim.duration_ns();
    host.add(Box::new(sim), ports, 0);
    let mut ports = PortDeclarations::new();
    let companion = ScriptedCompanion::new(comp_mav, targets(), &mut ports, true);
    let recording = companion.recording();
    host.add(Box::new(companion), ports, 0);
    host.run(0, end, 100_000_000, |_, _| true).unwrap_or_else(|e| panic!("{e}"));
    let r = recording.lock().unwrap_or_else(PoisonError::into_inner).clone();
    r
}

/// Raw samples without the host-stamped `sent_ns`... kept: both hosts stamp the tick time.
fn sample_bytes(samples: &[RawSensorSample]) -> Vec<u8> {
    samples.iter().flat_map(|s| ipc_types::as_bytes(s).to_vec()).collect()
}

#[test]
fn process_flies_vehicles_over_udp_publishes_and_matches_in_process() {
    let prefix = runtime::iox::unique_prefix("sim");
    let (mavlink, radio) = base_ports();
    let mut child = spawn_sim(&prefix, mavlink, radio, &["--duration-s", "20", "--participants", "0:test"]);
    let companion = companion_thread(prefix, mavlink);
    let code = wait_timeout(&mut child, Duration::from_secs(60));
    assert_eq!(code, Some(0), "demait-sim did not exit cleanly");
    let recording = companion.join().unwrap_or_else(|_| panic!("companion thread panicked"));
    let recording = recording.lock().unwrap_or_else(PoisonError::into_inner).clone();

    // telemetry over UDP at 50 Hz, and the vehicles flew to their targets
    for a in 0..2 {
        assert!((990..=1001).contains(&recording.attitude_messages[a]), "agent {a}: {:?}", recording.attitude_messages);
    }
    // A participant sees what was published before each tick, so not the final tick's output
    // (the truth and samples at 20 s): ground truth at 1 Hz for 0..=19 s.
    let stamps: Vec<u64> = recording.ground_truth.iter().map(|t| t.header.stamp_ns).collect();
    assert_eq!(stamps, (0..20).map(|k| k * 1_000_000_000).collect::<Vec<u64>>());
    let last = recording.ground_truth[recording.ground_truth.len() - 1];
    for (a, target) in targets().iter().enumerate() {
        let p = last.positions_m[a];
        let d = ((p[0] - target[0]).powi(2) + (p[1] - target[1]).powi(2) + (p[2] - target[2]).powi(2)).sqrt();
        assert!(d < 2.5 && p[2] > 1.0, "agent {a} at {p:?}, target {target:?}");
    }
    // 39 MOX + 9 MPS samples per agent before the final tick (each every 0.5 s / 2 s)
    for a in 0..2 {
        assert_eq!(recording.raw_samples.iter().filter(|s| s.header.agent == a).count(), 48);
    }

    // the same mission in-process: the same samples, ground truth and activation times
    let reference = in_process();
    assert_eq!(recording.activations, reference.activations, "different tick schedules");
    assert_eq!(sample_bytes(&recording.raw_samples), sample_bytes(&reference.raw_samples), "raw samples differ across hosts");
    let truth = |r: &Recording| r.ground_truth.iter().flat_map(|s| ipc_types::as_bytes(s).to_vec()).collect::<Vec<u8>>();
    assert_eq!(truth(&recording), truth(&reference), "ground truth differs across hosts");
}

#[test]
fn process_without_participants_runs_alone_and_sigterm_is_clean() {
    let prefix = runtime::iox::unique_prefix("sima");
    let (mavlink, radio) = base_ports();
    // different ports from the other test of this binary (they may run in parallel)
    let (mavlink, radio) = (mavlink + 8 * 2000, radio + 8 * 2000);
    let node = runtime::ipc::tool_node("sim_test", Some(&prefix)).unwrap_or_else(|e| panic!("{e}"));
    let mut raw = runtime::ipc::TopicSubscriber::<RawSensorTopic>::new(&node, 1).unwrap_or_else(|e| panic!("{e}"));
    let mut truth = runtime::ipc::TopicSubscriber::<GroundTruthTopic>::new(&node, 0).unwrap_or_else(|e| panic!("{e}"));
    // 20 simulated seconds alone, as fast as it goes
    let mut child = spawn_sim(&prefix, mavlink, radio, &["--duration-s", "20", "--participants", ""]);
    let (mut samples, mut truths) = (Vec::new(), Vec::new());
    let start = Instant::now();
    // drain while it runs (a subscriber's buffer holds 32 samples)
    let code = loop {
        raw.drain(|m| samples.push(*m));
        truth.drain(|m| truths.push(*m));
        if let Ok(Some(status)) = child.try_wait() {
            break status.code();
        }
        if start.elapsed() > Duration::from_secs(60) {
            let _ = child.kill();
            break None;
        }
        std::thread::sleep(Duration::from_millis(1));
    };
    assert_eq!(code, Some(0));
    raw.drain(|m| samples.push(*m));
    truth.drain(|m| truths.push(*m));
    // The subscriber's buffer (32) may have dropped the oldest; the newest are there.
    assert!(!samples.is_empty() && samples.iter().all(|s| s.header.agent == 1));
    assert_eq!(samples.last().map(|s| s.header.stamp_ns), Some(20_000_000_000));
    assert_eq!(truths.last().map(|t| (t.header.stamp_ns, t.agent_count)), Some((20_000_000_000, 2)));

    // A long run stopped by SIGTERM exits 0.
    let mut child = spawn_sim(&prefix, mavlink, radio, &["--duration-s", "100000", "--participants", ""]);
    let start = Instant::now();
    while start.elapsed() < Duration::from_secs(20) {
        let mut got = false;
        truth.drain(|_| got = true);
        if got {
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    std::thread::sleep(Duration::from_millis(200));
    // SAFETY: plain kill(2) on our own child.
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    assert_eq!(wait_timeout(&mut child, Duration::from_secs(10)), Some(0), "SIGTERM must end the run cleanly");

    // A bad participant list is a usage error (exit 2).
    let mut child = spawn_sim(&prefix, mavlink, radio, &["--participants", "0:nonsense"]);
    assert_eq!(wait_timeout(&mut child, Duration::from_secs(10)), Some(2));
}
