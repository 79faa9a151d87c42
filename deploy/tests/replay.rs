//! `demait replay`: a stage replayed against a recording of a short in-process mission gives
//! back exactly the recorded outputs with the recorded config, and other outputs (said so in the
//! report) with another; a corrupt recording is a clear error, not a panic.

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

/// Records the short mission (scenario a, 3 robots, 500 particles, 60 s, every belief kept).
fn record(base: &Path) -> PathBuf {
    let file = base.join("flight.mcap");
    let file_arg = file.display().to_string();
    let args = [
        "--in-process",
        "--scenario",
        "a",
        "--agents",
        "3",
        "--seed",
        "5",
        "--duration-s",
        "60",
        "--full",
        "--particles",
        "500",
        "--quiet",
        "--record",
        &file_arg,
        "--record-belief-interval-s",
        "0",
    ];
    common::run_mission(&base.join("mission"), &args);
    file
}

/// Runs `demait replay ARGS --json`; the report, or the failure's exit status and stderr.
fn replay(args: &[&str]) -> Result<serde_json::Value, (Option<i32>, String)> {
    let output = Command::new(env!("CARGO_BIN_EXE_demait"))
        .arg("replay")
        .args(args)
        .arg("--json")
        .env("RUST_LOG", "warn")
        .output()
        .expect("run demait replay");
    let stderr = String::from_utf8_lossy(&output.stderr).into_owned();
    if !output.status.success() {
        return Err((output.status.code(), stderr));
    }
    Ok(serde_json::from_slice(&output.stdout).unwrap_or_else(|e| panic!("report is no JSON: {e}\n{stderr}")))
}

/// Every message of the topics starting with `prefix`: topic → (log time, body) in file order.
fn messages(file: &Path, topics: &[String]) -> BTreeMap<String, Vec<(u64, Vec<u8>)>> {
    let bytes = std::fs::read(file).unwrap_or_else(|e| panic!("{}: {e}", file.display()));
    let mut out: BTreeMap<String, Vec<(u64, Vec<u8>)>> = BTreeMap::new();
    for message in mcap::MessageStream::new(&bytes).expect("mcap") {
        let message = message.expect("message");
        if topics.contains(&message.channel.topic) {
            out.entry(message.channel.topic.clone()).or_default().push((message.log_time, message.data.into_owned()));
        }
    }
    out
}

fn output_topics(report: &serde_json::Value) -> Vec<String> {
    report["outputs"].as_array().expect("outputs").iter().map(|o| o["topic"].as_str().expect("topic").to_string()).collect()
}

/// The report says identical, and the two files agree message by message on every output.
fn assert_identical(report: &serde_json::Value, recording: &Path, stage: &str, expected_outputs: &[&str]) {
    assert_eq!(report["identical"], true, "{stage}: {report:#}");
    let topics = output_topics(report);
    let want: Vec<String> = expected_outputs.iter().map(|t| format!("/demait/0/{t}")).collect();
    assert_eq!(topics, want, "{stage}");
    let recorded = messages(recording, &topics);
    let replayed = messages(Path::new(report["output"].as_str().expect("output")), &topics);
    for (topic, output) in topics.iter().zip(report["outputs"].as_array().expect("outputs")) {
        let (a, b) = (&recorded[topic], &replayed[topic]);
        assert!(!a.is_empty(), "{stage}: nothing recorded on {topic}");
        assert_eq!(a.len(), b.len(), "{stage}: {topic}");
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            assert_eq!(x.0, y.0, "{stage}: {topic} message {i}: send time");
            assert!(
                x.1 == y.1,
                "{stage}: {topic} message {i} differs:\n{}\n{}",
                String::from_utf8_lossy(&x.1),
                String::from_utf8_lossy(&y.1)
            );
        }
        assert_eq!(output["recorded"], a.len() as u64);
        assert_eq!(output["replayed"], b.len() as u64);
        assert!(output["first_difference"].is_null());
    }
}

