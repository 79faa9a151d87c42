#!/usr/bin/env bash
# Submits a DeMAIT campaign to Slurm: an array of SHARDS tasks, each running one shard
# (deploy/slurm/campaign.sbatch), and a merge job that runs once every task has succeeded and
# writes the summary of the whole campaign (the same summary.json as unsharded, byte for byte).
#
#   OUT=/scratch/campaign-e SHARDS=20 SCENARIO=e PLANNER=all TRIALS=1000 SEED=1 \
#       deploy/slurm/submit.sh --cpus-per-task=4 --partition=cpu --account=myproject
#
# The campaign's settings, from the environment:
#   OUT       its folder (required; made absolute here, so no job depends on a current folder)
#   SHARDS    the number of array tasks (required)
#   SCENARIO  default a;  PLANNER  default all;  TRIALS  trials per planner, default 100;
#   SEED      default 1;  EXTRA  any other `demait campaign` options, e.g.
#             EXTRA="--plume filament --agents 3 --particles 2000"
#   DEMAIT    the binary, default target/release/demait of this checkout (`cargo build --release
#             -p deploy --bin demait`); every node must see it at the same path, as OUT
# They are written to $OUT/campaign.env, which every job of the campaign reads.
#
# Every argument is an sbatch option of the array tasks (--cpus-per-task: trials run at once per
# task, default 1; --mem-per-cpu, --time: see campaign.sbatch). --partition, --account, --qos
# and --reservation are passed to the merge job too, as are SBATCH_* variables of the environment.
#
# A shard that failed (the merge is then cancelled, never left waiting) is rerun, with a new merge
# after it, by naming its task; the settings come from $OUT/campaign.env:
#
#   OUT=/scratch/campaign-e deploy/slurm/submit.sh --rerun 7 --cpus-per-task=4 --partition=cpu
#
# Output: $OUT/shard-I/ per task, then $OUT/summary.json, timing.json, success.svg, box.svg.
# Logs: $OUT/logs/shard-I.job-J.log and $OUT/logs/merge.job-J.log.
set -euo pipefail

say() { echo "submit: $*" >&2; }
die() { say "$*"; exit 1; }
usage() { sed -n '2,/^set -euo/p' "$0" | sed '$d; s/^# \{0,1\}//' >&2; exit "${1:-2}"; }

HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd -P)
SETTINGS=(SHARDS SCENARIO PLANNER TRIALS SEED EXTRA DEMAIT)

