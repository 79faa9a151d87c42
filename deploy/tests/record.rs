//! What a person reads and what a tool replays of a mission: the pictures (`map.svg`,
//! `error.svg`) carry their title, axes and legend as text and render, and `--record` writes an
//! MCAP file the official reader (Python `mcap`) reads back channel by channel, in time order,
//! with the mission's own counts, without changing the mission (the same digest).

mod common;

use std::path::Path;
use std::process::Command;

/// The short in-process mission both tests run (scenario a, 3 robots, 1,500 particles, 40 s).
const SHORT: [&str; 12] =
    ["--in-process", "--duration-s", "40", "--full", "--particles", "1500", "--agents", "3", "--seed", "5", "--quiet", "--scenario"];

fn short_mission(out: &Path, extra: &[&str]) -> serde_json::Value {
    let mut args = SHORT.to_vec();
    args.push("a");
    args.extend_from_slice(extra);
    common::run_mission(out, &args)
}

/// `rsvg-convert` renders `svg` to a PNG beside it; `None` (with a message) when it is absent.
fn render_png(svg: &Path) -> Option<std::path::PathBuf> {
    let png = svg.with_extension("png");
    match Command::new("rsvg-convert").arg("--format").arg("png").arg("--output").arg(&png).arg(svg).output() {
        Ok(output) => {
            assert!(output.status.success(), "rsvg-convert {}: {}", svg.display(), String::from_utf8_lossy(&output.stderr));
            Some(png)
        }
        Err(e) => {
            eprintln!("SKIPPED rendering {}: rsvg-convert is not installed ({e}; apt-get install librsvg2-bin)", svg.display());
            None
        }
    }
}

/// Every `<text>` element's content in an SVG, with plotters' escapes undone.
fn svg_texts(svg: &str) -> Vec<String> {
    svg.split("<text")
        .skip(1)
        .filter_map(|rest| Some(rest[rest.find('>')? + 1..rest.find("</text>")?].to_string()))
        .map(|t| t.replace("&lt;", "<").replace("&gt;", ">").replace("&quot;", "\"").replace("&amp;", "&"))
        .collect()
}

fn assert_has_text(texts: &[String], wanted: &str, file: &str) {
    assert!(texts.iter().any(|t| t.contains(wanted)), "{file} has no <text> with {wanted:?}; texts: {texts:?}");
}

#[test]
fn pictures_have_title_axes_and_legend_and_render() {
    let out = common::scratch("record", "pictures");
    let result = short_mission(&out, &[]);
    let outcome = if result["success"] == true { "found at" } else { "not found" };
    let map = common::read(&out.join("map.svg"));
    let texts = svg_texts(&map);
    for wanted in [
        "Map",
        "scenario a",
        "seed 5",
        "planner mi",
        outcome,
        "x, east (m)",
        "y, north (m)",
        "plume footprint",
        "robot 0: track",
        "robot 2: track",
        "true source",
        "team final estimate",
        "1σ ellipse",
    ] {
        assert_has_text(&texts, wanted, "map.svg");
    }
    let error = common::read(&out.join("error.svg"));
    let texts = svg_texts(&error);
    for wanted in [
        "Error and σ",
        "scenario a",
        "seed 5",
        "simulated time (s)",
        "distance (m)",
        "team error",
        "team σ",
        "bounds: error < 5 m",
        "robot 1: error",
    ] {
        assert_has_text(&texts, wanted, "error.svg");
    }
    if result["success"] == true {
        assert_has_text(&texts, "found: both bounds held", "error.svg");
    }
    // small files: the track is simplified, the plume footprint drawn in runs of one shade
    for (name, text) in [("map.svg", &map), ("error.svg", &error)] {
        assert!(text.len() < 400_000, "{name} is {} bytes", text.len());
    }
    for svg in ["map.svg", "error.svg"] {
        let text = common::read(&out.join(svg));
        let size = |name: &str| -> u32 {
            let at = text.find(&format!(" {name}=\"")).unwrap_or_else(|| panic!("{svg} has no {name}")) + name.len() + 3;
            text[at..].split('"').next().and_then(|v| v.parse().ok()).unwrap_or_else(|| panic!("{svg}: {name}"))
        };
        let (width, height) = (size("width"), size("height"));
        let Some(png) = render_png(&out.join(svg)) else { continue };
        let bytes = std::fs::read(&png).expect("png written");
        assert!(bytes.starts_with(b"\x89PNG\r\n\x1a\n"), "{} is no PNG", png.display());
        // against a blank white page of the same size, which compresses to almost nothing
        let blank = out.join(format!("blank-{svg}"));
        let page = format!(
            r#"<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}"><rect width="{width}" height="{height}" fill="white"/></svg>"#
        );
        std::fs::write(&blank, page).expect("write blank page");
        let Some(blank_png) = render_png(&blank) else { continue };
        let blank_bytes = std::fs::metadata(&blank_png).expect("blank png").len();
        assert!(
            bytes.len() as u64 > 4 * blank_bytes,
            "{} is {} bytes, a blank page {blank_bytes}: rendered nearly empty",
            png.display(),
            bytes.len()
        );
    }
    let _ = std::fs::remove_dir_all(&out);
}

/// Whether `python3` can import `mcap`, installing it with pip when it is missing.
fn python_mcap() -> bool {
    let import = || Command::new("python3").args(["-c", "import mcap.reader"]).output().is_ok_and(|o| o.status.success());
    if import() {
        return true;
    }
    let _ = Command::new("python3").args(["-m", "pip", "install", "--quiet", "mcap"]).output();
    import()
}

