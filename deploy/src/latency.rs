//! Latency profiling: `demait latency` (per-hop summaries of a running pipeline, from every
//! stage's `Health`), the mission's `latency.json`, and the merge of per-process Chrome traces.
//!
//! Every stage host records (see `runtime::health`): each input hop (receive − `sent_ns`, per
//! input topic), its compute time per activation (wall clock), each output's age (publish −
//! `origin_ns`, the age of the information since the sensor sample) and the stage's own figures
//! (the controller's `origin_to_setpoint` is the end-to-end sensor sample → set-point age).
//! Under lockstep, hops and ages are **simulated time**; compute is always wall clock. Every
//! row says which.

use anyhow::{Context as _, Result};
use ipc_types::{latency_clock, latency_kind, name_str, Health, HealthTopic, LatencySummary, StageKind, MAX_AGENTS};
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::path::Path;
use std::time::{Duration, Instant};

/// The stage-recorded figure that is the end-to-end sensor sample → set-point age.
pub const END_TO_END_HOP: &str = "origin_to_setpoint";

/// Arguments of `demait latency`.
#[derive(Debug, Clone, clap::Args)]
pub struct LatencyArgs {
    /// Only this robot (default: every robot whose health service exists under the prefix).
    #[arg(long)]
    pub agent: Option<u32>,
    /// iceoryx2 resource prefix of the running mission (a mission's is `dmm<pid>_`; else
    /// $DEMAIT_IOX_PREFIX, else iceoryx2's default).
    #[arg(long)]
    pub iox_prefix: Option<String>,
    /// How long to listen (s): at least one health period (1 s of the stages' clock).
    #[arg(long, default_value_t = 3.0)]
    pub duration_s: f64,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// The latest latency summaries of one stage.
#[derive(Debug, Clone)]
pub struct StageLatency {
    /// The robot.
    pub agent: u32,
    /// The stage (`StageKind::name`, or `unknown`).
    pub stage: &'static str,
    /// Summaries in the stage's first-recorded order.
    pub summaries: Vec<LatencySummary>,
}

/// Key of a stage in a collection: (agent, stage kind code).
pub type StageKey = (u32, u32);

impl StageLatency {
    /// From a health message (its valid summaries).
    pub fn from_health(h: &Health) -> Self {
        let n = (h.latency_count as usize).min(h.latencies.len());
        Self {
            agent: h.header.agent,
            stage: StageKind::from_code(h.stage).map_or("unknown", StageKind::name),
            summaries: h.latencies.get(..n).unwrap_or_default().to_vec(),
        }
    }

    /// From an in-process host's recorder.
    pub fn from_recorder(agent: u32, kind: StageKind, recorder: &runtime::HealthRecorder) -> Self {
        Self { agent, stage: kind.name(), summaries: recorder.summaries() }
    }
}

/// The name of a [`latency_kind`] code.
pub fn kind_name(kind: u32) -> &'static str {
    match kind {
        latency_kind::INPUT_HOP => "input_hop",
        latency_kind::COMPUTE => "compute",
        latency_kind::OUTPUT_AGE => "output_age",
        latency_kind::STAGE => "stage",
        _ => "unknown",
    }
}

/// The name of a [`latency_clock`] code.
pub fn clock_name(clock: u32) -> &'static str {
    match clock {
        latency_clock::WALL => "wall",
        latency_clock::SIMULATED => "simulated",
        _ => "unknown",
    }
}

fn summary_json(s: &LatencySummary) -> Value {
    json!({
        "hop": name_str(&s.name),
        "kind": kind_name(s.kind),
        "clock": clock_name(s.clock),
        "count": s.count,
        "p50_ns": s.p50_ns,
        "p99_ns": s.p99_ns,
        "max_ns": s.max_ns,
    })
}