rerun=""
array_opts=()
merge_opts=()
cpus=1
partition=${SBATCH_PARTITION:-}
while (($#)); do
    # an option's value, whether given as --opt=V, --opt V, -oV or -o V (then one more to shift)
    value=${1#*=}; [[ $1 == --*=* ]] || value=${1:2}; extra=0
    if [[ $1 == --* && $1 != *=* || $1 == -? ]]; then value=${2:-}; extra=1; fi
    case $1 in
        -h | --help) usage 0 ;;
        --rerun | --rerun=*) rerun=$value ;;
        -a* | --array | --array=*) die "$1: the array is the campaign's shards (SHARDS, or --rerun TASKS)" ;;
        -c* | --cpus-per-task | --cpus-per-task=*)
            cpus=$value; array_opts+=("${@:1:extra+1}") ;;
        # where and on whose account the merge runs as well
        -p* | --partition | --partition=* | -A* | --account | --account=* | -q* | --qos | --qos=* | \
            --reservation | --reservation=*)
            [[ $1 == -p* || $1 == --partition* ]] && partition=$value
            array_opts+=("${@:1:extra+1}"); merge_opts+=("${@:1:extra+1}") ;;
        *) array_opts+=("$1"); extra=0 ;;
    esac
    (($# > extra)) || die "$1 needs a value"
    shift $((extra + 1))
done

: "${OUT:?OUT (the campaign folder) is not set; see $0 --help}"
OUT=$(realpath -m -- "$OUT")
settings=$OUT/campaign.env
if [[ -n $rerun ]]; then
    [[ -f $settings ]] || die "$settings is missing: --rerun reruns tasks of a campaign submitted before"
    declare -A given=()
    for v in "${SETTINGS[@]}"; do [[ -v $v ]] && given[$v]=${!v}; done
    # shellcheck source=/dev/null  # written below on the first submission
    source "$settings"
    for v in "${!given[@]}"; do
        [[ ${given[$v]} == "${!v}" ]] || die "$v=${given[$v]}, but the campaign in $OUT has $v=${!v}: unset $v to rerun it"
    done
else
    [[ ! -f $settings ]] || die "$OUT holds a campaign already: rerun some of its tasks with --rerun, or choose another OUT"
    [[ ! -d $OUT || -z $(ls -A "$OUT") ]] || die "$OUT is not empty: choose another OUT"
    : "${SHARDS:?SHARDS (the number of array tasks) is not set}"
    SCENARIO=${SCENARIO:-a}
    PLANNER=${PLANNER:-all}
    TRIALS=${TRIALS:-100}
    SEED=${SEED:-1}
    EXTRA=${EXTRA:-}
    DEMAIT=$(realpath -m -- "${DEMAIT:-$HERE/../../target/release/demait}")
fi

# Checked here rather than in the tasks, which would each fail on its own after waiting in the queue.
[[ $SHARDS =~ ^[1-9][0-9]*$ ]] || die "SHARDS=$SHARDS is not a positive number"
[[ $TRIALS =~ ^[1-9][0-9]*$ ]] || die "TRIALS=$TRIALS is not a positive number"
[[ $SEED =~ ^[0-9]+$ ]] || die "SEED=$SEED is not a number"
((SHARDS <= TRIALS)) || die "SHARDS=$SHARDS is more than TRIALS=$TRIALS: some shards would have no trial"
[[ $cpus =~ ^[1-9][0-9]*$ ]] || die "--cpus-per-task=$cpus is not a positive number"
# Slurm queues a job that no node can ever hold, with no error: refuse it here instead.
max_cpus=$(sinfo --noheader --Node ${partition:+--partition="$partition"} --format=%c 2>/dev/null | tr -dc '0-9\n' | sort -n | tail -n1)
[[ -z $max_cpus ]] || ((cpus <= max_cpus)) ||
    die "--cpus-per-task=$cpus, but no node${partition:+ of partition $partition} has more than $max_cpus CPUs"
[[ -x $DEMAIT ]] || die "$DEMAIT is not an executable (build it with cargo build --release -p deploy --bin demait, or set DEMAIT)"
if [[ -n $rerun ]]; then
    [[ $rerun =~ ^[0-9]+(-[0-9]+)?(,[0-9]+(-[0-9]+)?)*$ ]] || die "--rerun $rerun: expected task numbers such as 7 or 3,7-9"
    IFS=, read -ra parts <<<"$rerun"
    for part in "${parts[@]}"; do
        first=$((10#${part%-*})) last=$((10#${part#*-}))
        ((first <= last)) || die "--rerun $rerun: $part is an empty range"
        ((last < SHARDS)) || die "--rerun $rerun: task $last is past the campaign's SHARDS=$SHARDS (tasks 0-$((SHARDS - 1)))"
    done
    array=$rerun
else
    array=0-$((SHARDS - 1))
fi

mkdir -p "$OUT/logs" # Slurm does not make a log's folder: a task whose log cannot be opened fails
wrote_settings=""
if [[ ! -f $settings ]]; then
    {
        echo "# the settings of the campaign in this folder, written by deploy/slurm/submit.sh and read by its jobs"
        for v in "${SETTINGS[@]}"; do printf '%s=%q\n' "$v" "${!v}"; done
    } >"$settings"
    wrote_settings=1
fi

# The jobs get OUT through the environment (sbatch passes it on) and read the rest from $settings.
export OUT
array_id=$(sbatch --parsable --array="$array" --chdir="$OUT" \
    --output="$OUT/logs/shard-%a.job-%A.log" "${array_opts[@]}" "$HERE/campaign.sbatch") || {
    # leave OUT as it was, so that the same command, corrected, can be given again
    [[ -z $wrote_settings ]] || rm -f "$settings"
    rmdir "$OUT/logs" 2>/dev/null || true
    die "sbatch refused the array (above); nothing was submitted"
}
array_id=${array_id%%;*} # "id;cluster" on a multi-cluster setup
# afterok: only once every task has ended successfully; --kill-on-invalid-dep: a task that
# failed cancels the merge instead of leaving it queued forever
merge_id=$(sbatch --parsable --dependency=afterok:"$array_id" --kill-on-invalid-dep=yes \
    --job-name=demait-campaign-merge --cpus-per-task=1 --time=00:30:00 --chdir="$OUT" \
    --output="$OUT/logs/merge.job-%j.log" "${merge_opts[@]}" "$HERE/campaign.sbatch" --merge) || {
    scancel "$array_id" || true
    die "sbatch refused the merge job (above); cancelled the array $array_id, so nothing is left queued (submit again with --rerun $array)"
}
merge_id=${merge_id%%;*}
say "array job $array_id (tasks $array, SHARDS=$SHARDS) and merge job $merge_id, in $OUT"
say "logs in $OUT/logs; the merge runs once every task succeeded and is cancelled if one fails"
echo "$array_id $merge_id"
