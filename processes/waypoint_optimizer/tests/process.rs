//! `demait-waypoint-optimizer` as its own process (wall clock, measured compute time): inputs
//! published over iceoryx2 from this test, waypoints read back, SIGTERM ends it with exit 0.

use ipc_types::{ClusteredBeliefTopic, NeighborStateTopic, VehicleStateTopic, Waypoints, WaypointsTopic};
use runtime::ipc::{tool_node, TopicPublisher, TopicSubscriber};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const AGENT: u32 = 4;
const MATE: u32 = 7;

fn spawn(prefix: &str, config_toml: &str, epoch_origin_ns: u64) -> (Child, std::path::PathBuf) {
    let path = std::env::temp_dir().join(format!("{prefix}waypoint.toml"));
    std::fs::write(&path, config_toml).unwrap();
    let child = Command::new(env!("CARGO_BIN_EXE_demait-waypoint-optimizer"))
        .args(["--agent", &AGENT.to_string(), "--iox-prefix", prefix, "--config"])
        .arg(&path)
        .args(["--epoch-origin-ns", &epoch_origin_ns.to_string()])
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null())
        .spawn()
        .unwrap();
    (child, path)
}

fn wait_exit(child: &mut Child, timeout: Duration) -> Option<i32> {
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

fn terminate(child: &mut Child) -> Option<i32> {
    // SAFETY: plain kill(2) on our own child's pid.
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    wait_exit(child, Duration::from_secs(5))
}

#[test]
fn process_plans_from_published_inputs_and_exits_cleanly() {
    let prefix = runtime::iox::unique_prefix("wpo");
    let epoch = runtime::monotonic_ns();
    let now = || runtime::monotonic_ns().saturating_sub(epoch);
    let config = "compute_time_model = \"measured\"\n[optimizer]\nreplanning_rate_hz = 5.0\n";
    let (mut child, config_path) = spawn(&prefix, config, epoch);
    let node = tool_node("wpo_test", Some(&prefix)).unwrap();
    let mut beliefs = TopicPublisher::<ClusteredBeliefTopic>::new(&node, AGENT).unwrap();
    let mut vehicle = TopicPublisher::<VehicleStateTopic>::new(&node, AGENT).unwrap();
    let mut neighbors = TopicPublisher::<NeighborStateTopic>::new(&node, AGENT).unwrap();
    let mut waypoints = TopicSubscriber::<WaypointsTopic>::new(&node, AGENT).unwrap();

    let mut received: Vec<Waypoints> = Vec::new();
    let mut belief_origins = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(30);
    let mut seq = 0;
    while received.len() < 4 && Instant::now() < deadline {
        seq += 1;
        let t = now();
        vehicle
            .publish(t, 0, |m| {
                m.header.agent = AGENT;
                m.header.seq = seq;
                m.header.stamp_ns = t;
                m.position_m = [2.0, 3.0, 2.0];
            })
            .unwrap();
        neighbors
            .publish(t, 0, |m| {
                m.header.agent = MATE;
                m.header.seq = seq;
                m.header.stamp_ns = t;
                m.position_m = [45.0, 45.0, 2.5];
            })
            .unwrap();
        if seq % 4 == 1 {
            let origin = t.saturating_sub(1_000_000);
            belief_origins.push(origin);
            beliefs
                .publish(t, 0, |m| {
                    m.header.agent = AGENT;
                    m.header.seq = seq;
                    m.header.stamp_ns = t;
                    m.header.origin_ns = origin;
                    m.cluster_count = 3;
                    let sources = [[10.0, 20.0], [30.0, 25.0], [25.0, 40.0]];
                    for (i, [x, y]) in sources.into_iter().enumerate() {
                        m.centroids[i] = [x, y, 2.0, 300.0, 2.0, 0.5 * i as f64, 1.0, 2.0];
                        m.weights[i] = 1.0 / 3.0;
                    }
                })
                .unwrap();
        }
        waypoints.wait(Duration::from_millis(50));
        waypoints.drain(|m| received.push(*m));
    }
    let code = terminate(&mut child);
    let _ = std::fs::remove_file(config_path);
    assert!(received.len() >= 4, "only {} waypoints messages", received.len());
    assert_eq!(code, Some(0), "no clean exit on SIGTERM");
    for pair in received.windows(2) {
        // replanning at f_p = 5 Hz: never sooner than the period; seq counts the plans
        let gap = pair[1].header.stamp_ns - pair[0].header.stamp_ns;
        assert!(gap >= 200_000_000, "replanned after {gap} ns");
        assert_eq!(pair[1].header.seq, pair[0].header.seq + 1);
    }
    for w in &received {
        assert_eq!(w.header.agent, AGENT);
        assert_eq!(w.agent_count, 2);
        assert_eq!(&w.agents[..2], &[AGENT, MATE]);
        assert_eq!(w.horizon, 5);
        for row in &w.positions_m[..2] {
            for wp in &row[..5] {
                assert!((0.0..=50.0).contains(&wp[0]) && (0.0..=50.0).contains(&wp[1]) && (1.0..=4.0).contains(&wp[2]), "{wp:?}");
            }
        }
        assert!(belief_origins.contains(&w.header.origin_ns), "origin {} not a published belief's", w.header.origin_ns);
        // measured: a real duration, below the replanning period
        assert!(w.compute_time_ns > 0 && w.compute_time_ns < 200_000_000, "compute {}", w.compute_time_ns);
        assert!(w.mutual_information > 0.0 && w.objective.is_finite());
    }
}

#[test]
fn unknown_config_key_exits_with_code_2() {
    let prefix = runtime::iox::unique_prefix("wpc");
    let (mut child, path) = spawn(&prefix, "compute_time_modle = \"measured\"\n", runtime::monotonic_ns());
    let code = wait_exit(&mut child, Duration::from_secs(10));
    let _ = std::fs::remove_file(path);
    assert_eq!(code, Some(2));
}
