#!/usr/bin/env bash
# Single-node Slurm (Debian/Ubuntu slurm-wlm 22.05 + munge) for automated tests, without systemd.
#
#   .ci/slurm-local.sh up       install (if missing), configure and start munged, slurmctld, slurmd;
#                               wait until the node is idle. Idempotent.
#   .ci/slurm-local.sh down     cancel all jobs, stop the daemons `up` started (pid files);
#                               packages, config and state stay. `down --all` stops them even if
#                               `up` did not start them.
#   .ci/slurm-local.sh status   sinfo + squeue, or "not running".
#
# Needs root and apt-get. Environment knobs:
#   SLURM_LOCAL_TIMEOUT   seconds to wait for the node to become idle (default 60)
#   SLURM_LOCAL_CLEAN=1   start slurmctld with -c (forget saved jobs) when it is not running yet
#   SLURM_LOCAL_MINJOBAGE seconds slurmctld keeps finished jobs visible (default 3600)
#   SLURM_LOCAL_KILLWAIT  seconds between SIGTERM and SIGKILL on cancel/timeout/requeue (default 30)
# See .ci/SLURM-NOTES.md for what was verified and how the pieces behave.
set -euo pipefail

CONF=/etc/slurm/slurm.conf
STATE_DIR=/var/lib/slurm/slurmctld
SPOOL_DIR=/var/lib/slurm/slurmd
LOG_DIR=/var/log/slurm
CTLD_PID=/run/slurmctld.pid
SLURMD_PID=/run/slurmd.pid
MUNGE_SOCK_DIR=/run/munge
MUNGE_PID=$MUNGE_SOCK_DIR/munged.pid
MUNGE_KEY=/etc/munge/munge.key
MARK_DIR=/run/slurm-local          # markers: which daemons this script started
TIMEOUT=${SLURM_LOCAL_TIMEOUT:-60}
MINJOBAGE=${SLURM_LOCAL_MINJOBAGE:-3600}
KILLWAIT=${SLURM_LOCAL_KILLWAIT:-30}
PKGS=(slurmctld slurmd slurm-client munge)

say()  { printf 'slurm-local: %s\n' "$*"; }
die()  { printf 'slurm-local: ERROR: %s\n' "$*" >&2; exit 1; }

need_root() {
    [ "$(id -u)" -eq 0 ] || die "must run as root (uid is $(id -u)): it installs packages, writes $CONF and starts system daemons"
}

# pid_alive PIDFILE COMM -> prints the pid and succeeds if the file names a live process called COMM
pid_alive() {
    local f=$1 comm=$2 pid
    [ -r "$f" ] || return 1
    pid=$(tr -dc '0-9' <"$f")
    [ -n "$pid" ] && [ -r "/proc/$pid/comm" ] || return 1
    [ "$(cat "/proc/$pid/comm")" = "$comm" ] || return 1
    echo "$pid"
}

tail_log() { [ -r "$1" ] && { echo "---- last lines of $1:" >&2; tail -n "${2:-15}" "$1" >&2; }; return 0; }

