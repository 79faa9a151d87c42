//! `deploy/slurm/` on a real, one-node Slurm cluster started on this machine
//! (`deploy/slurm/local-cluster.sh`, which installs slurm-wlm and munge when missing): a small
//! campaign submitted as 2 array tasks whose second shard fails has its merge cancelled (not left
//! queued); the documented rerun of that one task merges to the same summary.json, byte for
//! byte, as the campaign run unsharded. Needs root (slurmd starts jobs as their users): skipped
//! with a message otherwise, and when the cluster cannot be installed or started.

use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

/// How long the jobs may take, all together, before the test fails (they take seconds).
const JOBS_TIMEOUT: Duration = Duration::from_secs(300);

/// The small campaign (2 robots, 300 particles, 40 s trials: well under a second each).
const SCENARIO: &str = "a";
const PLANNER: &str = "mi";
const TRIALS: &str = "2";
const SEED: &str = "11";
const EXTRA: &str = "--agents 2 --particles 300 --duration-s 40";

fn slurm_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("slurm")
}

/// Two TCP ports free now, for slurmctld and slurmd (held together so that they differ).
fn free_ports() -> (u16, u16) {
    let a = TcpListener::bind("0.0.0.0:0").expect("bind a free port");
    let b = TcpListener::bind("0.0.0.0:0").expect("bind a free port");
    (a.local_addr().expect("port").port(), b.local_addr().expect("port").port())
}

fn text(output: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&output.stdout), String::from_utf8_lossy(&output.stderr))
}

/// A cluster of this test in `base/cluster`: stopped, and `base` (the test's folder) removed,
/// when dropped, also on a panic.
struct Cluster {
    base: PathBuf,
    dir: PathBuf,
    conf: PathBuf,
    ports: (u16, u16),
}

impl Cluster {
    fn script(&self, command: &str) -> Output {
        Command::new("bash")
            .arg(slurm_dir().join("local-cluster.sh"))
            .arg(command)
            .arg(&self.dir)
            .env("SLURMCTLD_PORT", self.ports.0.to_string())
            .env("SLURMD_PORT", self.ports.1.to_string())
            .output()
            .expect("run local-cluster.sh")
    }

    /// A Slurm client command talking to this cluster.
    fn client(&self, program: &str) -> Command {
        let mut c = Command::new(program);
        c.env("SLURM_CONF", &self.conf);
        c
    }

    /// The daemons' logs, for a failure message.
    fn logs(&self) -> String {
        logs_in(&self.dir.join("log"))
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        let output = self.script("stop");
        if !output.status.success() {
            eprintln!("slurm test: stopping the cluster failed: {}", text(&output));
        }
        let _ = std::fs::remove_dir_all(&self.base);
    }
}

/// Every file of `dir`, named, one after another.
fn logs_in(dir: &Path) -> String {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir).map(|d| d.filter_map(|e| e.ok()).map(|e| e.path()).collect()).unwrap_or_default();
    files.sort();
    files.iter().map(|f| format!("==> {} <==\n{}\n", f.display(), std::fs::read_to_string(f).unwrap_or_default())).collect()
}

/// The state of job `id` (COMPLETED, CANCELLED, ...) once it has ended, and its `scontrol show
/// job` line; panics, with the queue and every log, if it has not ended by `deadline`.
fn wait_for_job(cluster: &Cluster, id: &str, out: &Path, deadline: Instant) -> (String, String) {
    loop {
        let output = cluster.client("scontrol").args(["show", "job", "--oneliner", id]).output().expect("run scontrol");
        let info = String::from_utf8_lossy(&output.stdout).to_string();
        let state = info.split_whitespace().find_map(|w| w.strip_prefix("JobState=")).unwrap_or("UNKNOWN").to_string();
        if !["PENDING", "CONFIGURING", "RUNNING", "COMPLETING", "UNKNOWN"].contains(&state.as_str()) {
            return (state, info);
        }
        if Instant::now() > deadline {
            let queue = cluster.client("squeue").output().map(|o| text(&o)).unwrap_or_default();
            panic!(
                "job {id} still {state} after {JOBS_TIMEOUT:?} of jobs:\n{info}\n{queue}\n{}\n{}",
                logs_in(&out.join("logs")),
                cluster.logs()
            );
        }
        std::thread::sleep(Duration::from_millis(250));
    }
}

/// Runs deploy/slurm/submit.sh with `args` and returns (array job id, merge job id). With
/// `demait`, a first submission of the small campaign in 2 shards; without, no setting but OUT
/// is in the environment (a rerun: they come from $OUT/campaign.env).
fn submit(cluster: &Cluster, out: &Path, demait: Option<&Path>, args: &[&str]) -> (String, String) {
    let mut command = cluster.client("bash");
    command.arg(slurm_dir().join("submit.sh")).args(args).env("OUT", out);
    for v in ["SHARDS", "SCENARIO", "PLANNER", "TRIALS", "SEED", "EXTRA", "DEMAIT"] {
        command.env_remove(v);
    }
    if let Some(demait) = demait {
        let settings =
            [("SHARDS", "2"), ("SCENARIO", SCENARIO), ("PLANNER", PLANNER), ("TRIALS", TRIALS), ("SEED", SEED), ("EXTRA", EXTRA)];
        command.envs(settings).env("DEMAIT", demait);
    }
    let output = command.output().expect("run submit.sh");
    assert!(output.status.success(), "submit.sh {args:?} failed: {}\n{}", text(&output), cluster.logs());
    let stdout = String::from_utf8_lossy(&output.stdout);
    let ids: Vec<&str> = stdout.split_whitespace().collect();
    assert_eq!(ids.len(), 2, "submit.sh printed {stdout:?}, not 'ARRAY_ID MERGE_ID'");
    (ids[0].to_string(), ids[1].to_string())
}