/// One row of the team view: a hop of one stage kind over every robot.
#[derive(Debug, Clone, PartialEq)]
pub struct TeamRow {
    /// Stage name.
    pub stage: &'static str,
    /// Kind code.
    pub kind: u32,
    /// Hop name.
    pub hop: String,
    /// Clock code.
    pub clock: u32,
    /// Robots that reported it.
    pub agents: usize,
    /// Samples over every robot.
    pub count: u64,
    /// Median over the robots of their medians (ns).
    pub p50_ns: u64,
    /// Worst robot's 99th percentile (ns).
    pub p99_ns: u64,
    /// Largest sample of any robot (ns).
    pub max_ns: u64,
}

/// Combines every robot's summaries of the same stage, kind and hop. Percentiles of different
/// histograms do not merge exactly: the row gives the median of the robots' medians, the worst
/// robot's p99 and the overall maximum.
pub fn team_rows(stages: &[StageLatency]) -> Vec<TeamRow> {
    let mut groups: BTreeMap<(&'static str, u32, String), Vec<&LatencySummary>> = BTreeMap::new();
    let mut order = Vec::new();
    for s in stages {
        for summary in &s.summaries {
            let key = (s.stage, summary.kind, name_str(&summary.name).to_string());
            if !groups.contains_key(&key) {
                order.push(key.clone());
            }
            groups.entry(key).or_default().push(summary);
        }
    }
    order
        .into_iter()
        .filter_map(|key| {
            let group = groups.get(&key)?;
            let mut p50s: Vec<u64> = group.iter().map(|s| s.p50_ns).collect();
            p50s.sort_unstable();
            Some(TeamRow {
                stage: key.0,
                kind: key.1,
                hop: key.2.clone(),
                clock: group.first().map_or(0, |s| s.clock),
                agents: group.len(),
                count: group.iter().map(|s| s.count).sum(),
                p50_ns: p50s.get(p50s.len() / 2).copied().unwrap_or(0),
                p99_ns: group.iter().map(|s| s.p99_ns).max().unwrap_or(0),
                max_ns: group.iter().map(|s| s.max_ns).max().unwrap_or(0),
            })
        })
        .collect()
}

/// The stable stage order of reports: robot, then pipeline order.
fn sorted(stages: &BTreeMap<StageKey, StageLatency>) -> Vec<StageLatency> {
    stages.values().cloned().collect()
}

/// The JSON report (`latency.json`, `demait latency --json`).
pub fn report_json(stages: &BTreeMap<StageKey, StageLatency>) -> Value {
    let list = sorted(stages);
    let per_stage: Vec<Value> = list
        .iter()
        .map(|s| json!({ "agent": s.agent, "stage": s.stage, "hops": s.summaries.iter().map(summary_json).collect::<Vec<_>>() }))
        .collect();
    let end_to_end: Vec<Value> = list
        .iter()
        .filter(|s| s.stage == StageKind::Controller.name())
        .flat_map(|s| {
            s.summaries.iter().filter(|x| x.kind == latency_kind::STAGE && name_str(&x.name) == END_TO_END_HOP).map(move |x| {
                let mut v = summary_json(x);
                v["agent"] = json!(s.agent);
                v
            })
        })
        .collect();
    let team: Vec<Value> = team_rows(&list)
        .iter()
        .map(|r| {
            json!({
                "stage": r.stage, "kind": kind_name(r.kind), "hop": r.hop, "clock": clock_name(r.clock),
                "agents": r.agents, "count": r.count,
                "p50_ns_median_of_agents": r.p50_ns, "p99_ns_worst_agent": r.p99_ns, "max_ns": r.max_ns,
            })
        })
        .collect();
    json!({
        "units": "ns",
        "kinds": {
            "input_hop": "receive time - header.sent_ns, per input topic",
            "compute": "duration of one stage activation",
            "output_age": "publish time - header.origin_ns (age since the sensor sample), per output topic",
            "stage": "recorded by the stage itself; origin_to_setpoint = sensor sample -> set-point sent to the autopilot",
        },
        "clocks": {
            "wall": "monotonic wall clock",
            "simulated": "lockstep simulated time: hops are multiples of the tick spacing, not transport delays",
        },
        "end_to_end": end_to_end,
        "team": team,
        "stages": per_stage,
    })
}

fn ms(ns: u64) -> String {
    format!("{:.3}", ns as f64 * 1e-6)
}

/// The human-readable table of `demait latency`.
pub fn report_table(stages: &BTreeMap<StageKey, StageLatency>) -> String {
    use std::fmt::Write as _;
    let list = sorted(stages);
    let mut out = String::new();
    let _ = writeln!(
        out,
        "{:<5} {:<18} {:<10} {:<24} {:<9} {:>8} {:>11} {:>11} {:>11}",
        "agent", "stage", "kind", "hop", "clock", "count", "p50_ms", "p99_ms", "max_ms"
    );
    for s in &list {
        for x in &s.summaries {
            let _ = writeln!(
                out,
                "{:<5} {:<18} {:<10} {:<24} {:<9} {:>8} {:>11} {:>11} {:>11}",
                s.agent,
                s.stage,
                kind_name(x.kind),
                name_str(&x.name),
                clock_name(x.clock),
                x.count,
                ms(x.p50_ns),
                ms(x.p99_ns),
                ms(x.max_ns)
            );
        }
    }
    let e2e: Vec<_> = list
        .iter()
        .filter(|s| s.stage == StageKind::Controller.name())
        .flat_map(|s| s.summaries.iter().filter(|x| name_str(&x.name) == END_TO_END_HOP).map(move |x| (s.agent, x)))
        .collect();
    let _ = writeln!(out, "\nend to end (sensor sample -> set-point, controller `{END_TO_END_HOP}`):");
    if e2e.is_empty() {
        let _ = writeln!(out, "  none reported (no controller, or it has not tracked a trajectory yet)");
    }
    for (agent, x) in e2e {
        let _ = writeln!(
            out,
            "  agent {agent}: p50 {} ms  p99 {} ms  max {} ms  ({} samples, {})",
            ms(x.p50_ns),
            ms(x.p99_ns),
            ms(x.max_ns),
            x.count,
            clock_name(x.clock)
        );
    }
    out
}

/// Writes `DIR/latency.json`.
pub fn write_json(dir: &Path, stages: &BTreeMap<StageKey, StageLatency>) -> Result<()> {
    let path = dir.join("latency.json");
    std::fs::write(&path, serde_json::to_string_pretty(&report_json(stages))?).with_context(|| format!("cannot write {}", path.display()))
}

/// Keeps a health message's summaries as its stage's latest.
pub fn keep_latest(stages: &mut BTreeMap<StageKey, StageLatency>, h: &Health) {
    stages.insert((h.header.agent, h.stage), StageLatency::from_health(h));
}

/// Listens to the health services of a running pipeline for `duration`; the latest summaries
/// of every stage.
pub fn collect(agents: &[u32], iox_prefix: Option<&str>, duration: Duration) -> Result<BTreeMap<StageKey, StageLatency>> {
    let node = runtime::ipc::tool_node(&format!("latency_{}", std::process::id()), iox_prefix)?;
    let mut subscribers =
        agents.iter().map(|&a| runtime::ipc::TopicSubscriber::<HealthTopic>::new(&node, a)).collect::<Result<Vec<_>, _>>()?;
    let mut stages = BTreeMap::new();
    let started = Instant::now();
    loop {
        for s in &mut subscribers {
            s.drain(|h| keep_latest(&mut stages, h));
        }
        if started.elapsed() >= duration {
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    Ok(stages)
}

/// The robots whose health service exists under the prefix.
fn existing_agents(iox_prefix: Option<&str>) -> Result<Vec<u32>> {
    use iceoryx2::prelude::*;
    let config = runtime::iox::config(iox_prefix)?;
    let mut agents = Vec::new();
    for agent in 0..MAX_AGENTS as u32 {
        let name = ipc_types::service_name::<HealthTopic>(agent);
        let service_name = ServiceName::new(&name).map_err(|e| anyhow::anyhow!("service name {name:?}: {e:?}"))?;
        let exists = ipc::Service::does_exist(&service_name, &config, MessagingPattern::PublishSubscribe)
            .map_err(|e| anyhow::anyhow!("cannot look up {name}: {e:?}"))?;
        if exists {
            agents.push(agent);
        }
    }
    Ok(agents)
}

/// `demait latency`.
pub fn run(args: &LatencyArgs) -> Result<()> {
    let prefix = args.iox_prefix.as_deref();
    // Only existing services: opening one would create it under a wrong prefix and wait in vain.
    let agents: Vec<u32> = existing_agents(prefix)?.into_iter().filter(|&a| args.agent.is_none_or(|only| only == a)).collect();
    if agents.is_empty() {
        anyhow::bail!("no health service found under the prefix {prefix:?}: is a pipeline running (a mission's prefix is dmm<pid>_)?");
    }
    let stages = collect(&agents, prefix, Duration::from_secs_f64(args.duration_s.max(0.0)))?;
    if stages.is_empty() {
        anyhow::bail!("no health message within {} s from agents {agents:?}", args.duration_s);
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report_json(&stages))?);
    } else {
        print!("{}", report_table(&stages));
    }
    Ok(())
}

/// Merges per-process Chrome traces into one: each file becomes one process (`pid` = its index,
/// named after the file stem), with its timestamps moved onto a common axis using its
/// `trace_clock` event (see `runtime::process::TRACE_CLOCK_EVENT`). A file cut short by a kill
/// (no closing `]`) is read up to its last complete entry.
pub fn merge_traces(inputs: &[(String, String)]) -> Value {
    let parsed: Vec<(String, Vec<Value>)> = inputs.iter().map(|(name, text)| (name.clone(), parse_trace(text))).collect();
    // CLOCK_MONOTONIC (µs) at each file's ts = 0.
    let origins: Vec<Option<f64>> = parsed.iter().map(|(_, events)| trace_origin_us(events)).collect();
    let earliest = origins.iter().flatten().copied().fold(f64::INFINITY, f64::min);
    let mut merged = Vec::new();
    for (pid, ((name, events), origin)) in parsed.into_iter().zip(origins).enumerate() {
        let shift = origin.filter(|_| earliest.is_finite()).map_or(0.0, |o| o - earliest);
        merged.push(json!({ "ph": "M", "name": "process_name", "pid": pid, "tid": 0, "args": { "name": name } }));
        for mut e in events {
            if let Some(ts) = e.get("ts").and_then(Value::as_f64) {
                e["ts"] = json!(ts + shift);
            }
            e["pid"] = json!(pid);
            merged.push(e);
        }
    }
    Value::Array(merged)
}

fn parse_trace(text: &str) -> Vec<Value> {
    if let Ok(Value::Array(events)) = serde_json::from_str::<Value>(text) {
        return events;
    }
    // Cut short: keep the complete entries (one per line after the opening `[`).
    text.lines()
        .filter_map(|line| serde_json::from_str::<Value>(line.trim().trim_start_matches('[').trim_end_matches(',')).ok())
        .filter(Value::is_object)
        .collect()
}

fn trace_origin_us(events: &[Value]) -> Option<f64> {
    events.iter().find_map(|e| {
        let args = e.get("args")?;
        let monotonic_ns = args.get("monotonic_ns")?;
        let monotonic_ns = monotonic_ns.as_f64().or_else(|| monotonic_ns.as_str()?.parse::<f64>().ok())?;
        let ts = e.get("ts")?.as_f64()?;
        Some(monotonic_ns * 1e-3 - ts)
    })
}

/// The `--trace FILE` arguments of a mission's stage process `process` (none when not tracing):
/// each writes `OUT/trace/<process>.json` (absolute, since children run in their own folder).
pub fn trace_args(enabled: bool, out: &Path, process: &str) -> Result<Vec<String>> {
    if !enabled {
        return Ok(Vec::new());
    }
    let dir = out.join("trace");
    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let dir = std::fs::canonicalize(&dir).with_context(|| format!("cannot resolve {}", dir.display()))?;
    Ok(vec!["--trace".into(), dir.join(format!("{process}.json")).display().to_string()])
}

/// Merges every `*.json` in `dir` (sorted by name) into `out`.
pub fn merge_trace_dir(dir: &Path, out: &Path) -> Result<usize> {
    let mut files: Vec<_> = std::fs::read_dir(dir)
        .with_context(|| format!("cannot read {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "json"))
        .collect();
    files.sort();
    let mut inputs = Vec::new();
    for path in &files {
        let name = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
        inputs.push((name, text));
    }
    let merged = merge_traces(&inputs);
    std::fs::write(out, serde_json::to_string(&merged)?).with_context(|| format!("cannot write {}", out.display()))?;
    Ok(files.len())
}

/// Sums a lockstep tick trace (`runtime::lockstep::TickTrace`, `demait mission --tick-trace`)
/// by the set of stage kinds each tick woke: for each set its ticks, wall time and share of the
/// traced wall time, heaviest first; and the master's own activation, wake-up and wait totals.
/// Lines that do not parse are counted, not fatal (a run killed mid-line leaves one).
pub fn summarize_tick_trace(path: &Path) -> Result<Value> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading the tick trace {}", path.display()))?;
    Ok(summarize_tick_lines(&text))
}

fn summarize_tick_lines(text: &str) -> Value {
    #[derive(Default)]
    struct Sums {
        ticks: u64,
        step_ns: u64,
        wait_ns: u64,
    }
    let mut by_set: BTreeMap<String, Sums> = BTreeMap::new();
    let (mut activate_ns, mut notify_ns, mut unparsed) = (0u64, 0u64, 0u64);
    for line in text.lines().filter(|l| !l.starts_with('#') && !l.trim().is_empty()) {
        let fields: Vec<&str> = line.split(' ').collect();
        let numbers: Option<Vec<u64>> = fields.iter().take(6).map(|f| f.parse().ok()).collect();
        let (Some(n), Some(woken)) = (numbers.filter(|n| n.len() == 6), fields.get(6)) else {
            unparsed += 1;
            continue;
        };
        let mut kinds: Vec<&str> = woken.split(',').filter(|w| *w != "-").filter_map(|w| w.split_once(':').map(|(_, k)| k)).collect();
        kinds.sort_unstable();
        kinds.dedup();
        let set = if kinds.is_empty() { "(none)".to_string() } else { kinds.join("+") };
        let sums = by_set.entry(set).or_default();
        sums.ticks += 1;
        sums.step_ns += n[2];
        sums.wait_ns += n[5];
        activate_ns += n[3];
        notify_ns += n[4];
    }
    let total_ns: u64 = by_set.values().map(|s| s.step_ns).sum();
    let mut rows: Vec<(String, Sums)> = by_set.into_iter().collect();
    rows.sort_by(|a, b| b.1.step_ns.cmp(&a.1.step_ns).then_with(|| a.0.cmp(&b.0)));
    let s = |ns: u64| ns as f64 * 1e-9;
    json!({
        "ticks": rows.iter().map(|(_, r)| r.ticks).sum::<u64>(),
        "wall_s": s(total_ns),
        "master_activate_s": s(activate_ns),
        "master_notify_s": s(notify_ns),
        "unparsed_lines": unparsed,
        "by_woken_stages": rows.iter().map(|(set, r)| json!({
            "stages": set,
            "ticks": r.ticks,
            "wall_s": s(r.step_ns),
            "share": if total_ns > 0 { r.step_ns as f64 / total_ns as f64 } else { 0.0 },
            "mean_ms": r.step_ns as f64 * 1e-6 / r.ticks.max(1) as f64,
            "wait_s": s(r.wait_ns),
        })).collect::<Vec<_>>(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use ipc_types::fixed_name;

    fn summary(name: &str, kind: u32, p50: u64, p99: u64, max: u64, count: u64) -> LatencySummary {
        LatencySummary { name: fixed_name(name), kind, clock: latency_clock::SIMULATED, count, p50_ns: p50, p99_ns: p99, max_ns: max }
    }

    #[test]
    fn team_rows_combine_robots() {
        let stages = vec![
            StageLatency { agent: 0, stage: "estimator", summaries: vec![summary("measurement", 1, 10, 20, 30, 5)] },
            StageLatency { agent: 1, stage: "estimator", summaries: vec![summary("measurement", 1, 40, 50, 60, 7)] },
            StageLatency { agent: 2, stage: "estimator", summaries: vec![summary("measurement", 1, 20, 90, 95, 1)] },
        ];
        let rows = team_rows(&stages);
        assert_eq!(rows.len(), 1);
        let r = &rows[0];
        assert_eq!((r.agents, r.count, r.p50_ns, r.p99_ns, r.max_ns), (3, 13, 20, 90, 95));
    }

    #[test]
    fn report_has_end_to_end_of_the_controller() {
        let mut stages = BTreeMap::new();
        stages.insert(
            (0, StageKind::Controller.code()),
            StageLatency {
                agent: 0,
                stage: "controller",
                summaries: vec![summary("trajectory", 1, 1, 2, 3, 4), summary(END_TO_END_HOP, latency_kind::STAGE, 5, 6, 7, 8)],
            },
        );
        let v = report_json(&stages);
        assert_eq!(v["end_to_end"][0]["p99_ns"], 6);
        assert_eq!(v["end_to_end"][0]["agent"], 0);
        assert_eq!(v["stages"][0]["hops"][0]["kind"], "input_hop");
        assert_eq!(v["stages"][0]["hops"][0]["clock"], "simulated");
        let table = report_table(&stages);
        assert!(table.contains("agent 0: p50 0.000 ms"), "{table}");
    }

    #[test]
    fn traces_merge_onto_one_axis() {
        // Process b started its trace 1000 µs of CLOCK_MONOTONIC after a.
        let a = r#"[
{"ph":"i","ts":0.5,"name":"event","args":{"monotonic_ns":"1000500"},"pid":1,"tid":0},
{"ph":"B","ts":10.0,"name":"step","pid":1,"tid":0},
{"ph":"E","ts":12.0,"name":"step","pid":1,"tid":0}
]"#;
        // b is cut short (killed): no closing bracket.
        let b = "[\n{\"ph\":\"i\",\"ts\":0.0,\"name\":\"event\",\"args\":{\"monotonic_ns\":2000000},\"pid\":1,\"tid\":0},\n{\"ph\":\"B\",\"ts\":5.0,\"name\":\"step\",\"pid\":1,\"tid\":0},\n";
        let merged = merge_traces(&[("a".into(), a.into()), ("b".into(), b.into())]);
        let events = merged.as_array().unwrap();
        assert_eq!(events.len(), 2 + 3 + 2);
        assert_eq!(events[0]["args"]["name"], "a");
        assert_eq!(events[2]["ts"], 10.0);
        let b_step = events.iter().find(|e| e["pid"] == 1 && e["ph"] == "B").unwrap();
        assert_eq!(b_step["ts"], 1005.0);
    }

    #[test]
    fn a_tick_trace_sums_by_the_set_of_stages_woken() {
        let text = "# seq sim_ns step_ns activate_ns notify_ns wait_ns woken\n\
            1 100 1000 10 20 900 0:estimator,1:estimator,0:controller\n\
            2 200 3000 10 20 2900 1:controller,0:estimator\n\
            3 300 500 10 20 400 -\n\
            4 400 2000 10 20 1900 0:controller\n\
            5 500 12 garbage\n";
        let v = summarize_tick_lines(text);
        assert_eq!(v["ticks"], 4);
        assert_eq!(v["unparsed_lines"], 1);
        let rows = v["by_woken_stages"].as_array().expect("rows");
        let names: Vec<&str> = rows.iter().filter_map(|r| r["stages"].as_str()).collect();
        assert_eq!(names, ["controller+estimator", "controller", "(none)"]);
        assert_eq!(rows[0]["ticks"], 2);
        assert!((rows[0]["wall_s"].as_f64().unwrap_or(0.0) - 4e-6).abs() < 1e-15);
        assert!((rows[0]["share"].as_f64().unwrap_or(0.0) - 4000.0 / 6500.0).abs() < 1e-12);
        assert!((v["master_activate_s"].as_f64().unwrap_or(0.0) - 40e-9).abs() < 1e-18);
    }
}