# ---------------------------------------------------------------- install
install_pkgs() {
    local missing=() p st
    for p in "${PKGS[@]}"; do
        st=$(dpkg-query -W -f='${Status}' "$p" 2>/dev/null || true)
        [ "$st" = "install ok installed" ] || missing+=("$p")
    done
    if [ ${#missing[@]} -eq 0 ]; then
        say "packages already installed ($(dpkg-query -W -f='${Version}' slurmctld), munge $(dpkg-query -W -f='${Version}' munge))"
        return
    fi
    command -v apt-get >/dev/null || die "packages missing (${missing[*]}) and apt-get is not available: install slurm-wlm and munge by hand"
    say "installing slurm-wlm munge (missing: ${missing[*]})"
    # Keep maintainer scripts from starting the daemons (no systemd here; we start them below).
    local own_policy=0
    if [ ! -e /usr/sbin/policy-rc.d ]; then
        printf '#!/bin/sh\nexit 101\n' >/usr/sbin/policy-rc.d && chmod 755 /usr/sbin/policy-rc.d && own_policy=1
    fi
    local rc=0 log
    log=$(mktemp)
    export DEBIAN_FRONTEND=noninteractive
    local apt=(apt-get install -y -q --no-install-recommends -o Dpkg::Options::=--force-confold slurm-wlm munge)
    if ! "${apt[@]}" >"$log" 2>&1; then
        say "apt-get install failed; running apt-get update and retrying"
        if apt-get update -q >>"$log" 2>&1; then "${apt[@]}" >>"$log" 2>&1 || rc=$?; else rc=$?; fi
    fi
    if [ $own_policy -eq 1 ]; then rm -f /usr/sbin/policy-rc.d; fi
    if [ $rc -ne 0 ]; then
        tail -n 20 "$log" >&2; rm -f "$log"
        die "apt-get install slurm-wlm munge failed (rc=$rc; no network/apt sources?)"
    fi
    rm -f "$log"
    say "installed slurmctld $(dpkg-query -W -f='${Version}' slurmctld), munge $(dpkg-query -W -f='${Version}' munge)"
}

# ---------------------------------------------------------------- munge
start_munge() {
    id munge >/dev/null 2>&1 || die "user 'munge' does not exist (broken munge package install?)"
    install -d -o munge -g munge -m 0700 /etc/munge
    if [ ! -s "$MUNGE_KEY" ]; then
        if command -v mungekey >/dev/null; then
            mungekey --create --keyfile="$MUNGE_KEY" || die "mungekey --create failed"
        else
            dd if=/dev/urandom of="$MUNGE_KEY" bs=1024 count=1 status=none || die "could not write $MUNGE_KEY"
        fi
        say "created munge key $MUNGE_KEY"
    fi
    chown munge:munge "$MUNGE_KEY"; chmod 0400 "$MUNGE_KEY"
    install -d -o munge -g munge -m 0755 "$MUNGE_SOCK_DIR"
    install -d -o munge -g munge -m 0700 /var/lib/munge /var/log/munge
    local pid
    if pid=$(pid_alive "$MUNGE_PID" munged); then
        say "munged already running (pid $pid)"
    else
        # munged refuses to start if it finds a stale socket lock; clear leftovers of a dead munged.
        rm -f "$MUNGE_SOCK_DIR"/munge.socket.2 "$MUNGE_SOCK_DIR"/munge.socket.2.lock "$MUNGE_PID"
        runuser -u munge -- /usr/sbin/munged || { tail_log /var/log/munge/munged.log; die "munged failed to start"; }
        pid=$(pid_alive "$MUNGE_PID" munged) || die "munged exited right after start (see /var/log/munge/munged.log)"
        touch "$MARK_DIR/munged"
        say "started munged (pid $pid)"
    fi
    munge -n </dev/null | unmunge >/dev/null 2>&1 || { tail_log /var/log/munge/munged.log; die "munge self-test (munge -n | unmunge) failed"; }
}

# ---------------------------------------------------------------- config
write_conf() {
    local host cpus memkb mem new
    host=$(hostname -s)
    cpus=$(nproc)
    memkb=$(awk '/^MemTotal:/ {print $2}' /proc/meminfo)
    mem=$(( memkb / 1024 * 90 / 100 ))      # MiB, 10% below total: slurmd drains a node that has less than configured
    getent hosts "$host" >/dev/null || die "hostname '$host' does not resolve (add '127.0.0.1 $host' to /etc/hosts)"
    install -d -m 0755 /etc/slurm "$LOG_DIR" /var/lib/slurm
    install -d -m 0700 "$STATE_DIR"
    install -d -m 0755 "$SPOOL_DIR"
    # Unquoted heredoc: $vars expand -- and so would backticks/$( ), keep those out of comments.
    new=$(cat <<EOF
# Written by .ci/slurm-local.sh -- single-node test cluster, no cgroups, no slurmdbd.
ClusterName=local
SlurmctldHost=$host
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
MpiDefault=none
MailProg=/bin/true
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
SchedulerType=sched/backfill
ReturnToService=2
StateSaveLocation=$STATE_DIR
SlurmdSpoolDir=$SPOOL_DIR
SlurmctldPidFile=$CTLD_PID
SlurmdPidFile=$SLURMD_PID
SlurmctldLogFile=$LOG_DIR/slurmctld.log
SlurmdLogFile=$LOG_DIR/slurmd.log
SlurmctldDebug=info
SlurmdDebug=info
# No slurmdbd: plain sacct answers "Slurm accounting storage is disabled". jobcomp/filetxt appends
# one line per finished run (JobId, JobState, ExitCode, ...) to JobCompLoc; read it with "sacct -c".
AccountingStorageType=accounting_storage/none
JobAcctGatherType=jobacct_gather/none
JobCompType=jobcomp/filetxt
JobCompLoc=$LOG_DIR/jobcomp.log
# Finished jobs stay visible in squeue/scontrol for MinJobAge seconds.
MinJobAge=$MINJOBAGE
KillWait=$KILLWAIT
InactiveLimit=0
SlurmctldTimeout=30
SlurmdTimeout=60
NodeName=$host CPUs=$cpus RealMemory=$mem State=UNKNOWN
PartitionName=debug Nodes=$host Default=YES MaxTime=INFINITE State=UP
EOF
)
    CONF_CHANGED=0
    if [ -f "$CONF" ] && [ "$(cat "$CONF")" = "$new" ]; then
        say "$CONF unchanged (node $host, CPUs=$cpus, RealMemory=${mem}M)"
    else
        if [ -f "$CONF" ] && ! head -n1 "$CONF" | grep -q 'slurm-local.sh'; then
            cp -p "$CONF" "$CONF.bak.$(date +%s)"; say "backed up existing $CONF"
        fi
        printf '%s\n' "$new" >"$CONF"
        chmod 0644 "$CONF"
        CONF_CHANGED=1
        say "wrote $CONF (node $host, CPUs=$cpus, RealMemory=${mem}M, partition debug)"
    fi
}

# ---------------------------------------------------------------- daemons
start_slurm() {
    local pid
    if pid=$(pid_alive "$CTLD_PID" slurmctld); then
        if [ "$CONF_CHANGED" = 1 ]; then
            say "config changed: scontrol reconfigure"
            scontrol reconfigure || die "scontrol reconfigure failed"
        else
            say "slurmctld already running (pid $pid)"
        fi
    else
        local opts=()
        if [ "${SLURM_LOCAL_CLEAN:-0}" = 1 ]; then opts=(-c); say "starting slurmctld with -c (saved jobs discarded)"; fi
        slurmctld "${opts[@]}" || { tail_log "$LOG_DIR/slurmctld.log"; die "slurmctld failed to start"; }
        sleep 0.5
        pid=$(pid_alive "$CTLD_PID" slurmctld) || { tail_log "$LOG_DIR/slurmctld.log"; die "slurmctld exited right after start"; }
        touch "$MARK_DIR/slurmctld"
        say "started slurmctld (pid $pid)"
    fi
    if pid=$(pid_alive "$SLURMD_PID" slurmd); then
        say "slurmd already running (pid $pid)"
        if [ "$CONF_CHANGED" = 1 ]; then kill -HUP "$pid" 2>/dev/null || true; fi
    else
        slurmd || { tail_log "$LOG_DIR/slurmd.log"; die "slurmd failed to start"; }
        sleep 0.5
        pid=$(pid_alive "$SLURMD_PID" slurmd) || { tail_log "$LOG_DIR/slurmd.log"; die "slurmd exited right after start"; }
        touch "$MARK_DIR/slurmd"
        say "started slurmd (pid $pid)"
    fi
}

wait_idle() {
    local host state="" i resumed=0
    host=$(hostname -s)
    for ((i = 0; i < TIMEOUT * 2; i++)); do
        state=$(sinfo -h -N -n "$host" -o '%T' 2>/dev/null | head -n1 || true)
        case "$state" in
            idle|mixed|allocated|completing)
                say "node $host is $state after $((i / 2))s"; sinfo; return 0 ;;
            drained*|draining*|down*|fail*)
                # a node drained/downed by an earlier run (e.g. another config) stays so: resume it once
                if [ $resumed -eq 0 ] && [ $i -ge 4 ]; then
                    say "node is '$state' ($(sinfo -h -N -n "$host" -o '%E')), resuming it"
                    scontrol update NodeName="$host" State=RESUME || true; resumed=1
                fi ;;
        esac
        sleep 0.5
    done
    tail_log "$LOG_DIR/slurmctld.log"; tail_log "$LOG_DIR/slurmd.log"
    die "node $host not idle after ${TIMEOUT}s (last sinfo state: '${state:-no answer from slurmctld}')"
}

