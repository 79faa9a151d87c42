//! `demait bench ipc`: per-hop latency through the runtime versus bare iceoryx2 and a pipe.
//!
//! Every case is a ping-pong between this process and a peer process (this binary, re-executed
//! with a hidden environment variable). The peer measures the one-way hop "publish → WaitSet
//! wake-up → receive" on the shared monotonic clock and sends the figure back; the next ping
//! leaves only after the pong arrived, so hops never queue.

use anyhow::{anyhow, bail, Context as _, Result};
use hdrhistogram::Histogram;
use ipc_types::{Belief, Ping64, Ping64Topic, PingBeliefTopic, PongTopic, StageKind};
use runtime::ipc::{TopicPublisher, TopicSubscriber};
use runtime::{Context, Input, Output, PortDeclarations, Stage, StageError};
use std::io::{Read, Write};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

/// Environment variable that turns `demait` into a benchmark peer.
pub const PEER_ENV: &str = "DEMAIT_IPC_BENCH_PEER";

struct EchoStage<T: ipc_types::Topic> {
    input: Input<T>,
    output: Output<PongTopic>,
}

impl<T: ipc_types::Topic> Stage for EchoStage<T> {
    fn kind(&self) -> StageKind {
        StageKind::Test
    }
    fn step(&mut self, ctx: &mut dyn Context) -> Result<(), StageError> {
        let now = ctx.now_ns();
        let mut hops = Vec::new();
        ctx.take(self.input, |m| {
            let h = ipc_types::Message::header(m);
            hops.push((h.seq, now.saturating_sub(h.sent_ns)));
        });
        for (seq, hop) in hops {
            ctx.publish(self.output, |p| {
                p.header.seq = seq;
                p.value = [hop, 0, 0];
            })?;
        }
        Ok(())
    }
}

fn runtime_peer<T: ipc_types::Topic>(prefix: &str, origin: u64) -> Result<()> {
    let mut ports = PortDeclarations::new();
    let stage = EchoStage::<T> { input: ports.input::<T>(1), output: ports.output::<PongTopic>(1) };
    let options = runtime::ipc::HostOptions {
        agent: 1,
        epoch: 0,
        iox_prefix: Some(prefix.to_string()),
        time: runtime::ipc::TimeSource::Wall(runtime::WallClock::from_monotonic_origin(origin)),
        health_period_ns: 1_000_000_000,
    };
    runtime::ipc::IpcHost::new(Box::new(stage), ports, options)?.run()?;
    Ok(())
}

fn bare_peer(prefix: &str, n: usize) -> Result<()> {
    use iceoryx2::prelude::*;
    let config = runtime::iox::config(Some(prefix))?;
    let node = NodeBuilder::new().config(&config).create::<ipc::Service>().map_err(|e| anyhow!("{e:?}"))?;
    let ping = node
        .service_builder(&"bench/bare/ping".try_into().map_err(|e| anyhow!("{e:?}"))?)
        .publish_subscribe::<Ping64>()
        .open_or_create()
        .map_err(|e| anyhow!("{e:?}"))?;
    let pong = node
        .service_builder(&"bench/bare/pong".try_into().map_err(|e| anyhow!("{e:?}"))?)
        .publish_subscribe::<Ping64>()
        .open_or_create()
        .map_err(|e| anyhow!("{e:?}"))?;
    let ping_ev = node
        .service_builder(&"bench/bare/ping".try_into().map_err(|e| anyhow!("{e:?}"))?)
        .event()
        .open_or_create()
        .map_err(|e| anyhow!("{e:?}"))?;
    let pong_ev = node
        .service_builder(&"bench/bare/pong".try_into().map_err(|e| anyhow!("{e:?}"))?)
        .event()
        .open_or_create()
        .map_err(|e| anyhow!("{e:?}"))?;
    let sub = ping.subscriber_builder().create().map_err(|e| anyhow!("{e:?}"))?;
    let publisher = pong.publisher_builder().create().map_err(|e| anyhow!("{e:?}"))?;
    let listener = ping_ev.listener_builder().create().map_err(|e| anyhow!("{e:?}"))?;
    let notifier = pong_ev.notifier_builder().create().map_err(|e| anyhow!("{e:?}"))?;
    let mut done = 0;
    while done < n {
        listener.blocking_wait(|_| {}).map_err(|e| anyhow!("{e:?}"))?;
        let now = runtime::monotonic_ns();
        while let Some(s) = sub.receive().map_err(|e| anyhow!("{e:?}"))? {
            let hop = now.saturating_sub(s.payload().header.sent_ns);
            let mut reply = Ping64::default();
            reply.header.seq = s.payload().header.seq;
            reply.value = [hop, 0, 0];
            publisher.send_copy(reply).map_err(|e| anyhow!("{e:?}"))?;
            notifier.notify().map_err(|e| anyhow!("{e:?}"))?;
            done += 1;
        }
    }
    Ok(())
}

