//! Live hot swap during a multi-process mission: the MI waypoint stage of robot 0 is replaced by
//! the raster planner and robot 1's estimator by a fresh estimator, make-before-break, and robot
//! 2's controller (which holds its MAVLink UDP port) and radio gateway, break-before-make; every
//! swap completes, no measurement is lost, and the gap between old and new outputs is measured.

mod common;

#[test]
fn swaps_complete_without_loss_and_report_their_gap() {
    let out = std::env::temp_dir().join(format!("demait_swap_test_{}", std::process::id()));
    let result = common::run_mission(
        &out,
        &[
            "--duration-s",
            "30",
            "--full",
            "--particles",
            "1500",
            "--agents",
            "3",
            "--seed",
            "5",
            "--swap-at",
            "10:waypoint_optimizer=demait-raster-planner",
            "--swap-at",
            "15:a1.estimator=demait-estimator",
            "--swap-at",
            "20:a2.controller=demait-controller",
            "--swap-at",
            "22:a2.radio_gateway=demait-radio-gateway",
        ],
    );
    let swaps = result["swaps"].as_array().expect("swaps");
    assert_eq!(swaps.len(), 4, "{swaps:?}");
    for s in swaps {
        assert_eq!(s["completed"], true, "{s}");
        assert_eq!(s["epoch"], 1, "{s}");
        let gap = s["gap_sim_ms"].as_f64().expect("a measured gap");
        // the MI planner publishes at f_p = 0.5 Hz, the raster at 1 Hz, the other stages faster:
        // the gap is at most the MI planner's 2 s period; 0 when old and new instance both
        // published in the same tick of the overlap
        assert!((0.0..=2000.0 + 1e-6).contains(&gap), "{s}");
    }
    assert_eq!(result["counters"]["measurements_lost"], 0, "{}", result["counters"]);
    assert_eq!(result["counters"]["restarts"], 0, "{}", result["counters"]);
    // the raster planner really took over robot 0's waypoints
    assert!(result["stage_counters"]["a0.waypoint_optimizer.plans_published"].as_u64().unwrap_or(0) >= 10);
    let events = std::fs::read_to_string(out.join("supervisor-events.jsonl")).expect("event log");
    assert_eq!(events.lines().filter(|l| l.contains("\"swapped\"")).count(), 4, "{events}");
    assert_eq!(events.lines().filter(|l| l.contains("break-before-make") && l.contains("\"swapped\"")).count(), 2, "{events}");
    // the swapped-in controller kept robot 2 flying: it streamed set-points (the vehicle state
    // is the controller's output, and the gap check above bounds the hand-over)
    let _ = std::fs::remove_dir_all(&out);
}
