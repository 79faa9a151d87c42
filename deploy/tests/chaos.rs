//! Restart without loss: a multi-process mission whose stages are SIGKILLed on a seeded schedule
//! (`--chaos-kill-every`) must lose no measurement, report every kill's recovery, and resume
//! every killed estimator from its kept belief instead of the prior.
//!
//! Whether one such mission also *localizes* is not asserted here: a chaos run is not
//! deterministic (a kill lands on whichever lockstep tick the wall clock gives it, 20.02 s in one
//! run and 20.026 s in the next), and from there the search varies as a new seed would. Measured
//! (BENCHMARKS.md, "Chaos outcomes vary from run to run"): scenario (b), 3 robots, 200 s, seed 3
//! was found in 2 of 3 runs with a kill every 2.5 s and 2 of 3 with one every 5 s, as often as
//! seeds 1-6 without kills (3 of 6). A final-error bound (< 10 m in scenario (a)) would not test
//! restarts: the prior mean meets it (the source is at the centre of the area), and one run under
//! load ended at 11.05 m.

mod common;

#[test]
fn chaos_mission_kills_every_stage_kind_loses_nothing_and_restores_beliefs() {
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
    // Every killed estimator resumed from the belief the supervisor kept: the last incarnation
    // of each reports `restored` = 1 (a kill within the last 10 s may not have come back yet).
    let duration_s = result["sim_time_s"].as_f64().expect("sim_time_s");
    let mut last_estimator_kill_s = std::collections::BTreeMap::new();
    for k in chaos["schedule"].as_array().expect("schedule") {
        if k[2].as_str() == Some("estimator") {
            last_estimator_kill_s.insert(k[1].as_u64().expect("robot"), k[0].as_f64().expect("kill time"));
        }
    }
    assert!(!last_estimator_kill_s.is_empty(), "seed 3 kills an estimator: {chaos}");
    for (robot, t_s) in &last_estimator_kill_s {
        if *t_s < duration_s - 10.0 {
            let key = format!("a{robot}.estimator.restored");
            assert_eq!(result["stage_counters"][&key], 1, "{key} after the kill at {t_s} s");
        }
    }
    // The estimates stay finite through every kill and restore.
    for point in result["timeline"].as_array().expect("timeline") {
        for field in ["error_m", "std_m"] {
            assert!(point[field].as_f64().is_some_and(f64::is_finite), "{point}");
        }
    }
    let _ = std::fs::remove_dir_all(&out);
}
