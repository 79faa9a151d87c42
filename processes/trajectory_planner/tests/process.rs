//! `demait-trajectory-planner` as a process (wall clock, iceoryx2): it receives `Waypoints` and a
//! `VehicleState`, publishes a `Trajectory` starting at the vehicle's position, and exits 0 on
//! SIGTERM.
#![allow(clippy::needless_range_loop)] // index loops over axes read clearer here

use ipc_types::{HealthTopic, TrajectoryTopic, VehicleStateTopic, WaypointsTopic};
use runtime::ipc::{TopicPublisher, TopicSubscriber};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const AGENT: u32 = 4;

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

/// Kills the child if the test panics before its SIGTERM.
struct Guard(Option<Child>);
impl Drop for Guard {
    fn drop(&mut self) {
        if let Some(mut c) = self.0.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

#[test]
fn process_plans_from_the_vehicle_position_and_exits_cleanly_on_sigterm() {
    let prefix = runtime::iox::unique_prefix("tp");
    let origin = runtime::monotonic_ns();
    let node = runtime::ipc::tool_node("trajectory_planner_test", Some(&prefix)).unwrap();
    let mut trajectories = TopicSubscriber::<TrajectoryTopic>::new(&node, AGENT).unwrap();
    let mut health = TopicSubscriber::<HealthTopic>::new(&node, AGENT).unwrap();
    let mut vehicle_out = TopicPublisher::<VehicleStateTopic>::new(&node, AGENT).unwrap();
    let mut waypoints_out = TopicPublisher::<WaypointsTopic>::new(&node, AGENT).unwrap();

    let child = Command::new(env!("CARGO_BIN_EXE_demait-trajectory-planner"))
        .args(["--agent", &AGENT.to_string(), "--iox-prefix", &prefix, "--epoch-origin-ns", &origin.to_string()])
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null())
        .spawn()
        .expect("spawn demait-trajectory-planner");
    let mut guard = Guard(Some(child));

    // ready once it has published a heartbeat (its ports are attached by then)
    let deadline = Instant::now() + Duration::from_secs(20);
    let mut ready = false;
    while !ready && Instant::now() < deadline {
        health.wait(Duration::from_millis(50));
        health.drain(|_| ready = true);
    }
    assert!(ready, "no health heartbeat from the stage");

    let position = [3.5, -2.25, 4.0];
    let waypoints = [[8.0, 1.0, 4.0], [12.0, 6.0, 5.0]];
    let mut received: Option<ipc_types::Trajectory> = None;
    let deadline = Instant::now() + Duration::from_secs(20);
    let mut stamp_ns = 0;
    while received.is_none() && Instant::now() < deadline {
        // resend until it arrives: a sample sent before the stage's subscriber connected is
        // only delivered as history on the publisher's next update
        let now = runtime::monotonic_ns() - origin;
        vehicle_out
            .publish(now, 0, |m| {
                m.header.agent = AGENT;
                m.header.stamp_ns = now;
                m.position_m = position;
                m.attitude_wxyz = [1.0, 0.0, 0.0, 0.0];
            })
            .unwrap();
        if stamp_ns == 0 {
            stamp_ns = now;
            waypoints_out
                .publish(now, 0, |m| {
                    m.header.agent = AGENT;
                    m.header.seq = 1;
                    m.header.stamp_ns = now;
                    m.header.origin_ns = now - 1;
                    m.compute_time_ns = 40_000_000;
                    m.agent_count = 2;
                    m.horizon = 2;
                    m.agents[0] = AGENT + 1;
                    m.positions_m[0][0] = [50.0, 50.0, 50.0];
                    m.positions_m[0][1] = [60.0, 50.0, 50.0];
                    m.agents[1] = AGENT;
                    m.positions_m[1][0] = waypoints[0];
                    m.positions_m[1][1] = waypoints[1];
                })
                .unwrap();
        }
        vehicle_out.update_connections();
        waypoints_out.update_connections();
        trajectories.wait(Duration::from_millis(100));
        trajectories.drain(|m| {
            received.get_or_insert(*m);
        });
    }
    let t = received.expect("no trajectory from the process");
    assert_eq!(t.header.agent, AGENT);
    assert_eq!(t.header.origin_ns, stamp_ns - 1, "origin stamp of the waypoints propagated");
    assert!(t.start_ns >= stamp_ns + 40_000_000, "take-over no earlier than stamp + compute");
    assert_eq!(t.header.stamp_ns, t.start_ns);
    assert_eq!(t.coefficient_count, 10);
    assert_eq!(t.segment_count, 2);
    for axis in 0..3 {
        assert!((t.coefficients[0][axis][0] - position[axis]).abs() < 1e-9, "axis {axis}: {}", t.coefficients[0][axis][0]);
    }
    // and it ends on the last waypoint
    let last = &t.coefficients[1];
    let duration = t.durations_s[1];
    for axis in 0..3 {
        let end: f64 = last[axis].iter().rev().fold(0.0, |acc, c| acc * duration + c);
        assert!((end - waypoints[1][axis]).abs() < 1e-6, "axis {axis}: {end}");
    }

    let mut child = guard.0.take().unwrap();
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    assert_eq!(wait_exit(&mut child, Duration::from_secs(10)), Some(0), "SIGTERM must exit 0");
}
