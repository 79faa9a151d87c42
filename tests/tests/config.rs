//! Bad configuration: a clear message naming file, line and key, exit code 2, no panic.

mod support;

use std::process::Command;

fn run_with_config(text: Option<&str>) -> (Option<i32>, String) {
    let dir = std::env::temp_dir().join(format!("demait_cfg_{}_{}", std::process::id(), text.map_or(0, |t| t.len())));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("stage.toml");
    if let Some(t) = text {
        std::fs::write(&path, t).unwrap();
    }
    let out = Command::new(demait_tests::binary_path("demait-test-stage"))
        .env("DEMAIT_TEST_ROLE", "source")
        .args(["--config", path.to_str().unwrap(), "--iox-prefix", &runtime::iox::unique_prefix("cfg")])
        .output()
        .unwrap();
    (out.status.code(), String::from_utf8_lossy(&out.stderr).to_string())
}

#[test]
fn unknown_key_exits_2_naming_line_and_key() {
    let (code, err) = run_with_config(Some("seed = 3\nmax_interval_ms = 10\nbogus_key = 1\n"));
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("stage.toml") && err.contains("line 3") && err.contains("bogus_key"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
}

#[test]
fn wrong_type_exits_2() {
    let (code, err) = run_with_config(Some("seed = \"seven\"\n"));
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("line 1") && err.contains("seed"), "{err}");
}

#[test]
fn missing_file_exits_2() {
    let (code, err) = run_with_config(None);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("cannot read config file"), "{err}");
}
