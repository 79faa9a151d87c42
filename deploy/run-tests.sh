#!/usr/bin/env bash
# The whole test suite: installs what is missing, builds every binary the cross-process tests
# launch, then runs every crate's tests.
set -euo pipefail
cd "$(dirname "$0")/.."
bash deploy/setup.sh
# A one-shot build gains nothing from incremental caches, which were 6 GB of a clean test build.
export CARGO_INCREMENTAL=0
cargo build --workspace --bins --profile test --locked
cargo test --workspace --locked --no-fail-fast "$@"