fn is_root() -> bool {
    // SAFETY: geteuid has no preconditions and cannot fail.
    unsafe { libc::geteuid() == 0 }
}

#[test]
fn sharded_on_slurm_merges_to_the_unsharded_summary_and_a_failed_shard_reruns() {
    if !is_root() {
        eprintln!("slurm test skipped: it needs root, to install and start a one-node Slurm cluster (run the suite as root to include it)");
        return;
    }
    let base = std::env::temp_dir().join(format!("demait_slurm_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    std::fs::create_dir_all(&base).expect("create the test folder");
    let dir = base.join("cluster");
    let cluster = Cluster { base: base.clone(), conf: dir.join("slurm.conf"), dir, ports: free_ports() };
    let started = Instant::now();
    let output = cluster.script("start");
    // Only missing packages (no package source reachable) skip; a cluster that is installed but
    // does not start is a broken local-cluster.sh and fails the test.
    if output.status.code() == Some(3) {
        eprintln!("slurm test skipped: slurm-wlm and munge could not be installed:\n{}", text(&output));
        return;
    }
    assert!(output.status.success(), "the cluster did not start:\n{}\n{}", text(&output), cluster.logs());
    eprintln!("slurm test: cluster up in {:.1} s", started.elapsed().as_secs_f64());

    // The campaign's demait fails its shard 1 while the file `fail` exists: a failed task.
    let fail = base.join("fail");
    std::fs::write(&fail, "").expect("write the failure flag");
    let demait = base.join("demait");
    std::fs::write(
        &demait,
        format!(
            "#!/bin/bash\nif [[ -e '{}' && \" $* \" == *' --shard 1/2 '* ]]; then echo 'shard 1 fails on purpose' >&2; exit 1; fi\nexec '{}' \"$@\"\n",
            fail.display(),
            env!("CARGO_BIN_EXE_demait")
        ),
    )
    .expect("write the demait wrapper");
    std::fs::set_permissions(&demait, std::os::unix::fs::PermissionsExt::from_mode(0o755)).expect("chmod the wrapper");

    let out = base.join("campaign");
    let deadline = Instant::now() + JOBS_TIMEOUT;
    // an account of its own, which the merge job must be given as well (without accounting,
    // Slurm takes any name)
    let (array, merge) = submit(&cluster, &out, Some(&demait), &["--account", "demait-test", "--cpus-per-task=1"]);
    // the same campaign unsharded, while the cluster runs it
    let whole = base.join("whole");
    let direct = Command::new(env!("CARGO_BIN_EXE_demait"))
        .args(["campaign", "--scenario", SCENARIO, "--planner", PLANNER, "--trials", TRIALS, "--seed", SEED, "--jobs", "1"])
        .args(EXTRA.split_whitespace())
        .arg("--out")
        .arg(&whole)
        .env("RUST_LOG", "error")
        .output()
        .expect("run demait campaign");
    assert!(direct.status.success(), "the unsharded campaign failed: {}", text(&direct));

    let (state, info) = wait_for_job(&cluster, &merge, &out, deadline);
    assert_eq!(
        state,
        "CANCELLED",
        "the merge after a failed shard must be cancelled, not run or left queued\n{info}\n{}",
        logs_in(&out.join("logs"))
    );
    assert!(info.contains("Account=demait-test"), "the merge job did not get the account: {info}");
    assert!(!out.join("summary.json").exists(), "no summary without shard 1");
    assert!(out.join("shard-0").join("trials-0-of-2.json").exists(), "shard 0 ran: {}", logs_in(&out.join("logs")));
    let log1 = std::fs::read_to_string(out.join("logs").join(format!("shard-1.job-{array}.log"))).expect("the failed task's log");
    assert!(log1.contains("shard 1 fails on purpose"), "{log1}");

    // the documented rerun of one task: every setting comes from $OUT/campaign.env
    std::fs::remove_file(&fail).expect("remove the failure flag");
    let (_, merge) = submit(&cluster, &out, None, &["--rerun", "1", "-A", "demait-test"]);
    let (state, info) = wait_for_job(&cluster, &merge, &out, deadline);
    assert_eq!(state, "COMPLETED", "the merge after the rerun\n{info}\n{}\n{}", logs_in(&out.join("logs")), cluster.logs());

    let read = |p: &Path| std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    let (merged, unsharded) = (read(&out.join("summary.json")), read(&whole.join("summary.json")));
    if merged != unsharded {
        let line = merged
            .lines()
            .zip(unsharded.lines())
            .position(|(a, b)| a != b)
            .unwrap_or(merged.lines().count().min(unsharded.lines().count()));
        panic!(
            "the merged summary differs from the unsharded campaign's from line {}: {:?} against {:?}",
            line + 1,
            merged.lines().nth(line),
            unsharded.lines().nth(line)
        );
    }
    for f in ["timing.json", "success.svg", "box.svg"] {
        assert!(out.join(f).exists(), "the merge wrote no {f}");
    }
    drop(cluster);
    eprintln!("slurm test: passed in {:.1} s", started.elapsed().as_secs_f64());
}
