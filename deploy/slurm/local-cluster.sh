#!/usr/bin/env bash
# A one-node Slurm cluster on this machine, for trying deploy/slurm/ without a real cluster and
# for the test that runs a campaign through it (deploy/tests/slurm.rs).
#
#   deploy/slurm/local-cluster.sh start [DIR]    # installs slurm-wlm and munge if missing, starts
#                                                #   munged, slurmctld and slurmd, waits for "idle"
#   export SLURM_CONF=DIR/slurm.conf             # then sbatch, squeue, sinfo, scancel talk to it
#   deploy/slurm/local-cluster.sh status [DIR]
#   deploy/slurm/local-cluster.sh stop [DIR]     # cancels its jobs, stops the three daemons
#
# DIR (default $DEMAIT_SLURM_DIR, else /tmp/demait-slurm-cluster) holds everything the cluster
# uses: slurm.conf, the munge key and socket, the daemons' state, spool, pid and log files. So
# several clusters can run side by side (with different SLURMCTLD_PORT and SLURMD_PORT, default
# 6817 and 6818), and nothing under /etc or /run is touched. The daemons run in the background
# in the foreground mode of each (-D, -F) rather than under systemd, which a container lacks.
#
# The one node is this machine with its real CPU count (nproc) and memory (MemTotal in
# /proc/meminfo): Slurm drains a node that has less memory than configured, and a job asking for
# more CPUs than the node has would wait forever (deploy/slurm/submit.sh refuses one). CPUs and
# memory are both consumable (select/cons_tres, CR_CPU_Memory), so jobs share the node as they
# would share a real one.
#
# Needs root: slurmd starts jobs as the submitting user. Starting a running cluster, or stopping
# a stopped one, does nothing; a partly running one is restarted whole. Exit status: 0 done,
# 1 failed, 2 usage, 3 the packages could not be installed.
set -euo pipefail

usage() { echo "usage: $0 start|stop|status [DIR]" >&2; exit 2; }
cmd=${1:-}
[[ $cmd == start || $cmd == stop || $cmd == status ]] || usage
DIR=${2:-${DEMAIT_SLURM_DIR:-/tmp/demait-slurm-cluster}}
if [[ $cmd == start ]]; then
    mkdir -p "$DIR"
elif [[ ! -d $DIR ]]; then
    echo "local-cluster: no cluster in $DIR" >&2
    [[ $cmd == stop ]] && exit 0 || exit 1
fi
DIR=$(cd "$DIR" && pwd -P)
# the daemons live in sbin, which a non-login root shell may not have on its PATH
export PATH=$PATH:/usr/sbin:/sbin
CTLD_PORT=${SLURMCTLD_PORT:-6817}
SLURMD_PORT=${SLURMD_PORT:-6818}
export SLURM_CONF=$DIR/slurm.conf
# the daemons, in the order they start (and the reverse of the order they stop)
DAEMONS=(munged slurmctld slurmd)

say() { echo "local-cluster: $*" >&2; }
die() { say "$*"; exit 1; }

# The pid of a daemon of this cluster if it runs, else nothing. The process must still be that
# daemon: a stale pid file may name a pid that now belongs to another program.
running_pid() {
    local pid
    pid=$(cat "$DIR/run/$1.pid" 2>/dev/null) || return 0
    [[ $pid =~ ^[0-9]+$ && $(cat "/proc/$pid/comm" 2>/dev/null) == "$1" ]] && echo "$pid"
    return 0
}

# The node's state (idle, down, ...), or nothing while slurmctld does not answer.
node_state() { { sinfo --noheader --Node --format=%T 2>/dev/null || true; } | head -n1; }

