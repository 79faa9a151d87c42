//! Shared by the mission-level tests: run `demait mission` and read its `result.json`.

use std::path::Path;
use std::process::Command;

/// Runs `demait mission ARGS --out OUT` (RUST_LOG=warn), asserts it succeeded and returns the
/// parsed `result.json`.
#[allow(dead_code)] // the campaign and study tests run no mission
pub fn run_mission(out: &Path, args: &[&str]) -> serde_json::Value {
    let _ = std::fs::remove_dir_all(out);
    let output = Command::new(env!("CARGO_BIN_EXE_demait"))
        .arg("mission")
        .args(args)
        .arg("--out")
        .arg(out)
        .env("RUST_LOG", "warn")
        .output()
        .expect("run demait mission");
    assert!(
        output.status.success(),
        "mission failed: {}\n{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
    let text = std::fs::read_to_string(out.join("result.json")).expect("result.json written");
    serde_json::from_str(&text).expect("result.json is JSON")
}

/// The text of `path`, or a panic naming it.
#[allow(dead_code)] // not every test crate reads files
pub fn read(path: &Path) -> String {
    std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// An empty scratch folder `demait_<prefix>_<name>_<pid>` under the temp dir (removed if there).
#[allow(dead_code)] // not every test crate needs one
pub fn scratch(prefix: &str, name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("demait_{prefix}_{name}_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}