fn pipe_peer(n: usize) -> Result<()> {
    let (mut input, mut output) = (std::io::stdin().lock(), std::io::stdout().lock());
    let mut buf = [0u8; 8];
    for _ in 0..n {
        input.read_exact(&mut buf)?;
        let hop = runtime::monotonic_ns().saturating_sub(u64::from_le_bytes(buf));
        output.write_all(&hop.to_le_bytes())?;
        output.flush()?;
    }
    Ok(())
}

/// Entry point when this process is a peer (see [`PEER_ENV`]).
pub fn peer_main(spec: &str) -> Result<()> {
    let parts: Vec<&str> = spec.split(':').collect();
    let [mode, prefix, origin, n] = parts[..] else { bail!("bad peer spec {spec:?}") };
    let origin: u64 = origin.parse()?;
    let n: usize = n.parse()?;
    match mode {
        "runtime64" => runtime_peer::<Ping64Topic>(prefix, origin),
        "runtime_belief" => runtime_peer::<PingBeliefTopic>(prefix, origin),
        "bare" => bare_peer(prefix, n),
        "pipe" => pipe_peer(n),
        other => bail!("unknown peer mode {other:?}"),
    }
}

fn spawn_peer(mode: &str, prefix: &str, origin: u64, n: usize, piped: bool) -> Result<Child> {
    let exe = std::env::current_exe()?;
    let mut cmd = Command::new(exe);
    cmd.env(PEER_ENV, format!("{mode}:{prefix}:{origin}:{n}")).env("RUST_LOG", "warn").arg("bench").arg("ipc");
    if piped {
        cmd.stdin(Stdio::piped()).stdout(Stdio::piped());
    } else {
        cmd.stdin(Stdio::null());
    }
    cmd.spawn().context("cannot start benchmark peer")
}

fn summary(h: &Histogram<u64>) -> serde_json::Value {
    serde_json::json!({
        "count": h.len(),
        "p50_us": h.value_at_quantile(0.5) as f64 / 1000.0,
        "p99_us": h.value_at_quantile(0.99) as f64 / 1000.0,
        "max_us": h.max() as f64 / 1000.0,
    })
}

fn histogram() -> Histogram<u64> {
    Histogram::new_with_bounds(1, 10_000_000_000, 3).expect("static histogram bounds are valid")
}

fn run_runtime_case<T: ipc_types::Topic>(mode: &str, n: usize, warmup: usize) -> Result<Histogram<u64>> {
    let prefix = runtime::iox::unique_prefix("bench");
    let origin = runtime::monotonic_ns();
    let node = runtime::ipc::tool_node("ipc_bench", Some(&prefix))?;
    let mut ping = TopicPublisher::<T>::new(&node, 1)?;
    let mut pong = TopicSubscriber::<PongTopic>::new(&node, 1)?;
    let mut peer = spawn_peer(mode, &prefix, origin, n + warmup, false)?;
    let mut hist = histogram();
    let mut seq = 0u64;
    // wait until the peer has attached: ping until the first pong comes back
    let mut connected = false;
    for _ in 0..500 {
        seq += 1;
        let s = seq;
        ping.publish(runtime::monotonic_ns() - origin, 0, |m| ipc_types::Message::header_mut(m).seq = s).map_err(|e| anyhow!("{e}"))?;
        if pong.wait(Duration::from_millis(20)) {
            let mut got = false;
            pong.drain(|_| got = true);
            if got {
                connected = true;
                break;
            }
        }
    }
    if !connected {
        let _ = peer.kill();
        bail!("benchmark peer {mode} never answered");
    }
    for i in 0..n + warmup {
        seq += 1;
        let s = seq;
        ping.publish(runtime::monotonic_ns() - origin, 0, |m| ipc_types::Message::header_mut(m).seq = s).map_err(|e| anyhow!("{e}"))?;
        let mut answered = false;
        while !answered {
            if !pong.wait(Duration::from_secs(2)) {
                bail!("benchmark peer {mode} stopped answering at message {i}");
            }
            pong.drain(|m| {
                if m.header.seq == s {
                    answered = true;
                    if i >= warmup {
                        let _ = hist.record(m.value[0].max(1));
                    }
                }
            });
        }
    }
    unsafe { libc::kill(peer.id() as i32, libc::SIGTERM) };
    let _ = peer.wait();
    Ok(hist)
}

