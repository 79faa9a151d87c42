#!/usr/bin/env bash
# Runs every cargo-fuzz target of this folder for a few seconds each (SECONDS_PER_TARGET, default
# 5), starting from its committed corpus (corpus/<target>/, copied so the run adds nothing to
# git), and prints the inputs executed per target. Skips with a message, exit 0, when nightly
# or cargo-fuzz is missing (install: `rustup toolchain install nightly`, `cargo install cargo-fuzz`).
set -euo pipefail
cd "$(dirname "$0")"
seconds="${SECONDS_PER_TARGET:-5}"
if ! cargo +nightly --version >/dev/null 2>&1; then
  echo "fuzz: skipped: no nightly toolchain (rustup toolchain install nightly)" >&2
  exit 0
fi
if ! cargo +nightly fuzz --version >/dev/null 2>&1; then
  echo "fuzz: skipped: cargo-fuzz is not installed (cargo install cargo-fuzz)" >&2
  exit 0
fi
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
status=0
for target in $(cargo +nightly fuzz list); do
  mkdir -p "$work/$target"
  if [ -d "corpus/$target" ]; then
    cp -r "corpus/$target/." "$work/$target/"
  fi
  log="$work/$target.log"
  if cargo +nightly fuzz run "$target" "$work/$target" -- -max_total_time="$seconds" >"$log" 2>&1; then
    # libFuzzer's last status line: "#<inputs> DONE ..." (or the last "#<inputs> ..." line)
    executed="$(grep -oE '^#[0-9]+' "$log" | tail -1 | tr -d '#')"
    echo "fuzz: $target: ${executed:-?} inputs in ${seconds} s, no crash"
  else
    echo "fuzz: $target: FAILED (log below)" >&2
    tail -40 "$log" >&2
    status=1
  fi
done
exit "$status"
