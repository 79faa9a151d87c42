//! `demait study` end to end on a tiny study (cells rate-a and rate-c2, planners mi and raster,
//! 2 trials, 20 s, 200 particles): every cell's folder, study.json, study.md and the figures are written,
//! and two shards merged with `demait study merge` give the unsharded study.json byte for byte.

mod common;

use common::read;
use std::path::Path;
use std::process::Command;

/// The tiny study every run here makes (output folder and shard given apart).
const TINY: [&str; 11] =
    ["study", "--cells", "rate-a,rate-c2", "--trials", "2", "--planner", "mi,raster", "--duration-s", "20", "--particles", "200"];

/// Runs `demait ARGS --out OUT` and asserts it succeeded.
fn demait(args: &[&str], out: &Path) {
    let output =
        Command::new(env!("CARGO_BIN_EXE_demait")).args(args).arg("--out").arg(out).env("RUST_LOG", "warn").output().expect("run demait");
    assert!(
        output.status.success(),
        "demait {args:?} failed: {}\n{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
}

/// An SVG document that was written to its end, holding `expected` text.
fn assert_svg(path: &Path, expected: &str) {
    let text = read(path);
    assert!(text.trim_start().starts_with("<svg") && text.trim_end().ends_with("</svg>"), "{} is not a whole SVG", path.display());
    assert!(text.contains(expected), "{} lacks {expected:?}", path.display());
}

#[test]
fn tiny_study_writes_every_output_and_its_shards_merge_to_it() {
    let base = common::scratch("study", "tiny");
    let whole = base.join("whole");
    demait(&TINY, &whole);
    for cell in ["rate-a", "rate-c2"] {
        let dir = whole.join(cell);
        let summary: serde_json::Value = serde_json::from_str(&read(&dir.join("summary.json"))).expect("summary is JSON");
        assert_eq!(summary["campaign"]["planners"], serde_json::json!(["mi", "raster"]), "{cell}");
        assert_eq!(summary["planners"]["raster"]["trials"], 2, "{cell}");
        let _: serde_json::Value = serde_json::from_str(&read(&dir.join("timing.json"))).expect("timing is JSON");
        assert_svg(&dir.join("success.svg"), "time (s)");
        assert_svg(&dir.join("box.svg"), "time to success (s)");
    }
    assert!(!whole.join("rate-b").exists(), "only the chosen cells run");
    let c2: serde_json::Value = serde_json::from_str(&read(&whole.join("rate-c2").join("summary.json"))).expect("summary is JSON");
    assert_eq!(c2["campaign"]["agents"], 2);
    assert_eq!(c2["campaign"]["particles"], 200);
    assert!(c2["campaign"]["commit"].as_str().is_some_and(|c| !c.is_empty()), "the header names its commit");

    let study_json = read(&whole.join("study.json"));
    let study: serde_json::Value = serde_json::from_str(&study_json).expect("study.json is JSON");
    let rows = study["rows"].as_array().expect("rows");
    assert_eq!(rows.len(), 4, "2 cells × 2 planners");
    let row = rows.iter().find(|r| r["cell"] == "rate-c2" && r["planner"] == "mi").expect("rate-c2 mi row");
    for field in ["trials", "found", "success_rate_at_s", "holding_rate_at_s", "median_time_to_success_s", "time_to_80_percent_s"] {
        assert!(row.get(field).is_some(), "row lacks {field}: {row}");
    }
    assert_eq!((row["agents"].as_u64(), row["area_side_m"].as_f64(), row["plume"].as_str()), (Some(2), Some(100.0), Some("rate")));
    assert!(row.get("results").is_none() && row.get("success_curve").is_none(), "per-trial data stays in the cell");
    assert_svg(&whole.join("team-size.svg"), "team size (robots)");
    assert_svg(&whole.join("area.svg"), "side of the square search area (m)");
    let table = read(&whole.join("study.md"));
    assert!(table.lines().any(|l| l.starts_with("| rate-c2 | 2 | 100 × 100 |")), "study.md has a row per cell:\n{table}");
    assert!(table.contains("mi · raster"), "study.md names the planners' order:\n{table}");

    let (s0, s1, merged) = (base.join("s0"), base.join("s1"), base.join("merged"));
    demait(&[&TINY[..], &["--shard", "0/2", "--jobs", "1"]].concat(), &s0);
    demait(&[&TINY[..], &["--shard", "1/2", "--jobs", "1"]].concat(), &s1);
    assert!(!s0.join("study.json").exists() && !s0.join("rate-a").join("summary.json").exists(), "a shard is not a study");
    assert!(s1.join("rate-c2").join("trials-1-of-2.json").exists());
    demait(&["study", "merge", s0.to_str().expect("a UTF-8 path"), s1.to_str().expect("a UTF-8 path")], &merged);
    assert_eq!(read(&merged.join("study.json")), study_json, "2 shards merged differ from the unsharded study");
    assert_eq!(read(&merged.join("study.md")), table, "the merged table differs from the unsharded one");
    for cell in ["rate-a", "rate-c2"] {
        assert_eq!(read(&merged.join(cell).join("summary.json")), read(&whole.join(cell).join("summary.json")), "{cell}");
    }
    assert_svg(&merged.join("team-size.svg"), "team size (robots)");
    let _ = std::fs::remove_dir_all(&base);
}

#[test]
fn bad_cells_and_zero_trials_are_refused_before_anything_runs() {
    let out = common::scratch("study", "bad");
    for (args, expected) in
        [(vec!["study", "--cells", "rate-a,rate-f"], "filament-d150"), (vec!["study", "--cells", "rate-a", "--trials", "0"], "--trials 0")]
    {
        let output = Command::new(env!("CARGO_BIN_EXE_demait")).args(&args).arg("--out").arg(&out).output().expect("run demait");
        assert!(!output.status.success(), "{args:?} ran");
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(stderr.contains(expected), "{args:?}: {stderr}");
        assert!(!out.exists(), "{args:?} wrote {}", out.display());
    }
}
