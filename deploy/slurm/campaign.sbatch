#!/bin/bash
# A DeMAIT campaign on Slurm, the job side: an array task runs one shard (`demait campaign
# --shard I/N`), and with `--merge` the job merges every shard into one summary equal to the
# unsharded campaign's (the same summary.json byte for byte).
#
# Submit with deploy/slurm/submit.sh, not sbatch: it checks the settings, writes them to
# $OUT/campaign.env, submits the array and then the merge so that the merge waits for every
# shard and is cancelled if one fails. The job reads every setting (SHARDS, SCENARIO, PLANNER,
# TRIALS, SEED, EXTRA, the binary DEMAIT) from $OUT/campaign.env, so only OUT comes from the
# environment, and a rerun of some tasks runs the same shards of the same campaign.
#
# Resources, given to submit.sh as sbatch options:
# - CPUs: a task runs one trial per CPU it is given (--cpus-per-task, Slurm's default 1), each
#   trial on one thread.
# - Memory: at the defaults (5 robots, 10,000 particles each, 900 s) a task peaks at about
#   15 MiB plus 76 MiB per trial running at once: 91 MiB on 1 CPU, 167 MiB on 2 (peak RSS of
#   scenario a; d150, e, the filament plume and 2,000 particles are within 4 MiB of it, and it
#   does not grow over a shard's trials: BENCHMARKS.md, "Campaign on Slurm: memory per trial").
#   The 256M per CPU below is about 3 times that.
# - Time: a default trial of (a) with MI takes 24 CPU-seconds on Zen 5, and a few times that on
#   older CPUs or with heavier settings (BENCHMARKS.md, "Campaign trial: CPU per trial"); the 12
#   hours below hold some 300 trials per CPU even at 2 minutes each.
#
#SBATCH --job-name=demait-campaign
#SBATCH --mem-per-cpu=256M
#SBATCH --time=12:00:00

set -euo pipefail

die() { echo "campaign.sbatch: $*" >&2; exit 1; }

: "${OUT:?OUT (the campaign folder) is not set: submit with deploy/slurm/submit.sh}"
[[ $OUT == /* ]] || die "OUT=$OUT is not an absolute path"
[[ -f $OUT/campaign.env ]] || die "$OUT/campaign.env is missing: submit with deploy/slurm/submit.sh"
# A setting given in the environment must agree with the campaign's, else the shards would mix
# two campaigns.
SETTINGS=(SHARDS SCENARIO PLANNER TRIALS SEED EXTRA DEMAIT)
declare -A given=()
for v in "${SETTINGS[@]}"; do [[ -v $v ]] && given[$v]=${!v}; done
# shellcheck source=/dev/null  # written by submit.sh
source "$OUT/campaign.env"
for v in "${!given[@]}"; do
    [[ ${given[$v]} == "${!v}" ]] || die "$v=${given[$v]} in the environment, but the campaign in $OUT has $v=${!v}"
done
[[ -x $DEMAIT ]] || die "$DEMAIT is not an executable on $(hostname)"
cd "$OUT"

if [[ "${1:-}" == "--merge" ]]; then
    # every shard by name, so that one that never ran is an error rather than a smaller summary
    shards=()
    for ((i = 0; i < SHARDS; i++)); do shards+=("$OUT/shard-$i"); done
    exec "$DEMAIT" campaign merge "${shards[@]}" --out "$OUT"
fi

TASK=${SLURM_ARRAY_TASK_ID:?not an array task: submit with deploy/slurm/submit.sh}
# An array reaching past the last shard is a mistaken submission: every task refuses it, not only
# the tasks past the end, so that no part of it runs.
(( ${SLURM_ARRAY_TASK_MAX:-$TASK} < SHARDS )) ||
    die "array task ${SLURM_ARRAY_TASK_MAX:-$TASK} is past the campaign's SHARDS=$SHARDS (tasks 0-$((SHARDS - 1)))"

JOBS=${SLURM_CPUS_PER_TASK:-1}
# one trial per CPU at a time; each trial runs its inner parallel work on its own worker thread
export RAYON_NUM_THREADS=$JOBS
# shellcheck disable=SC2086  # EXTRA is a list of options
exec "$DEMAIT" campaign --scenario "$SCENARIO" --planner "$PLANNER" --trials "$TRIALS" --seed "$SEED" \
    --shard "$TASK/$SHARDS" --jobs "$JOBS" --out "$OUT/shard-$TASK" $EXTRA
