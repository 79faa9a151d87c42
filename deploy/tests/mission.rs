//! End-to-end: a short simulated mission through the real process pipeline (every stage its own
//! process, iceoryx2 between them, MAVLink over UDP to the emulated autopilots, radio frames
//! through the simulated channel), and the same mission in-process: the digests of every
//! robot's estimate series must be equal, run to run and host to host.

use std::path::Path;

mod common;

fn run_mission(out: &Path, extra: &[&str]) -> serde_json::Value {
    let mut args = vec!["--duration-s", "40", "--full", "--particles", "1500", "--agents", "3", "--seed", "5"];
    args.extend_from_slice(extra);
    let result = common::run_mission(out, &args);
    assert!(out.join("map.svg").exists() && out.join("error.svg").exists());
    result
}

#[test]
fn mission_multi_process_and_in_process_agree() {
    let base = std::env::temp_dir().join(format!("demait_mission_test_{}", std::process::id()));
    let first = run_mission(&base.join("p1"), &[]);
    // two threads per stage and a tick trace must change nothing but the wall time
    let second = run_mission(&base.join("p2"), &["--stage-threads", "2", "--tick-trace"]);
    // dumping the clustered beliefs only reads them
    let in_process = run_mission(&base.join("ip"), &["--in-process", "--dump-clusters-every-s", "10"]);
    assert_eq!(first["host"], "processes");
    assert_eq!(in_process["host"], "in-process");
    assert_eq!(first["digest"], second["digest"], "two multi-process runs differ");
    assert_eq!(first["digest"], in_process["digest"], "multi-process and in-process differ");
    let counters = &first["counters"];
    assert!(counters["measurements_published"].as_u64().unwrap() > 100, "{counters}");
    assert_eq!(counters["measurements_lost"], 0, "{counters}");
    assert_eq!(counters["frames_rejected"], 0, "{counters}");
    assert!(first["timeline"].as_array().unwrap().len() >= 3);
    let ticks: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(base.join("p2/tick-summary.json")).unwrap()).unwrap();
    assert_eq!(ticks["unparsed_lines"], 0, "{ticks}");
    assert!(ticks["ticks"].as_u64().unwrap() > 400, "{ticks}");
    let sets = ticks["by_woken_stages"].as_array().unwrap();
    let share: f64 = sets.iter().map(|s| s["share"].as_f64().unwrap()).sum();
    assert!((share - 1.0).abs() < 1e-9, "{ticks}");
    assert!(sets.iter().any(|s| s["stages"].as_str().unwrap().contains("estimator")), "{ticks}");
    assert!((first["sim_time_s"].as_f64().unwrap() - 40.0).abs() < 0.5);
    for agent in 0..3 {
        for t in [10, 20, 30] {
            let path = base.join(format!("ip/clusters/a{agent}-{t}s.json"));
            let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            let belief: waypoint_optimizer::mutual_information::ClusterBelief = serde_json::from_str(&text).unwrap();
            assert_eq!(belief.len(), 100, "{}", path.display());
            assert!((belief.weights.iter().sum::<f64>() - 1.0).abs() < 1e-9);
        }
    }
    // kernel accounting: one entry per process (sim + 6 stages × 3 robots + the mission itself),
    // each with its own peak memory, not the forked parent's (see Supervisor::sample_memory)
    let processes = first["processes"].as_array().unwrap();
    assert_eq!(processes.len(), 1 + 6 * 3 + 1, "{processes:?}");
    for p in processes {
        let rss_mb = p["peak_rss_mb"].as_f64().unwrap();
        assert!(rss_mb > 1.0 && rss_mb < 2000.0, "{p}");
    }
    let estimator = processes.iter().find(|p| p["name"] == "a0_estimator").unwrap();
    let ingest = processes.iter().find(|p| p["name"] == "a0_sensor_ingest").unwrap();
    assert!(estimator["user_cpu_s"].as_f64().unwrap() > ingest["user_cpu_s"].as_f64().unwrap(), "{estimator} {ingest}");
    assert!(estimator["peak_rss_mb"].as_f64().unwrap() < processes.last().unwrap()["peak_rss_mb"].as_f64().unwrap());
    let _ = std::fs::remove_dir_all(&base);
}

/// A mission that stops early once the leak is found: the multi-process host sees the simulation
/// asynchronously and stops it a little late, yet both hosts cut their results at the same judged
/// whole second, so they report the same end, time to success and digest.
#[test]
fn early_stop_is_judged_alike_by_both_hosts() {
    let base = std::env::temp_dir().join(format!("demait_early_stop_test_{}", std::process::id()));
    // seed 2 is found at 62 s with these arguments (in-process, the stages' defaults: f_p 0.5 Hz,
    // 0.5 s estimator batches)
    let args = ["--duration-s", "150", "--particles", "2000", "--seed", "2", "--confirm-s", "5"];
    let processes = common::run_mission(&base.join("p"), &args);
    let in_process = common::run_mission(&base.join("ip"), &[&args[..], &["--in-process"]].concat());
    assert_eq!(processes["success"], true, "{processes}");
    let end_s = processes["sim_time_s"].as_f64().unwrap();
    assert!(end_s < 150.0 && end_s.fract() == 0.0, "stopped at a whole second before the end: {end_s}");
    for key in ["digest", "sim_time_s", "time_to_success_s", "final_error_m", "final_std_m", "timeline"] {
        assert_eq!(processes[key], in_process[key], "{key}");
    }
    let _ = std::fs::remove_dir_all(&base);
}
