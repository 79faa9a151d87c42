//! Test support shared by this crate's serial tests: a socat pseudo-terminal pair.

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};

/// A running socat; killed and reaped on drop.
pub struct Socat(pub Child);

impl Drop for Socat {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Start `socat -d -d pty,raw,echo=0 pty,raw,echo=0` and read the two pty paths it prints
/// ("N PTY is /dev/pts/X" on its stderr).
pub fn pty_pair() -> (Socat, String, String) {
    let child = Command::new("socat")
        .args(["-d", "-d", "pty,raw,echo=0", "pty,raw,echo=0"])
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("this test needs socat (apt-get install socat): cannot run it: {e}"));
    let mut socat = Socat(child);
    let stderr = socat.0.stderr.take().expect("piped stderr");
    let mut paths = Vec::new();
    for line in BufReader::new(stderr).lines() {
        let line = line.expect("socat stderr");
        if let Some(p) = line.split("PTY is ").nth(1) {
            paths.push(p.trim().to_string());
        }
        if paths.len() == 2 {
            break;
        }
    }
    assert_eq!(paths.len(), 2, "socat did not report two ptys");
    let b = paths.pop().expect("two paths");
    let a = paths.pop().expect("two paths");
    (socat, a, b)
}