fn run_bare_case(n: usize, warmup: usize) -> Result<Histogram<u64>> {
    use iceoryx2::prelude::*;
    let prefix = runtime::iox::unique_prefix("bare");
    let config = runtime::iox::config(Some(&prefix))?;
    let node = NodeBuilder::new().config(&config).create::<ipc::Service>().map_err(|e| anyhow!("{e:?}"))?;
    let name = |s: &str| -> Result<ServiceName> { ServiceName::new(s).map_err(|e| anyhow!("{e:?}")) };
    let ping =
        node.service_builder(&name("bench/bare/ping")?).publish_subscribe::<Ping64>().open_or_create().map_err(|e| anyhow!("{e:?}"))?;
    let pong =
        node.service_builder(&name("bench/bare/pong")?).publish_subscribe::<Ping64>().open_or_create().map_err(|e| anyhow!("{e:?}"))?;
    let ping_ev = node.service_builder(&name("bench/bare/ping")?).event().open_or_create().map_err(|e| anyhow!("{e:?}"))?;
    let pong_ev = node.service_builder(&name("bench/bare/pong")?).event().open_or_create().map_err(|e| anyhow!("{e:?}"))?;
    let publisher = ping.publisher_builder().create().map_err(|e| anyhow!("{e:?}"))?;
    let sub = pong.subscriber_builder().create().map_err(|e| anyhow!("{e:?}"))?;
    let notifier = ping_ev.notifier_builder().create().map_err(|e| anyhow!("{e:?}"))?;
    let listener = pong_ev.listener_builder().create().map_err(|e| anyhow!("{e:?}"))?;
    let total = n + warmup;
    let mut peer = spawn_peer("bare", &prefix, 0, total, false)?;
    // the peer attaches asynchronously: wait until it is a listener of the ping event
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    while ping_ev.dynamic_config().number_of_listeners() == 0 || ping.dynamic_config().number_of_subscribers() == 0 {
        if std::time::Instant::now() > deadline {
            let _ = peer.kill();
            bail!("bare iceoryx2 peer never attached");
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let mut hist = histogram();
    for i in 0..total {
        let mut m = Ping64::default();
        m.header.seq = i as u64;
        m.header.sent_ns = runtime::monotonic_ns();
        publisher.send_copy(m).map_err(|e| anyhow!("{e:?}"))?;
        notifier.notify().map_err(|e| anyhow!("{e:?}"))?;
        let mut answered = false;
        while !answered {
            listener.timed_wait(|_| {}, Duration::from_secs(2)).map_err(|e| anyhow!("{e:?}"))?;
            while let Some(s) = sub.receive().map_err(|e| anyhow!("{e:?}"))? {
                if s.payload().header.seq == i as u64 {
                    answered = true;
                    if i >= warmup {
                        let _ = hist.record(s.payload().value[0].max(1));
                    }
                }
            }
        }
    }
    let _ = peer.wait();
    Ok(hist)
}

fn run_pipe_case(n: usize, warmup: usize) -> Result<Histogram<u64>> {
    let total = n + warmup;
    let mut peer = spawn_peer("pipe", "none", 0, total, true)?;
    let mut to_peer = peer.stdin.take().ok_or_else(|| anyhow!("no pipe to peer"))?;
    let mut from_peer = peer.stdout.take().ok_or_else(|| anyhow!("no pipe from peer"))?;
    let mut hist = histogram();
    let mut buf = [0u8; 8];
    for i in 0..total {
        to_peer.write_all(&runtime::monotonic_ns().to_le_bytes())?;
        to_peer.flush()?;
        from_peer.read_exact(&mut buf)?;
        if i >= warmup {
            let _ = hist.record(u64::from_le_bytes(buf).max(1));
        }
    }
    let _ = peer.wait();
    Ok(hist)
}

/// Runs all cases and returns the JSON report.
pub fn run(quick: bool) -> Result<serde_json::Value> {
    if let Ok(spec) = std::env::var(PEER_ENV) {
        peer_main(&spec)?;
        std::process::exit(0);
    }
    let n = if quick { 2_000 } else { 100_000 };
    let warmup = n / 20;
    let runtime_64 = run_runtime_case::<Ping64Topic>("runtime64", n, warmup)?;
    let runtime_belief = run_runtime_case::<PingBeliefTopic>("runtime_belief", n, warmup)?;
    let bare = run_bare_case(n, warmup)?;
    let pipe = run_pipe_case(n, warmup)?;
    let p50 = |h: &Histogram<u64>| h.value_at_quantile(0.5) as f64;
    let p99 = |h: &Histogram<u64>| h.value_at_quantile(0.99) as f64;
    Ok(serde_json::json!({
        "messages_per_case": n,
        "belief_message_bytes": core::mem::size_of::<Belief>(),
        "runtime_64B": summary(&runtime_64),
        "runtime_belief": summary(&runtime_belief),
        "bare_iceoryx2": summary(&bare),
        "pipe": summary(&pipe),
        "ratio_belief_over_64B_p50": p50(&runtime_belief) / p50(&runtime_64),
        "ratio_belief_over_64B_p99": p99(&runtime_belief) / p99(&runtime_64),
        "ratio_runtime_over_bare_p50": p50(&runtime_64) / p50(&bare),
        "ratio_runtime_over_bare_p99": p99(&runtime_64) / p99(&bare),
    }))
}
