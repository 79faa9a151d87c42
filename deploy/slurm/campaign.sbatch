#!/bin/bash
# A DeMAIT campaign on Slurm: an array job runs the shards (one `demait campaign --shard I/N` per
# array task, each using the task's cores), then a dependent job merges them into one summary
# equal to the unsharded campaign's (same summary.json byte for byte).
#
# Submit (from the workspace root, after `cargo build --release -p deploy --bin demait`):
#
#   SHARDS=20 SCENARIO=e PLANNER=all TRIALS=1000 SEED=1 OUT=$PWD/campaign-e \
#     sbatch --array=0-19 deploy/slurm/campaign.sbatch
#
# --array must be 0-(SHARDS-1). The first array task (index 0) submits the merge job itself with
# `--dependency=afterok:<array job id>`, so the merge runs once every shard has succeeded (if a
# shard fails, the merge never starts: rerun that task with `sbatch --array=K ...` and then
# `demait campaign merge $OUT/shard-* --out $OUT` by hand). Shards write $OUT/shard-I/; the merge
# writes $OUT/summary.json, timing.json, success.svg, box.svg.
#
# Any other `demait campaign` option goes in EXTRA, e.g. EXTRA="--plume filament --agents 3
# --particles 2000". Every variable below has a default; the Slurm options can be overridden on
# the sbatch command line as usual.
#
#SBATCH --job-name=demait-campaign
#SBATCH --cpus-per-task=4
#SBATCH --mem-per-cpu=1G
#SBATCH --time=12:00:00
#SBATCH --output=demait-campaign-%A_%a.log

set -euo pipefail

DEMAIT=${DEMAIT:-$PWD/target/release/demait}
SHARDS=${SHARDS:-${SLURM_ARRAY_TASK_COUNT:-1}}
SCENARIO=${SCENARIO:-a}
PLANNER=${PLANNER:-all}
TRIALS=${TRIALS:-100}
SEED=${SEED:-1}
OUT=${OUT:-$PWD/campaign-out}
EXTRA=${EXTRA:-}
JOBS=${SLURM_CPUS_PER_TASK:-1}

if [[ "${1:-}" == "--merge" ]]; then
    # the dependent merge job
    "$DEMAIT" campaign merge "$OUT"/shard-* --out "$OUT"
    exit 0
fi

TASK=${SLURM_ARRAY_TASK_ID:?submit as an array job: sbatch --array=0-$((SHARDS - 1)) $0}
if (( TASK == 0 )); then
    # the merge waits for every task of this array to end successfully
    sbatch --dependency=afterok:"${SLURM_ARRAY_JOB_ID}" --job-name=demait-campaign-merge \
        --cpus-per-task=1 --time=00:30:00 --output=demait-campaign-%j-merge.log \
        --export=ALL,DEMAIT="$DEMAIT",OUT="$OUT" "$0" --merge
fi

# one trial per core at a time (each trial runs its inner parallel work on its own worker thread)
export RAYON_NUM_THREADS=$JOBS
# shellcheck disable=SC2086  # EXTRA is a list of options
"$DEMAIT" campaign --scenario "$SCENARIO" --planner "$PLANNER" --trials "$TRIALS" --seed "$SEED" \
    --shard "$TASK/$SHARDS" --jobs "$JOBS" --out "$OUT/shard-$TASK" $EXTRA
