#!/usr/bin/env bash
# One task of SLURM=1 ./run_all.sh: line $SLURM_ARRAY_TASK_ID (1 in a job that is no array) of the file
# given, run by bash in the repository, as ./run_all.sh runs its lines here. sbatch runs a copy of this
# script, so it reads nothing beside itself.
# A requeued task runs its line again, and the line goes on where the run stopped (resume.pt). Exit status:
# the line's; but a line stopped by this job's own --signal (SIGTERM before the time limit: ppo_ms.py
# finishes its iteration, saves and exits 130) puts the task back in the queue (scontrol requeue) and exits
# 0, so that the phase-2 tasks waiting on it (afterok) still start once it has finished. A SIGTERM of SLURM's
# own (scontrol requeue, preemption, scancel) is left to SLURM: the job is then no longer RUNNING.
set -uo pipefail
lines=$1
n=${SLURM_ARRAY_TASK_ID:-1}
task=${SLURM_ARRAY_JOB_ID:+${SLURM_ARRAY_JOB_ID}_$n}
task=${task:-$SLURM_JOB_ID}
line=$(sed -n "${n}p" "$lines")
if [ -z "$line" ]; then
  echo "slurm_task.sh: error: $lines has no line $n" >&2
  exit 2
fi
echo "slurm_task.sh: job $task, try $((${SLURM_RESTART_COUNT:-0} + 1)), on $(hostname -s) at $(date '+%F %T')"
echo "slurm_task.sh: line $n of $lines: $line"
# The line runs in a process group of its own, which the SIGTERM is passed on to; the line's shell waits
# for ppo_ms.py to save (`trap : TERM`) and then ends with its exit status
term=0 child=""
trap 'term=1; [ -z "$child" ] || kill -TERM -- "-$child" 2> /dev/null' TERM
setsid bash -c "trap : TERM; $line" &
child=$!
while wait "$child"; rc=$?; kill -0 "$child" 2> /dev/null; do :; done  # a trap ends wait early: wait again
if [ "$rc" != 0 ] && [ "$term" = 1 ] && [ "$(squeue -h -j "$task" -o %T 2> /dev/null)" = RUNNING ]; then
  echo "slurm_task.sh: stopped by SIGTERM before the time limit (exit $rc): requeued, the run goes on" \
    "from its resume.pt at $(date '+%F %T')"
  scontrol requeue "$task" && exit 0
  echo "slurm_task.sh: error: scontrol requeue $task failed: requeue it by hand" >&2
fi
echo "slurm_task.sh: exit $rc at $(date '+%F %T')"
exit "$rc"
