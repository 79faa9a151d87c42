//! Latency profiling across processes: a source → relay → sink pipeline runs, and the relay's
//! Health reports its input hop with one sample per message it received, labelled with the
//! right kind and clock, within bounds the schedule implies.

mod support;

use ipc_types::{latency_clock, latency_kind, name_str, Health, HealthTopic, LatencySummary, Ping64Topic, StageKind};
use runtime::lockstep::LockstepMaster;
use runtime::process::TRACE_CLOCK_EVENT;
use std::time::{Duration, Instant};

const MAX_STEP_NS: u64 = 50_000_000;
const RELAY_AGENT: u32 = 2;

fn summary<'a>(h: &'a Health, kind: u32, name: &str) -> Option<&'a LatencySummary> {
    h.latencies[..(h.latency_count as usize).min(h.latencies.len())].iter().find(|s| s.kind == kind && name_str(&s.name) == name)
}

#[test]
fn lockstep_relay_reports_every_hop_in_simulated_time() {
    let prefix = runtime::iox::unique_prefix("lat");
    let node = runtime::ipc::tool_node("latency_test", Some(&prefix)).unwrap();
    let participants = ["source", "relay", "sink"].map(|r| (demait_tests::role_agent(r), StageKind::Test));
    let mut master = LockstepMaster::new(&node, participants, Duration::from_secs(20)).unwrap();
    let mut pings = runtime::ipc::TopicSubscriber::<Ping64Topic>::new(&node, 1).unwrap();
    let mut relayed = runtime::ipc::TopicSubscriber::<Ping64Topic>::new(&node, RELAY_AGENT).unwrap();
    let mut health = runtime::ipc::TopicSubscriber::<HealthTopic>::new(&node, RELAY_AGENT).unwrap();
    let trace_dir = std::env::temp_dir().join(format!("{prefix}trace"));
    std::fs::create_dir_all(&trace_dir).unwrap();
    let relay_trace = trace_dir.join("relay.json");
    let relay_trace_arg = relay_trace.display().to_string();
    let mut children: Vec<_> = ["source", "relay", "sink"]
        .iter()
        .map(|r| {
            let mut extra = vec!["--lockstep", "--health-period-s", "0.001"];
            if *r == "relay" {
                extra.extend(["--trace", relay_trace_arg.as_str()]);
            }
            support::spawn_stage(r, &prefix, &extra)
        })
        .collect();
    let mut sent: Vec<u64> = Vec::new();
    let (mut relay_outputs, mut last_health): (u64, Option<Health>) = (0, None);
    let mut drain = |sent: &mut Vec<u64>, relay_outputs: &mut u64, last_health: &mut Option<Health>| {
        pings.drain(|m| sent.push(m.header.sent_ns));
        relayed.drain(|_| *relay_outputs += 1);
        health.drain(|h| *last_health = Some(*h));
    };
    master.tick(&node, 0, false, &[]).unwrap(); // start barrier
    let mut now = 0;
    let mut last_active = 0;
    while now < 2_000_000_000 {
        let outcome = master.tick(&node, now, false, &[]).unwrap();
        last_active = now;
        drain(&mut sent, &mut relay_outputs, &mut last_health);
        now = outcome.next_wakeup_ns.filter(|&w| w > now).unwrap_or(now + MAX_STEP_NS).min(now + MAX_STEP_NS);
    }
    master.tick(&node, now, true, &[]).unwrap();
    for c in &mut children {
        assert_eq!(support::wait_timeout(c, Duration::from_secs(5)), Some(0), "stage did not exit cleanly");
    }
    std::thread::sleep(Duration::from_millis(20));
    drain(&mut sent, &mut relay_outputs, &mut last_health);

    // Pings sent at the last activating tick were never delivered (they are due at the next).
    let delivered = sent.iter().filter(|&&t| t < last_active).count() as u64;
    assert!(delivered > 20, "too few pings: {delivered}");
    let h = last_health.expect("no health from the relay");
    assert_eq!(h.header.agent, RELAY_AGENT);
    let hop = summary(&h, latency_kind::INPUT_HOP, "test/ping64").expect("no input hop summary");
    assert_eq!(hop.clock, latency_clock::SIMULATED);
    assert_eq!(hop.count, delivered, "hop count vs pings delivered");
    assert_eq!(hop.count, relay_outputs, "hop count vs relay outputs");
    // A ping sent at one tick is taken at the next: 0 < hop ≤ the largest tick step.
    assert!(hop.p50_ns > 0 && hop.max_ns <= MAX_STEP_NS + MAX_STEP_NS / 1000, "{hop:?}");
    let compute = summary(&h, latency_kind::COMPUTE, "compute").expect("no compute summary");
    assert_eq!(compute.clock, latency_clock::WALL);
    assert!(compute.count > 20 && compute.max_ns < 1_000_000_000, "{compute:?}");
    // Relay outputs carry the source's stamp as origin: age = tick − stamp ≥ one hop.
    let age = summary(&h, latency_kind::OUTPUT_AGE, "test/ping64").expect("no output age");
    assert_eq!(age.count, relay_outputs);
    assert!(age.p50_ns >= hop.p50_ns / 2, "{age:?} vs {hop:?}");

    // The trace: valid Chrome-trace JSON with the clock event and one step span per activation.
    let text = std::fs::read_to_string(&relay_trace).unwrap();
    let events: serde_json::Value = serde_json::from_str(&text).expect("trace is JSON");
    let events = events.as_array().unwrap();
    let begins = events.iter().filter(|e| e["ph"] == "B" && e["name"] == "step").count() as u64;
    assert_eq!(begins, compute.count, "one step span per activation");
    let clock = events.iter().find(|e| e["args"].get("monotonic_ns").is_some());
    assert!(clock.is_some_and(|e| e["args"]["message"] == TRACE_CLOCK_EVENT), "no trace_clock event");
    let _ = std::fs::remove_dir_all(&trace_dir);
}