cmd_up() {
    local t0=$SECONDS
    need_root
    mkdir -p "$MARK_DIR"
    install_pkgs
    start_munge
    write_conf
    start_slurm
    wait_idle
    say "up in $((SECONDS - t0))s"
}

# ---------------------------------------------------------------- down
stop_one() { # NAME PIDFILE
    local name=$1 f=$2 pid i
    if ! pid=$(pid_alive "$f" "$name"); then
        rm -f "$MARK_DIR/$name"; say "$name not running"; return 0
    fi
    if [ ! -e "$MARK_DIR/$name" ] && [ "${ALL:-0}" != 1 ]; then
        say "$name (pid $pid) was not started by this script: left running (use 'down --all')"; return 0
    fi
    kill -TERM "$pid" 2>/dev/null || true
    for ((i = 0; i < 40; i++)); do kill -0 "$pid" 2>/dev/null || break; sleep 0.25; done
    if kill -0 "$pid" 2>/dev/null; then
        say "$name (pid $pid) ignored SIGTERM for 10s: SIGKILL"; kill -KILL "$pid" 2>/dev/null || true
    fi
    rm -f "$MARK_DIR/$name"
    say "stopped $name (pid $pid)"
}

cmd_down() {
    need_root
    if [ "${1:-}" = "--all" ]; then ALL=1; fi
    mkdir -p "$MARK_DIR"
    # Jobs are not stopped by killing slurmd (slurmstepd keeps running): cancel them first.
    if pid_alive "$CTLD_PID" slurmctld >/dev/null && [ -n "$(squeue -h -o %i 2>/dev/null)" ]; then
        say "cancelling all jobs"
        scancel --quiet $(squeue -h -o %A) 2>/dev/null || true
        local i
        for ((i = 0; i < (KILLWAIT + 15) * 2; i++)); do
            [ -z "$(squeue -h -t PD,R,CG,S,CF,RQ,RS,SO -o %i 2>/dev/null)" ] && break
            sleep 0.5
        done
    fi
    stop_one slurmd "$SLURMD_PID"
    stop_one slurmctld "$CTLD_PID"
    stop_one munged "$MUNGE_PID"
}

cmd_status() {
    if pid_alive "$CTLD_PID" slurmctld >/dev/null; then
        sinfo && squeue
    else
        echo "slurm is not running (no live slurmctld from $CTLD_PID)"
        pid_alive "$SLURMD_PID" slurmd >/dev/null && echo "(slurmd is running)"
        pid_alive "$MUNGE_PID" munged >/dev/null && echo "(munged is running)"
        return 3
    fi
}

case "${1:-}" in
    up) cmd_up ;;
    down) shift; cmd_down "$@" ;;
    status) cmd_status ;;
    *) echo "usage: $0 up|down [--all]|status" >&2; exit 2 ;;
esac
