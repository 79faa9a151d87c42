//! `demait campaign` end to end, on small campaigns (2 robots, 300 particles, 40 s trials):
//! one seed gives the same summary.json byte for byte (with 2 trials at once, and as two merged
//! one-trial shards), and a campaign of every planner runs.

mod common;

use common::read;
use std::path::{Path, PathBuf};
use std::process::Command;

fn demait() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_demait"))
}

/// The small campaign every test runs (a, 2 robots, 300 particles, 40 s; trials given apart).
const SMALL: [&str; 10] = ["--scenario", "a", "--agents", "2", "--particles", "300", "--duration-s", "40", "--seed", "11"];

fn campaign(out: &Path, extra: &[&str]) {
    let output = Command::new(demait())
        .arg("campaign")
        .args(SMALL)
        .arg("--out")
        .arg(out)
        .args(extra)
        .env("RUST_LOG", "warn")
        .output()
        .expect("run demait campaign");
    assert!(
        output.status.success(),
        "campaign {extra:?} failed: {}\n{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
}

#[test]
fn same_seed_same_summary_and_shards_merge_to_it() {
    // one seed run twice: unsharded with 2 trials at once, and as 2 shards of 1 trial merged:
    // the summaries must be equal byte for byte, which is both "same seed, same summary"
    // (whatever runs concurrently) and "shards merge to the whole"
    let base = common::scratch("campaign", "determinism");
    let whole = base.join("whole");
    campaign(&whole, &["--trials", "2", "--jobs", "2"]);
    let summary = read(&whole.join("summary.json"));
    for f in ["timing.json", "success.svg", "box.svg", "trials-0-of-1.json"] {
        assert!(whole.join(f).exists(), "{f} not written");
    }

    let value: serde_json::Value = serde_json::from_str(&summary).expect("summary is JSON");
    let mi = &value["planners"]["mi"];
    assert_eq!(mi["trials"], 2);
    let results = mi["results"].as_array().expect("results");
    assert_eq!(results.iter().map(|r| r["index"].as_u64().unwrap()).collect::<Vec<_>>(), vec![0, 1]);
    assert_ne!(results[0]["digest"], results[1]["digest"], "every trial has its own seed, so its own estimates");
    assert_ne!(results[0]["seed"], results[1]["seed"]);
    assert!(results.iter().all(|r| (r["sim_time_s"].as_f64().unwrap() - 40.0).abs() < 0.2), "every trial runs the full duration");
    assert_eq!(mi["success_curve"].as_array().unwrap().len(), 5); // 0, 10, … 40 s
    assert!(mi["success_rate_at_s"]["300"].is_null(), "past the 40 s duration");
    assert!(!summary.contains("wall"), "wall times belong in timing.json");

    let (s0, s1, merged) = (base.join("s0"), base.join("s1"), base.join("merged"));
    campaign(&s0, &["--trials", "2", "--jobs", "1", "--shard", "0/2"]);
    campaign(&s1, &["--trials", "2", "--jobs", "1", "--shard", "1/2"]);
    assert!(!s0.join("summary.json").exists(), "a shard alone is not a summary");
    let output = Command::new(demait()).args(["campaign", "merge"]).arg(&s0).arg(&s1).arg("--out").arg(&merged).output().expect("merge");
    assert!(output.status.success(), "merge failed: {}", String::from_utf8_lossy(&output.stderr));
    assert_eq!(read(&merged.join("summary.json")), summary, "2 shards merged differ from the unsharded campaign");

    // a missing shard is an error, not a smaller summary
    let output = Command::new(demait()).args(["campaign", "merge"]).arg(&s0).arg("--out").arg(base.join("bad")).output().expect("merge");
    assert!(!output.status.success());
    assert!(String::from_utf8_lossy(&output.stderr).contains("missing"));
    // ... unless asked for an interim look: then the summary counts what is there
    let output = Command::new(demait())
        .args(["campaign", "merge", "--partial"])
        .arg(&s0)
        .arg("--out")
        .arg(base.join("part"))
        .output()
        .expect("merge");
    assert!(output.status.success(), "partial merge failed: {}", String::from_utf8_lossy(&output.stderr));
    let part: serde_json::Value = serde_json::from_str(&read(&base.join("part").join("summary.json"))).expect("summary is JSON");
    let whole: serde_json::Value = serde_json::from_str(&summary).expect("summary is JSON");
    assert_eq!(part["planners"]["mi"]["trials"], 1);
    assert_eq!(part["planners"]["mi"]["results"][0], whole["planners"]["mi"]["results"][0]);
    let _ = std::fs::remove_dir_all(&base);
}

#[test]
fn every_planner_runs() {
    let out = common::scratch("campaign", "all");
    campaign(&out, &["--planner", "all", "--trials", "1"]);
    let value: serde_json::Value = serde_json::from_str(&read(&out.join("summary.json"))).expect("summary is JSON");
    for p in ["mi", "raster", "clustering"] {
        assert_eq!(value["planners"][p]["trials"], 1, "{p}");
        assert_eq!(value["planners"][p]["results"][0]["planner"], p);
    }
    // the same trial index is the same draw for every planner
    let seed = &value["planners"]["mi"]["results"][0]["seed"];
    assert_eq!(&value["planners"]["raster"]["results"][0]["seed"], seed);
    // and the planners really differ (no planner silently runs another's stage)
    let digests: std::collections::BTreeSet<&str> =
        ["mi", "raster", "clustering"].iter().map(|p| value["planners"][p]["results"][0]["digest"].as_str().unwrap()).collect();
    assert_eq!(digests.len(), 3, "{digests:?}");
    let _ = std::fs::remove_dir_all(&out);
}
