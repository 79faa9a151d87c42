//! Restart without loss: a multi-process mission whose stages are SIGKILLed on a seeded schedule
//! (`--chaos-kill-every`) must still localize the leak, lose no measurement and report every
//! kill's recovery.

mod common;

#[test]
fn chaos_mission_kills_every_stage_kind_localizes_and_loses_nothing() {
    let out = std::env::temp_dir().join(format!("demait_chaos_test_{}", std::process::id()));
    let result = common::run_mission(
        &out,
        &["--duration-s", "150", "--particles", "2000", "--agents", "3", "--seed", "3", "--chaos-kill-every", "2.5"],
    );
    let chaos = &result["chaos"];
    let kills = chaos["kills"].as_u64().expect("chaos.kills");
    assert!(kills >= 6, "{chaos}");
    let kinds: std::collections::BTreeSet<&str> =
        chaos["schedule"].as_array().expect("schedule").iter().filter_map(|k| k[2].as_str()).collect();
    assert_eq!(kinds.len(), 6, "every stage kind killed at least once: {kinds:?}");
    // Every kill but possibly the last few (killed right before the stop) came back.
    assert!(chaos["recovered"].as_u64().unwrap() + 2 >= kills, "{chaos}");
    let counters = &result["counters"];
    assert!(counters["restarts"].as_u64().unwrap() + 2 >= kills, "{counters}");
    assert_eq!(counters["measurements_lost"], 0, "{counters}");
    // Still localizes: the team's error ends within 10 m of the leak in a 50 x 50 m area (this
    // seed ends at 3.4 m; whether eq 34-35 also held for the 30 s confirmation window within
    // 150 s depends on the seed: the 100-kill mission of BENCHMARKS.md is found at 47 s).
    let error = result["final_error_m"].as_f64().expect("final error");
    assert!(error < 10.0, "the team must still localize the leak: final error {error} m");
    let _ = std::fs::remove_dir_all(&out);
}
