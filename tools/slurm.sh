#!/usr/bin/env bash
# A real one-node SLURM cluster on this machine, for SLURM=1 ./run_all.sh and tools/test_slurm.py:
#   tools/slurm.sh start     install slurm-wlm and munge if absent (apt-get, as root), write the config, start
#                            munged, slurmctld and slurmd, wait until sinfo shows the node idle
#   tools/slurm.sh status    the daemons this script started, and sinfo
#   tools/slurm.sh stop      cancel the cluster's jobs, then stop exactly those daemons, by their pid files
# Everything lives in SLURM_STATE_DIR (default /tmp/ppo_ms_slurm): slurm.conf, munge's key and socket, the
# daemons' pid files, logs and spool folders. SLURM's commands (sinfo, sbatch, squeue, scontrol) find the
# config at Debian's default path: start links /etc/slurm/slurm.conf to the state folder's slurm.conf, so
# no SLURM_CONF is needed in any shell; where /etc/slurm/slurm.conf is a real cluster's own file, start
# leaves it alone and stops with a line that says so. There is no accounting database
# (AccountingStorageType=accounting_storage/none): `sacct` says that accounting is disabled; squeue and
# `scontrol show job` (for MinJobAge after a job ends) show the jobs instead. A job gets its --signal before
# its time limit, and SIGTERM then SIGKILL KillWait seconds later when it ends; JobRequeue=1 lets
# `scontrol requeue` put a running job back in the queue. Each start begins with an empty queue
# (slurmctld -c): SLURM=1 ./run_all.sh, submitted again, goes on with the runs that did not finish.
set -euo pipefail
STATE=${SLURM_STATE_DIR:-/tmp/ppo_ms_slurm}
CONF=$STATE/slurm.conf
export SLURM_CONF=$CONF  # this script's own sinfo, squeue and scancel read this cluster's config
LINK=/etc/slurm/slurm.conf
TIMEOUT=${SLURM_START_TIMEOUT:-60}  # seconds start waits for the node to be idle
DAEMONS=(slurmd slurmctld munged)   # stopped in this order, started in the other

say() { echo "slurm.sh: $*"; }
die() { echo "slurm.sh: error: $*" >&2; exit 1; }
# the pid in STATE/<daemon>.pid if that process is that daemon, alive (not a zombie)
running() {
  local pid comm state
  pid=$(cat "$STATE/$1.pid" 2> /dev/null) || return 1
  read -r _ comm state _ < "/proc/$pid/stat" 2> /dev/null || return 1
  [ "$comm" = "($1)" ] && [ "$state" != Z ] && [ "$state" != X ] && echo "$pid"
}

install_packages() {
  if command -v slurmctld > /dev/null && command -v slurmd > /dev/null && command -v sinfo > /dev/null &&
    command -v munged > /dev/null; then
    say "slurm-wlm and munge are installed ($(sinfo -V))"
    return
  fi
  [ "$(id -u)" = 0 ] || die "slurm-wlm or munge is not installed, and installing it needs root"
  say "installing slurm-wlm and munge (apt-get)"
  # policy-rc.d or not, the packages' own services stay off: this script starts its own daemons
  apt-get update -q > "$STATE/apt.log" 2>&1 || die "apt-get update failed, see $STATE/apt.log"
  DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends slurm-wlm munge \
    >> "$STATE/apt.log" 2>&1 || die "apt-get install slurm-wlm munge failed, see $STATE/apt.log"
}

write_config() {
  local host node
  host=$(hostname -s)
  # the node as slurmd sees this machine: CPUs, sockets, cores, threads and RealMemory (MiB)
  node=$(slurmd -C | head -n 1) || die "slurmd -C could not read this machine"
  node=${node/NodeName=* CPUs=/NodeName=$host CPUs=}
  mkdir -p "$STATE/ctld" "$STATE/d" "$STATE/munge"
  chmod 700 "$STATE/munge"
  [ -f "$STATE/munge/munge.key" ] || {
    head -c 1024 /dev/urandom > "$STATE/munge/munge.key"
    chmod 400 "$STATE/munge/munge.key"
  }
  cat > "$CONF" << EOF
# written by tools/slurm.sh start: one node, this machine
ClusterName=ppo_ms
SlurmctldHost=$host
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
AuthInfo=socket=$STATE/munge/munge.socket.2
CredType=cred/munge
StateSaveLocation=$STATE/ctld
SlurmdSpoolDir=$STATE/d
SlurmctldPidFile=$STATE/slurmctld.pid
SlurmdPidFile=$STATE/slurmd.pid
SlurmctldLogFile=$STATE/slurmctld.log
SlurmdLogFile=$STATE/slurmd.log
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
MpiDefault=none
MailProg=/bin/true
ReturnToService=2
JobRequeue=1
KillWait=60
MinJobAge=600
SlurmctldTimeout=30
SlurmdTimeout=60
$node State=UNKNOWN
PartitionName=main Nodes=$host Default=YES MaxTime=INFINITE State=UP
EOF
  say "wrote $CONF ($node)"
  if [ -L "$LINK" ] || [ ! -e "$LINK" ]; then
    mkdir -p "$(dirname "$LINK")"
    ln -sfn "$CONF" "$LINK"
    say "linked $LINK -> $CONF"
  elif [ "$(readlink -f "$LINK")" != "$(readlink -f "$CONF")" ]; then
    die "$LINK is another cluster's config: stop that one, or move the file away"
  fi
}