#[test]
fn a_replayed_stage_gives_back_its_recorded_outputs_and_a_changed_config_other_ones() {
    let base = common::scratch("replay", "stages");
    let file = record(&base);
    let file_arg = file.display().to_string();
    let out = |name: &str| base.join(name).display().to_string();

    // the estimator with the recorded config and seed: every output message equal
    let (estimator_out, optimizer_out) = (out("estimator.mcap"), out("optimizer.mcap"));
    let report = replay(&[&file_arg, "--agent", "0", "--stage", "estimator", "--out", &estimator_out]).expect("replay the estimator");
    assert_identical(&report, &file, "estimator", &["belief", "clustered_belief", "estimate", "mle_out"]);
    assert!(report["inputs_fed"].as_u64().expect("inputs_fed") > 100, "{report:#}");
    assert_eq!(report["simulated_s"], 60.0);
    let found = &report["found"];
    assert_eq!(found["recorded_found_s"], found["replayed_found_s"], "{found:#}");
    assert!(found["truth_m"].as_array().is_some_and(|t| t.len() == 3), "{found:#}");

    // the waypoint optimizer likewise
    let report =
        replay(&[&file_arg, "--agent", "0", "--stage", "waypoint_optimizer", "--out", &optimizer_out]).expect("replay the optimizer");
    assert_identical(&report, &file, "waypoint_optimizer", &["waypoints"]);
    assert!(report["found"].is_null());

    // another particle count: the estimates differ, and the report says where
    let config = base.join("estimator-600.toml");
    let recorded_config = Command::new(env!("CARGO_BIN_EXE_demait"))
        .args(["replay", &file_arg, "--agent", "0", "--stage", "estimator", "--print-config"])
        .output()
        .expect("print the recorded config");
    assert!(recorded_config.status.success(), "{}", String::from_utf8_lossy(&recorded_config.stderr));
    let text = String::from_utf8(recorded_config.stdout).expect("TOML text");
    assert!(text.contains("particle_count = 500"), "{text}");
    std::fs::write(&config, text.replace("particle_count = 500", "particle_count = 600")).expect("write config");
    let config_arg = config.display().to_string();
    let report = replay(&[&file_arg, "--agent", "0", "--stage", "estimator", "--config", &config_arg, "--out", &estimator_out])
        .expect("replay with 600 particles");
    assert_eq!(report["identical"], false, "{report:#}");
    let estimate =
        report["outputs"].as_array().expect("outputs").iter().find(|o| o["topic"] == "/demait/0/estimate").expect("estimate").clone();
    assert_eq!(estimate["identical"], false, "{estimate:#}");
    assert!(estimate["first_difference"]["index"].is_u64(), "{estimate:#}");
    assert!(estimate["first_difference"]["replayed_time_s"].is_f64(), "{estimate:#}");
    let particles = std::fs::read(Path::new(&estimator_out)).expect("replayed file");
    assert!(particles.len() > 1000);

    // another seed: differs too
    let report =
        replay(&[&file_arg, "--agent", "0", "--stage", "estimator", "--seed", "6", "--out", &estimator_out]).expect("replay with seed 6");
    assert_eq!(report["identical"], false, "{report:#}");
    assert_eq!(report["seed"], 6);

    // the optimizer with fewer evaluations per solve: other waypoints
    let recorded_config = Command::new(env!("CARGO_BIN_EXE_demait"))
        .args(["replay", &file_arg, "--agent", "0", "--stage", "waypoint_optimizer", "--print-config"])
        .output()
        .expect("print the recorded config");
    let text = String::from_utf8(recorded_config.stdout).expect("TOML text");
    assert!(text.contains("max_evaluations = 30"), "{text}");
    let config = base.join("optimizer-5.toml");
    std::fs::write(&config, text.replace("max_evaluations = 30", "max_evaluations = 5")).expect("write config");
    let config_arg = config.display().to_string();
    let report = replay(&[&file_arg, "--agent", "0", "--stage", "waypoint_optimizer", "--config", &config_arg, "--out", &optimizer_out])
        .expect("replay with 5 evaluations");
    assert_eq!(report["identical"], false, "{report:#}");
    assert_eq!(report["outputs"][0]["identical"], false, "{report:#}");

    // a config with an unknown key: the config exit code, naming the key
    let bad = base.join("bad.toml");
    std::fs::write(&bad, "no_such_key = 1\n").expect("write bad config");
    let bad_arg = bad.display().to_string();
    let (code, stderr) = replay(&[&file_arg, "--agent", "0", "--stage", "estimator", "--config", &bad_arg, "--out", &estimator_out])
        .expect_err("bad config");
    assert_eq!(code, Some(2), "{stderr}");
    assert!(stderr.contains("no_such_key"), "{stderr}");

    // a robot the mission did not have, and a cut-short recording: clear errors
    let (code, stderr) = replay(&[&file_arg, "--agent", "7", "--stage", "estimator", "--out", &estimator_out]).expect_err("no robot 7");
    assert_eq!(code, Some(1), "{stderr}");
    assert!(stderr.contains("no config of robot 7's estimator"), "{stderr}");
    let bytes = std::fs::read(&file).expect("recording");
    let (code, stderr) = replay(&[&file_arg, "--agent", "0", "--stage", "estimator", "--out", &file_arg]).expect_err("out = in");
    assert_eq!(code, Some(1), "{stderr}");
    assert!(stderr.contains("is the recording itself"), "{stderr}");
    assert!(std::fs::read(&file).expect("recording") == bytes, "the recording was changed");
    let cut = base.join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).expect("write cut");
    let cut_arg = cut.display().to_string();
    let (code, stderr) = replay(&[&cut_arg, "--agent", "0", "--stage", "estimator", "--out", &estimator_out]).expect_err("cut short");
    assert_eq!(code, Some(1), "{stderr}");
    assert!(stderr.contains("not a readable MCAP file"), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    let _ = std::fs::remove_dir_all(&base);
}
