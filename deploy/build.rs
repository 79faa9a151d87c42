//! Sets `DEMAIT_COMMIT` for the campaign header: `git rev-parse HEAD`, with `-dirty` when
//! `git status --porcelain` lists anything, or `unknown` where git or the repository is absent
//! (a build from a source tarball).

use std::path::{Path, PathBuf};
use std::process::Command;

fn git(args: &[&str]) -> Option<String> {
    let output = Command::new("git").args(args).output().ok()?;
    output.status.success().then(|| String::from_utf8_lossy(&output.stdout).trim().to_string())
}

/// A file git names (relative to the package folder, where the build script runs), if it exists:
/// cargo reruns a build script on every build while a watched path is missing.
fn git_path(args: &[&str]) -> Option<PathBuf> {
    let path = PathBuf::from(git(args)?);
    let path = if path.is_absolute() { path } else { Path::new(".").join(path) };
    path.exists().then_some(path)
}

fn main() {
    // Rerun when the checked-out commit moves (HEAD, or the branch it points to), when the index
    // changes (staging, commits) and when this package's sources change; not on every build.
    for args in [&["rev-parse", "--git-path", "HEAD"][..], &["rev-parse", "--git-path", "index"]] {
        if let Some(path) = git_path(args) {
            println!("cargo:rerun-if-changed={}", path.display());
        }
    }
    if let Some(branch) = git(&["symbolic-ref", "-q", "HEAD"]) {
        if let Some(path) = git_path(&["rev-parse", "--git-path", &branch]) {
            println!("cargo:rerun-if-changed={}", path.display());
        }
        // a branch may live only in packed-refs
        if let Some(path) = git_path(&["rev-parse", "--git-path", "packed-refs"]) {
            println!("cargo:rerun-if-changed={}", path.display());
        }
    }
    for own in ["build.rs", "src", "scenarios", "Cargo.toml"] {
        println!("cargo:rerun-if-changed={own}");
    }
    let commit = match git(&["rev-parse", "HEAD"]) {
        Some(hash) if !hash.is_empty() => {
            // --no-optional-locks: status would otherwise refresh the index it is watched by
            let dirty = git(&["--no-optional-locks", "status", "--porcelain"]).is_some_and(|s| !s.is_empty());
            if dirty {
                format!("{hash}-dirty")
            } else {
                hash
            }
        }
        _ => "unknown".to_string(),
    };
    println!("cargo:rustc-env=DEMAIT_COMMIT={commit}");
}