start() {
  mkdir -p "$STATE"
  if running munged > /dev/null && running slurmctld > /dev/null && running slurmd > /dev/null; then
    say "already running (state in $STATE)"
    return
  fi
  if running munged > /dev/null || running slurmctld > /dev/null || running slurmd > /dev/null; then
    say "partly running: stopping it first"
    stop
  fi
  install_packages
  write_config
  munged --key-file "$STATE/munge/munge.key" --socket "$STATE/munge/munge.socket.2" \
    --pid-file "$STATE/munged.pid" --log-file "$STATE/munged.log" --seed-file "$STATE/munge/munged.seed" \
    --force || die "munged did not start, see $STATE/munged.log"
  say "started munged (pid $(cat "$STATE/munged.pid"))"
  slurmctld -c -f "$CONF" || die "slurmctld did not start, see $STATE/slurmctld.log"
  wait_for slurmctld
  say "started slurmctld (pid $(cat "$STATE/slurmctld.pid"))"
  slurmd -f "$CONF" || die "slurmd did not start, see $STATE/slurmd.log"
  wait_for slurmd
  say "started slurmd (pid $(cat "$STATE/slurmd.pid"))"
  local waited=0 node
  until node=$(sinfo -h -N -o %T 2> /dev/null) && [ "$node" = idle ] && squeue -h > /dev/null 2>&1; do
    if [ "$waited" -ge "$TIMEOUT" ]; then
      die "the node is not idle after $TIMEOUT s (sinfo: '${node:-no answer}'), see $STATE/slurmctld.log" \
        "and $STATE/slurmd.log"
    fi
    sleep 1
    waited=$((waited + 1))
  done
  say "node $(hostname -s) idle after $waited s: sbatch, squeue and sinfo read $LINK"
}

# a daemon forks into the background: wait (10 s at most) for its pid file and process
wait_for() {
  local _
  for _ in $(seq 50); do
    running "$1" > /dev/null && return
    sleep 0.2
  done
  die "$1 did not stay up, see $STATE/$1.log"
}

stop() {
  local daemon pid jobs
  if running slurmctld > /dev/null && jobs=$(squeue -h -o %A 2> /dev/null) && [ -n "$jobs" ]; then
    # shellcheck disable=SC2086  # the job ids, one a word
    scancel $jobs
    for _ in $(seq 90); do  # each job's SIGTERM, and KillWait (60 s) at most, then SIGKILL
      [ -z "$(squeue -h -o %A 2> /dev/null)" ] && break
      sleep 1
    done
    say "cancelled the jobs $(tr '\n' ' ' <<< "$jobs")"
  fi
  for daemon in "${DAEMONS[@]}"; do
    if ! pid=$(running "$daemon"); then
      say "$daemon not running"
      rm -f "$STATE/$daemon.pid"
      continue
    fi
    kill -TERM "$pid"
    for _ in $(seq 100); do  # 20 s, then SIGKILL
      [ -d "/proc/$pid" ] || break
      sleep 0.2
    done
    if [ -d "/proc/$pid" ]; then
      kill -KILL "$pid"
      say "stopped $daemon (pid $pid, SIGKILL after 20 s)"
    else
      say "stopped $daemon (pid $pid)"
    fi
    rm -f "$STATE/$daemon.pid"
  done
  if [ -L "$LINK" ] && [ "$(readlink "$LINK")" = "$CONF" ]; then
    rm -f "$LINK"
    say "removed the link $LINK"
  fi
}

status() {
  local daemon pid down=0
  for daemon in munged slurmctld slurmd; do
    if pid=$(running "$daemon"); then say "$daemon running (pid $pid)"; else say "$daemon not running"; down=1; fi
  done
  [ "$down" = 0 ] && sinfo
  return "$down"
}

case "${1:-}" in
  start) start ;;
  stop) stop ;;
  status) status ;;
  *) echo "usage: tools/slurm.sh start|stop|status (state in SLURM_STATE_DIR, default /tmp/ppo_ms_slurm)" >&2
     exit 2 ;;
esac
