#!/usr/bin/env bash
# A simulated mission: installs what is missing, builds in release mode, runs `demait mission`
# with the given arguments (default: the paper's case (a), 5 robots, MI planner, seed 1,
# output in ./mission-out).
set -euo pipefail
cd "$(dirname "$0")/.."
DEMAIT_SKIP_PYTHON=1 bash deploy/setup.sh
cargo build --release --locked --workspace --bins
exec target/release/demait mission "$@"
