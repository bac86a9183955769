#!/usr/bin/env bash
# A throwaway single-node SLURM cluster on this machine, for the SLURM backend's tests.
#   bash scripts/slurm_cluster.sh install    # Debian's slurm-wlm and munge, when missing (root)
#   bash scripts/slurm_cluster.sh up DIR     # munged (unless running), slurmctld and slurmd; DIR/slurm.conf
#   bash scripts/slurm_cluster.sh down DIR   # stops what `up DIR` started
# Clients reach the cluster with SLURM_CONF=DIR/slurm.conf. Everything the cluster writes
# (configuration, state, spool, logs, pid files) stays in DIR, and its two ports are picked
# free, so two clusters on one machine never meet. No cgroups: processes are tracked by
# parentage (proctrack/linuxproc), which containers without systemd allow.
set -euo pipefail

die() { echo "slurm_cluster: $*" >&2; exit 1; }

free_port() {
    python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'
}

install() {
    if command -v slurmctld >/dev/null 2>&1 && command -v slurmd >/dev/null 2>&1 \
        && command -v munged >/dev/null 2>&1 && command -v sbatch >/dev/null 2>&1; then
        return 0
    fi
    [ "$(id -u)" = 0 ] || die "slurm-wlm and munge are missing and installing them needs root"
    command -v apt-get >/dev/null 2>&1 || die "slurm-wlm and munge are missing and this is not Debian (no apt-get)"
    apt-get update -qq >/dev/null
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends slurm-wlm munge >/dev/null
}

start_munged() {
    local dir=$1
    if munge -n >/dev/null 2>&1 </dev/null; then
        return 0  # a munged already answers on the default socket: share it
    fi
    [ "$(id -u)" = 0 ] || die "munged is not running and starting it needs root"
    if [ ! -s /etc/munge/munge.key ]; then
        mkdir -p /etc/munge
        dd if=/dev/urandom of=/etc/munge/munge.key bs=1024 count=1 status=none
    fi
    chown munge:munge /etc/munge /etc/munge/munge.key
    chmod 700 /etc/munge
    chmod 400 /etc/munge/munge.key
    mkdir -p /run/munge /var/lib/munge /var/log/munge
    chown munge:munge /run/munge /var/lib/munge /var/log/munge
    runuser -u munge -- munged
    touch "$dir/munged.ours"
    for _ in $(seq 50); do
        munge -n >/dev/null 2>&1 </dev/null && return 0
        sleep 0.1
    done
    die "munged did not answer"
}

up() {
    local dir=$1
    [ "$(id -u)" = 0 ] || die "the test cluster runs its daemons as root (SlurmUser=root)"
    install
    # A throwaway cluster: no state from an earlier one in the same folder.
    rm -rf "$dir"/state "$dir"/spool
    mkdir -p "$dir"/{state,spool,log}
    dir=$(cd "$dir" && pwd)
    local host cpus mem_mb
    host=$(hostname -s)
    cpus=$(nproc)
    # A little under the total, as slurmd refuses a node that reports less than configured.
    mem_mb=$(awk '/MemTotal/ {printf "%d", $2 / 1024 * 0.9}' /proc/meminfo)
    cat >"$dir/slurm.conf" <<EOF
ClusterName=sgsweep
SlurmctldHost=$host
SlurmctldPort=$(free_port)
SlurmdPort=$(free_port)
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
StateSaveLocation=$dir/state
SlurmdSpoolDir=$dir/spool
SlurmctldPidFile=$dir/slurmctld.pid
SlurmdPidFile=$dir/slurmd.pid
SlurmctldLogFile=$dir/log/slurmctld.log
SlurmdLogFile=$dir/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/filetxt
JobCompLoc=$dir/log/jobcomp.txt
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
ReturnToService=2
MpiDefault=none
SchedulerType=sched/backfill
JobRequeue=1
MaxArraySize=10001
SlurmctldTimeout=30
SlurmdTimeout=60
InactiveLimit=0
KillWait=10
MinJobAge=300
NodeName=$host CPUs=$cpus RealMemory=$mem_mb State=UNKNOWN
PartitionName=debug Nodes=$host Default=YES MaxTime=INFINITE State=UP DefMemPerCPU=1024
EOF
    export SLURM_CONF="$dir/slurm.conf"
    start_munged "$dir"
    slurmctld -f "$SLURM_CONF"
    for _ in $(seq 100); do
        scontrol ping 2>/dev/null | grep -q UP && break
        sleep 0.1
    done
    scontrol ping 2>/dev/null | grep -q UP || die "slurmctld did not come up; see $dir/log/slurmctld.log"
    slurmd -f "$SLURM_CONF"
    for _ in $(seq 200); do
        state=$(sinfo -h -N -o '%T' 2>/dev/null | head -1)
        [ "$state" = idle ] && { echo "SLURM_CONF=$SLURM_CONF"; return 0; }
        sleep 0.1
    done
    die "node $host is not idle (state: ${state:-none}); see $dir/log/slurmd.log"
}

stop_pidfile() {
    local file=$1 pid
    [ -s "$file" ] || return 0
    pid=$(cat "$file")
    kill "$pid" 2>/dev/null || return 0
    for _ in $(seq 100); do
        kill -0 "$pid" 2>/dev/null || return 0
        sleep 0.1
    done
    kill -9 "$pid" 2>/dev/null || true
}

down() {
    local dir=$1
    [ -d "$dir" ] || return 0
    if [ -f "$dir/slurm.conf" ]; then
        # Jobs first, so that no job step outlives the daemons that track it.
        SLURM_CONF="$dir/slurm.conf" scancel --quiet --full --user="$(id -un)" 2>/dev/null || true
    fi
    stop_pidfile "$dir/slurmd.pid"
    stop_pidfile "$dir/slurmctld.pid"
    if [ -f "$dir/munged.ours" ]; then
        stop_pidfile /run/munge/munged.pid
        rm -f "$dir/munged.ours"
    fi
}

case "${1:-}" in
    install) install ;;
    up) [ -n "${2:-}" ] || die "usage: $0 up DIR"; up "$2" ;;
    down) [ -n "${2:-}" ] || die "usage: $0 down DIR"; down "$2" ;;
    *) die "usage: $0 install | up DIR | down DIR" ;;
esac
