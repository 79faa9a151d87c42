//! `demait-estimator` as a process in wall mode (no --lockstep): measurements published to it
//! over iceoryx2, `kill -9` mid-stream, restart, and the restored filter continues without
//! losing or double-counting a measurement. Also its resident memory at 10,000 particles.
//!
//! iceoryx2 keeps a publisher's history in the publisher's own process: when the estimator is
//! killed, the history of its `belief` service dies with it. Some process that outlives the
//! estimator must hold the last belief and offer it to the new instance; here the test does
//! (as the supervisor would): it subscribes to the belief and republishes the newest one on the
//! same service before restarting the estimator.

use estimator::scenario::{self, PAPER_TRUTH};
use estimator::Observation;
use ipc_types::*;
use runtime::ipc::{tool_node, TopicPublisher, TopicSubscriber};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const AGENT: u32 = 0;

fn measurement(o: &Observation, stamp_ns: u64, m: &mut Measurement) {
    m.header.agent = o.agent_id;
    m.header.seq = o.seq;
    m.header.stamp_ns = stamp_ns;
    m.header.origin_ns = stamp_ns;
    m.sensor_kind = match o.sensor {
        estimator::SensorKind::Mox => ipc_types::SensorKind::Mox.code(),
        estimator::SensorKind::Mps => ipc_types::SensorKind::Mps.code(),
    };
    m.flags = MEASUREMENT_COMPENSATED;
    m.position_m = o.position_m;
    m.value = o.compensated_value;
    m.raw_value = o.raw_value;
    m.sample_rate_hz = o.sample_rate_hz;
}

/// 16 sensors around the source, 2 per batch (as in the in-process test).
fn batches(steps: usize) -> Vec<Vec<Observation>> {
    let sensors = scenario::ring([25.0, 25.0], 4.0, 2.5, 16);
    let all = scenario::ring_observations(&PAPER_TRUTH, &gas_model::PlumeModel::default(), &sensors, steps, 2.0, None, 21);
    all.into_iter().enumerate().map(|(k, b)| b.into_iter().enumerate().filter(|(i, _)| i % 8 == k % 8).map(|(_, o)| o).collect()).collect()
}

fn spawn(prefix: &str, origin_ns: u64, config: &std::path::Path) -> Child {
    Command::new(env!("CARGO_BIN_EXE_demait-estimator"))
        .args(["--agent", &AGENT.to_string(), "--iox-prefix", prefix, "--seed", "5", "--health-period-s", "0.1"])
        .args(["--epoch-origin-ns", &origin_ns.to_string()])
        .arg("--config")
        .arg(config)
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null())
        .spawn()
        .expect("spawn demait-estimator")
}

fn write_config(particles: usize, tag: &str) -> std::path::PathBuf {
    let path = std::env::temp_dir().join(format!("estimator_{tag}_{}.toml", std::process::id()));
    std::fs::write(&path, format!("[filter]\nparticle_count = {particles}\n")).unwrap();
    path
}

/// The stage counters of the newest health message of process `pid`.
struct HealthWatch {
    sub: TopicSubscriber<HealthTopic>,
    latest: Vec<(u32, String, u64)>,
}