#[test]
fn wall_clock_relay_measures_real_hops_and_demait_latency_reads_them() {
    let prefix = runtime::iox::unique_prefix("latw");
    let node = runtime::ipc::tool_node("latency_wall_test", Some(&prefix)).unwrap();
    let mut relayed = runtime::ipc::TopicSubscriber::<Ping64Topic>::new(&node, RELAY_AGENT).unwrap();
    let mut health = runtime::ipc::TopicSubscriber::<HealthTopic>::new(&node, RELAY_AGENT).unwrap();
    // One mission epoch for every process, so sent_ns of one and receive time of another compare.
    let epoch = runtime::monotonic_ns().to_string();
    let common = ["--epoch-origin-ns", epoch.as_str(), "--health-period-s", "0.05"];
    let mut relay = support::spawn_stage("relay", &prefix, &common);
    std::thread::sleep(Duration::from_millis(300)); // relay subscribed before the first ping
    let mut source = support::spawn_stage("source", &prefix, &common);
    let (mut relay_outputs, mut last_health): (u64, Option<Health>) = (0, None);
    let started = Instant::now();
    let demait = demait_tests::binary_path("demait");
    let mut cli_output = None;
    while started.elapsed() < Duration::from_millis(1500) {
        relayed.drain(|_| relay_outputs += 1);
        health.drain(|h| last_health = Some(*h));
        if cli_output.is_none() && started.elapsed() > Duration::from_millis(600) && demait.exists() {
            cli_output = Some(
                std::process::Command::new(&demait)
                    .args(["latency", "--iox-prefix", &prefix, "--duration-s", "0.3", "--json"])
                    .env("RUST_LOG", "warn")
                    .output()
                    .unwrap(),
            );
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    assert_eq!(support::terminate(&mut source), Some(0));
    std::thread::sleep(Duration::from_millis(100)); // the relay takes the last pings
    assert_eq!(support::terminate(&mut relay), Some(0));
    std::thread::sleep(Duration::from_millis(20));
    relayed.drain(|_| relay_outputs += 1);
    health.drain(|h| last_health = Some(*h));

    let h = last_health.expect("no health from the relay");
    let hop = summary(&h, latency_kind::INPUT_HOP, "test/ping64").expect("no input hop summary");
    assert_eq!(hop.clock, latency_clock::WALL);
    assert!(relay_outputs > 10, "too few relayed: {relay_outputs}");
    assert_eq!(hop.count, relay_outputs, "one hop sample per relayed ping");
    // iceoryx2 delivery plus the WaitSet wake-up: microseconds; well under 50 ms even on a
    // loaded 2-core machine, and never negative (0 would mean the stamps are not compared).
    assert!(hop.p50_ns > 0 && hop.p50_ns < 50_000_000, "{hop:?}");
    assert!(hop.max_ns >= hop.p99_ns && hop.p99_ns >= hop.p50_ns, "{hop:?}");

    match cli_output {
        Some(out) => {
            assert!(out.status.success(), "demait latency failed: {}", String::from_utf8_lossy(&out.stderr));
            let report: serde_json::Value = serde_json::from_slice(&out.stdout).expect("demait latency --json is JSON");
            let stages = report["stages"].as_array().expect("stages");
            let relay_row = stages.iter().find(|s| s["agent"] == RELAY_AGENT).expect("relay in the report");
            let hops = relay_row["hops"].as_array().unwrap();
            let cli_hop = hops.iter().find(|x| x["hop"] == "test/ping64" && x["kind"] == "input_hop").expect("hop row");
            assert_eq!(cli_hop["clock"], "wall");
            assert!(cli_hop["count"].as_u64().unwrap() > 0);
        }
        None => eprintln!("note: {} not built: `demait latency` not exercised (cargo build -p deploy --bin demait)", demait.display()),
    }
}