install_packages() {
    local missing=()
    for bin in munged slurmctld slurmd sbatch; do
        command -v "$bin" >/dev/null 2>&1 || missing+=("$bin")
    done
    (( ${#missing[@]} == 0 )) && return 0
    say "installing slurm-wlm and munge (missing: ${missing[*]})"
    export DEBIAN_FRONTEND=noninteractive
    # the package lists of a fresh machine may be empty or stale: update only when needed
    apt-get install -y -qq --no-install-recommends slurm-wlm munge >/dev/null 2>&1 || {
        apt-get update -qq && apt-get install -y -qq --no-install-recommends slurm-wlm munge >/dev/null
    } || { say "could not install slurm-wlm and munge with apt-get"; exit 3; }
}

write_config() {
    local host cpus mem_mb
    host=$(uname -n)
    host=${host%%.*} # the short name, which slurmd registers as
    cpus=$(nproc)
    mem_mb=$(awk '/^MemTotal:/ { print int($2 / 1024) }' /proc/meminfo)
    mkdir -p "$DIR"/{munge,state,spool,run,log}
    # munged refuses a key that others can read, and every user who submits needs the socket
    chmod 755 "$DIR/munge"
    if [[ ! -s $DIR/munge/munge.key ]]; then
        mungekey --create --keyfile="$DIR/munge/munge.key" 2>/dev/null ||
            dd if=/dev/urandom of="$DIR/munge/munge.key" bs=1024 count=1 status=none
        chmod 400 "$DIR/munge/munge.key"
    fi
    # Addresses are 127.0.0.1 so that the node needs no name resolution; SlurmctldHost must
    # still carry this machine's short host name, which slurmctld checks it runs on.
    cat >"$SLURM_CONF" <<EOF
# written by deploy/slurm/local-cluster.sh: one node, this machine
ClusterName=demait-local
SlurmctldHost=$host(127.0.0.1)
SlurmctldPort=$CTLD_PORT
SlurmdPort=$SLURMD_PORT
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket=$DIR/munge/munge.socket
StateSaveLocation=$DIR/state
SlurmdSpoolDir=$DIR/spool
SlurmctldPidFile=$DIR/run/slurmctld.pid
SlurmdPidFile=$DIR/run/slurmd.pid
SlurmctldLogFile=$DIR/log/slurmctld.log
SlurmdLogFile=$DIR/log/slurmd.log
SlurmctldDebug=info
SlurmdDebug=info
# no cgroups, accounting or MPI: nothing that a container or a bare machine may lack
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
MpiDefault=none
SwitchType=switch/none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU_Memory
# a node that was down (a restarted slurmd) comes back as soon as it registers
ReturnToService=2
NodeName=$host NodeAddr=127.0.0.1 CPUs=$cpus RealMemory=$mem_mb State=UNKNOWN
# a job that names no memory gets its CPUs' share of the node's, not all of it
PartitionName=local Nodes=ALL Default=YES MaxTime=INFINITE State=UP DefMemPerCPU=$((mem_mb / cpus))
EOF
}

# A start that failed leaves no daemon behind.
fail_start() {
    stop_daemons
    die "$*"
}

start() {
    [[ $(id -u) == 0 ]] || die "needs root (slurmd starts jobs as their users)"
    install_packages
    if [[ -n $(running_pid munged) && -n $(running_pid slurmctld) && -n $(running_pid slurmd) ]]; then
        say "already running in $DIR"
    else
        # a partly running cluster is restarted whole, on a config written afresh
        stop_daemons
        write_config
        # stdin and output away from the caller's, so that a caller reading our output to its end
        # (a test) does not wait on the daemons
        munged --foreground --force --key-file="$DIR/munge/munge.key" \
            --socket="$DIR/munge/munge.socket" --pid-file="$DIR/munge/munged.pid" \
            --log-file="$DIR/log/munged.log" --seed-file="$DIR/munge/munged.seed" \
            </dev/null >>"$DIR/log/munged.out" 2>&1 &
        echo $! >"$DIR/run/munged.pid"
        for _ in $(seq 50); do [[ -S $DIR/munge/munge.socket ]] && break; sleep 0.1; done
        [[ -S $DIR/munge/munge.socket ]] || fail_start "munged did not start: $(tail -n5 "$DIR/log/munged.log" "$DIR/log/munged.out" 2>&1)"
        slurmctld -D -f "$SLURM_CONF" </dev/null >>"$DIR/log/slurmctld.out" 2>&1 &
        echo $! >"$DIR/run/slurmctld.pid"
        slurmd -D -f "$SLURM_CONF" </dev/null >>"$DIR/log/slurmd.out" 2>&1 &
        echo $! >"$DIR/run/slurmd.pid"
    fi
    local state=""
    for _ in $(seq 60); do
        for d in "${DAEMONS[@]}"; do
            [[ -n $(running_pid "$d") ]] || fail_start "$d exited; its logs: $(tail -n8 "$DIR/log/$d".* 2>&1)"
        done
        state=$(node_state)
        [[ $state == idle || $state == mixed || $state == allocated ]] && break
        sleep 1
    done
    [[ $state == idle || $state == mixed || $state == allocated ]] ||
        fail_start "the node is '${state:-unknown}' after 60 s; see $DIR/log/"
    say "running in $DIR (node $state); to use it: export SLURM_CONF=$SLURM_CONF"
}

# Stops this cluster's daemons (by their pid files), in the reverse order of starting.
stop_daemons() {
    local pid
    for ((i = ${#DAEMONS[@]} - 1; i >= 0; i--)); do
        pid=$(running_pid "${DAEMONS[i]}")
        if [[ -n $pid ]]; then
            kill -TERM "$pid" 2>/dev/null || true
            for _ in $(seq 100); do kill -0 "$pid" 2>/dev/null || break; sleep 0.1; done
            kill -0 "$pid" 2>/dev/null && kill -KILL "$pid" 2>/dev/null
        fi
        rm -f "$DIR/run/${DAEMONS[i]}.pid"
    done
}

stop() {
    if [[ -n $(running_pid slurmctld) ]]; then
        # jobs first, so that no job step outlives the slurmd that started it
        scancel --full --quiet $(squeue --noheader --format=%A 2>/dev/null) 2>/dev/null || true
        for _ in $(seq 100); do [[ -z $(squeue --noheader --states=RUNNING,COMPLETING --format=%A 2>/dev/null) ]] && break; sleep 0.1; done
    fi
    stop_daemons
    say "stopped in $DIR"
}

status() {
    local all=0 pid
    for d in "${DAEMONS[@]}"; do
        pid=$(running_pid "$d")
        echo "$d: ${pid:-not running}"
        [[ -n $pid ]] || all=1
    done
    (( all == 0 )) && sinfo --Node --long
    return "$all"
}

"$cmd"
