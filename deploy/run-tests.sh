#!/usr/bin/env bash
# The whole test suite: installs what is missing, checks formatting and lints, builds every
# binary the cross-process tests launch, then runs every crate's tests.
set -euo pipefail
cd "$(dirname "$0")/.."
bash deploy/setup.sh
# rustfmt and clippy come with rustup's default profile; a minimal toolchain gets them here.
for component in rustfmt clippy; do
  if ! cargo "${component/rustfmt/fmt}" --version >/dev/null 2>&1; then
    echo "run-tests: installing the $component component" >&2
    rustup component add "$component"
  fi
done
cargo fmt --all --check
# A one-shot build gains nothing from incremental caches, which were 6 GB of a clean test build.
export CARGO_INCREMENTAL=0
cargo clippy --workspace --all-targets --locked -- -D warnings
cargo build --workspace --bins --profile test --locked
cargo test --workspace --locked --no-fail-fast "$@"