impl HealthWatch {
    fn poll(&mut self) {
        let latest = &mut self.latest;
        self.sub.drain(|h| {
            if h.stage != StageKind::Estimator.code() {
                return;
            }
            latest.retain(|(pid, _, _)| *pid != h.process_id);
            for c in &h.counters[..(h.counter_count as usize).min(HEALTH_COUNTERS)] {
                latest.push((h.process_id, name_str(&c.name).to_string(), c.value));
            }
        });
    }
    fn counter(&self, pid: u32, name: &str) -> Option<u64> {
        self.latest.iter().find(|(p, n, _)| *p == pid && n == name).map(|(_, _, v)| *v)
    }
    fn wait_for(&mut self, pid: u32, name: &str, timeout: Duration, done: impl Fn(u64) -> bool) -> Option<u64> {
        let deadline = Instant::now() + timeout;
        while Instant::now() < deadline {
            self.poll();
            if let Some(v) = self.counter(pid, name).filter(|v| done(*v)) {
                return Some(v);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        self.counter(pid, name)
    }
}

fn terminate(child: &mut Child) -> Option<i32> {
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    let deadline = Instant::now() + Duration::from_secs(5);
    while Instant::now() < deadline {
        if let Ok(Some(status)) = child.try_wait() {
            return status.code();
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    let _ = child.kill();
    let _ = child.wait();
    None
}

/// (2) kill -9 mid-stream, restart: the restored filter continues (update count from the old
/// value), folds every distinct measurement exactly once (also those published while it was
/// dead), and recognizes the replayed history as duplicates.
#[test]
// the first estimator is reaped where it is killed, which clippy cannot follow
#[allow(clippy::zombie_processes)]
fn sigkill_restart_continues_without_loss_or_double_counting() {
    let prefix = runtime::iox::unique_prefix("est");
    let node = tool_node("estimator_test", Some(&prefix)).unwrap();
    let mut own = TopicPublisher::<MeasurementTopic>::new(&node, AGENT).unwrap();
    let mut team = TopicPublisher::<TeamMeasurementTopic>::new(&node, AGENT).unwrap();
    let mut estimates = TopicSubscriber::<EstimateTopic>::new(&node, AGENT).unwrap();
    let mut beliefs = TopicSubscriber::<BeliefTopic>::new(&node, AGENT).unwrap();
    let mut keeper = TopicPublisher::<BeliefTopic>::new(&node, AGENT).unwrap();
    let mut health = HealthWatch { sub: TopicSubscriber::<HealthTopic>::new(&node, AGENT).unwrap(), latest: Vec::new() };
    let config = write_config(2_000, "restart");
    let origin = runtime::monotonic_ns();
    let mission_now = || runtime::monotonic_ns() - origin;

    let mut first = spawn(&prefix, origin, &config);
    let first_pid = first.id();
    assert!(health.wait_for(first_pid, "updates", Duration::from_secs(20), |_| true).is_some(), "estimator never reported");

    let all = batches(90);
    let (kill_at, restart_at) = (40, 55);
    let mut last_belief = boxed_zeroed::<Belief>();
    let mut have_belief = false;
    let mut old_counts = Vec::new();
    let mut new_counts = Vec::new();
    let mut second: Option<Child> = None;
    let mut published = 0;
    for (k, batch) in all.iter().enumerate() {
        if k == kill_at {
            // Mid-stream: the previous batch was published a few ms ago, maybe not yet folded.
            unsafe { libc::kill(first.id() as i32, libc::SIGKILL) };
            let _ = first.wait(); // reap: an unreaped child still looks alive to iceoryx2
            estimates.drain(|e| old_counts.push(e.update_count));
            beliefs.drain(|b| {
                (*last_belief).clone_from(b);
                have_belief = true;
            });
            assert!(have_belief, "no belief before the kill");
            // hold the last belief on the service for the next instance
            keeper.publish(mission_now(), 0, |b| b.clone_from(&last_belief)).unwrap();
        }
        if k == restart_at {
            second = Some(spawn(&prefix, origin, &config));
        }
        let stamp = mission_now();
        for o in batch {
            if o.agent_id == AGENT {
                own.publish(stamp, 0, |m| measurement(o, stamp, m)).unwrap();
            } else {
                team.publish(stamp, 0, |m| measurement(o, stamp, m)).unwrap();
            }
            published += 1;
        }
        // ~10 batches per second; keep delivering history to new subscribers meanwhile
        for _ in 0..5 {
            std::thread::sleep(Duration::from_millis(20));
            keeper.update_connections();
            own.update_connections();
            team.update_connections();
            if k < kill_at {
                beliefs.drain(|b| {
                    (*last_belief).clone_from(b);
                    have_belief = true;
                });
            }
        }
        let sink = if k < kill_at { &mut old_counts } else { &mut new_counts };
        estimates.drain(|e| sink.push(e.update_count));
    }
    let mut second = second.unwrap();
    let second_pid = second.id();
    let folded = health.wait_for(second_pid, "observations_folded", Duration::from_secs(20), |v| v >= published);
    estimates.drain(|e| new_counts.push(e.update_count));
    let restored = health.counter(second_pid, "restored");
    let duplicates = health.counter(second_pid, "duplicates");
    let rejected = health.counter(second_pid, "observations_rejected");
    let updates = health.counter(second_pid, "updates");
    eprintln!(
        "published {published}; belief at update {}; old estimates {:?}..{:?}; new {:?}..{:?}; \
         new process: restored {restored:?} folded {folded:?} duplicates {duplicates:?} rejected {rejected:?} updates {updates:?}",
        last_belief.header.seq,
        old_counts.first(),
        old_counts.last(),
        new_counts.first(),
        new_counts.last(),
    );
    assert_eq!(terminate(&mut second), Some(0), "clean exit on SIGTERM");
    let _ = std::fs::remove_file(&config);

    assert_eq!(restored, Some(1), "the new instance did not restore");
    let belief_updates = last_belief.header.seq as u32;
    // 40 batches take over 4 s, and the default stage updates at most once per 0.5 s
    assert!(belief_updates >= 5, "belief too early: {belief_updates}");
    let first_new = *new_counts.first().expect("no estimate after the restart");
    assert_eq!(first_new, belief_updates + 1, "update count continues from the belief");
    assert!(first_new <= old_counts.last().unwrap() + 1);
    assert!(new_counts.windows(2).all(|w| w[1] > w[0]), "update count not increasing: {new_counts:?}");
    assert_eq!(folded, Some(published), "each distinct measurement folded exactly once");
    // the replayed history (everything published before the restart) was recognized
    // (a wall-clock activation may split a batch, so updates ≠ batches: count measurements)
    let before_kill = 2 * kill_at as u64;
    let d = duplicates.unwrap_or(0);
    assert!(d <= before_kill && d + 4 >= before_kill, "replayed history not recognized: {d} of {before_kill}");
    assert_eq!(rejected, duplicates, "only duplicates rejected");
}

fn status_kib(pid: u32, key: &str) -> Option<u64> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = text.lines().find(|l| l.starts_with(key))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

/// Resident memory of `demait-estimator` with 10,000 particles after 30 updates (VmRSS, VmHWM,
/// and the shared-memory part RssShmem: the belief service's samples).
#[test]
fn resident_memory_at_ten_thousand_particles() {
    let prefix = runtime::iox::unique_prefix("estm");
    let node = tool_node("estimator_rss", Some(&prefix)).unwrap();
    let mut team = TopicPublisher::<TeamMeasurementTopic>::new(&node, AGENT).unwrap();
    let mut health = HealthWatch { sub: TopicSubscriber::<HealthTopic>::new(&node, AGENT).unwrap(), latest: Vec::new() };
    let config = write_config(10_000, "rss");
    let origin = runtime::monotonic_ns();
    let mut child = spawn(&prefix, origin, &config);
    let pid = child.id();
    assert!(health.wait_for(pid, "updates", Duration::from_secs(20), |_| true).is_some());
    let all = batches(30);
    let mut published = 0;
    for batch in &all {
        let stamp = runtime::monotonic_ns() - origin;
        for o in batch {
            // as team data, so agent ids need not be this robot's
            team.publish(stamp, 0, |m| measurement(o, stamp, m)).unwrap();
            published += 1;
        }
        std::thread::sleep(Duration::from_millis(60));
    }
    let folded = health.wait_for(pid, "observations_folded", Duration::from_secs(20), |v| v >= published);
    let (rss, hwm, shmem, anon) =
        (status_kib(pid, "VmRSS:"), status_kib(pid, "VmHWM:"), status_kib(pid, "RssShmem:"), status_kib(pid, "RssAnon:"));
    eprintln!("estimator, 10,000 particles, {folded:?} observations folded: VmRSS {rss:?} kB, VmHWM {hwm:?} kB, RssAnon {anon:?} kB, RssShmem {shmem:?} kB");
    assert_eq!(terminate(&mut child), Some(0));
    let _ = std::fs::remove_file(&config);
    assert_eq!(folded, Some(published));
    let rss = rss.expect("VmRSS");
    // 10k particles are ~1 MB of state; the rest is code, iceoryx2 segments, thread stacks.
    assert!(rss < 256 * 1024, "resident memory {rss} kB");
}