#[test]
fn recording_changes_nothing_and_reads_back_with_the_official_reader() {
    let base = common::scratch("record", "mcap");
    let plain = short_mission(&base.join("plain"), &[]);
    let file = base.join("flight.mcap");
    let file_arg = file.display().to_string();
    // every belief kept, so the belief channel's count is the estimator's own
    let recorded = short_mission(&base.join("recorded"), &["--record", &file_arg, "--record-belief-interval-s", "0"]);
    assert_eq!(plain["digest"], recorded["digest"], "recording changed the mission");
    assert_eq!(plain["counters"], recorded["counters"]);
    assert!(plain["recording"].is_null());
    let report = &recorded["recording"];
    let channels = report["channels"].as_object().expect("recording.channels");
    let count = |topic: &str| channels.get(topic).and_then(|v| v.as_u64()).unwrap_or(0);
    for robot in 0..3 {
        for topic in [
            "raw_sensor",
            "measurement",
            "team_measurement",
            "vehicle_state",
            "neighbor_state",
            "belief",
            "clustered_belief",
            "estimate",
            "mle_out",
            "mle_in",
            "waypoints",
            "trajectory",
            "setpoint",
            "health",
        ] {
            assert!(count(&format!("/demait/{robot}/{topic}")) > 0, "no /demait/{robot}/{topic} in {channels:?}");
        }
    }
    assert!(count("/demait/sim/ground_truth") > 0, "{channels:?}");
    assert_eq!(report["beliefs_skipped"], 0);
    // the mission's own counts: the distinct measurements its robots published (no restarts
    // in-process, so every publish), and each estimator's estimates and beliefs
    let measurements: u64 = (0..3).map(|r| count(&format!("/demait/{r}/measurement"))).sum();
    assert_eq!(measurements, recorded["counters"]["measurements_published"].as_u64().expect("measurements_published"));
    let stage_counters = &recorded["stage_counters"];
    for robot in 0..3 {
        let updates = stage_counters[format!("a{robot}.estimator.updates")].as_u64().expect("estimator updates counter");
        assert_eq!(count(&format!("/demait/{robot}/estimate")), updates, "robot {robot}: an estimate per update");
    }

    if !python_mcap() {
        eprintln!("SKIPPED reading {} with the official reader: python3 cannot import or pip-install `mcap`", file.display());
        let _ = std::fs::remove_dir_all(&base);
        return;
    }
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/read_mcap.py");
    let output = Command::new("python3").arg(&script).arg(&file).output().expect("run python3");
    assert!(output.status.success(), "read_mcap.py: {}", String::from_utf8_lossy(&output.stderr));
    let read: serde_json::Value = serde_json::from_slice(&output.stdout).expect("read_mcap.py prints JSON");
    assert_eq!(read["in_log_time_order"], true, "messages out of time order");
    assert_eq!(read["bodies_ok"], true, "a body is not JSON with header.sent_ns = log time: {}", read["first_bad_body"]);
    assert_eq!(read["compressions"], serde_json::json!(["zstd"]));
    let read_channels = read["channels"].as_object().expect("channels");
    assert_eq!(read_channels.len(), channels.len(), "channels: read {:?}, written {channels:?}", read_channels.keys());
    for (topic, written) in channels {
        let channel = &read_channels[topic];
        assert_eq!(channel["messages"], *written, "{topic}: messages read against written");
        assert_eq!(read["statistics"]["channel_message_counts"][topic], *written, "{topic}: summary statistics");
        assert_eq!(channel["message_encoding"], "json", "{topic}");
        assert_eq!(channel["schema_encoding"], "jsonschema", "{topic}");
        assert_eq!(channel["schema_is_json"], true, "{topic}");
        let schema = channel["schema_name"].as_str().expect("schema name");
        assert!(schema.starts_with("demait."), "{topic}: schema {schema}");
    }
    assert_eq!(read["statistics"]["message_count"], report["messages"]);
    // what `demait replay` reads besides the messages, as the official reader sees it
    let mission = &read["metadata"]["demait.mission"];
    assert_eq!(mission["seed"], "5", "{mission:#}");
    assert_eq!(mission["agents"], "3", "{mission:#}");
    assert_eq!(mission["planner"], "mi", "{mission:#}");
    assert!(mission["read_services"].as_str().is_some_and(|s| s.lines().any(|l| l == "demait/0/clustered_belief")), "{mission:#}");
    let attachments = read["attachments"].as_array().expect("attachments");
    let attached = |name: &str| attachments.iter().find(|a| a["name"] == name).and_then(|a| a["bytes"].as_u64()).unwrap_or(0);
    for robot in 0..3 {
        assert!(attached(&format!("config/a{robot}/estimator.toml")) > 100, "{attachments:?}");
        assert!(attached(&format!("config/a{robot}/waypoint_optimizer.toml")) > 100, "{attachments:?}");
    }
    // a tick at least every 0.1 s of the 40 s: a varint or more each
    assert!(attached("demait/ticks") >= 400, "{attachments:?}");
    // the last messages are near the end of the simulated 40 s
    let last_ns = read_channels["/demait/sim/ground_truth"]["last_log_time"].as_u64().expect("log time");
    assert!(last_ns > 39_000_000_000 && last_ns <= 40_000_000_000, "{last_ns}");
    let _ = std::fs::remove_dir_all(&base);
}
