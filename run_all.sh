#!/usr/bin/env bash
# Re-run the paper's study (Sec. 5-8): PPO first, then PPO_MS with threshold_MS from PPO's best
# return (Eq. 5.1), every agent noise-tested (Sec. 7), then report.py draws the tables and figures.
# Settings are environment variables; a run whose summary.json and eval.json exist is skipped, and an
# interrupted one (its resume.pt) goes on where it stopped.
#   QUICK=1 ./run_all.sh          the whole pipeline on a tiny budget (a few minutes)
#   DRY_RUN=1 ./run_all.sh        print one command per line, run nothing
# The full 10-seed study:
#   ENVS="Hopper-v4 HalfCheetah-v4 BipedalWalker-v3 Ant-v4" SEEDS=10 DYNAMIC_SEEDS=5 TOTAL_TIMESTEPS=1000000 \
#     EVAL_EPISODES=100 JOBS=2 RESULTS=results/1m RECORDS=results/1m/runs ./run_all.sh
# The paper's budget (5M steps, 500-episode test), with the trained agents kept:
#   ENVS="Hopper-v4 Ant-v4 BipedalWalker-v3 HalfCheetah-v4" SEEDS=5 DYNAMIC_SEEDS=5 TOTAL_TIMESTEPS=5000000 \
#     EVAL_EPISODES=500 JOBS=2 OUT=runs_5m RESULTS=results/5m RECORDS=results/5m/runs RECORD_AGENT=1 \
#     ./run_all.sh
# A run that fails is named, with its log, at the end, and the script exits 1; a PPO_MS run whose PPO
# threshold run did not finish does not start.
set -euo pipefail
cd "$(dirname "$0")"
PY=${PY:-python}
if [ "${QUICK:-0}" = 1 ]; then
  : "${ENVS:=Hopper-v4 BipedalWalker-v3}" "${SEEDS:=1}" "${TOTAL_TIMESTEPS:=2048}" "${EVAL_EPISODES:=3}"
  EXTRA="${EXTRA:-} --num-steps 512 --num-minibatches 8 --update-epochs 2"
fi
ENVS=${ENVS:-"BipedalWalker-v3 Ant-v4 Hopper-v4 HalfCheetah-v4"}
SEEDS=${SEEDS:-3}
# the seeds themselves (the factor study's tuning seeds: SEED_LIST="101 102 103"); SEEDS=N gives 1..N
SEED_LIST=${SEED_LIST:-$(seq 1 "$SEEDS")}
TOTAL_TIMESTEPS=${TOTAL_TIMESTEPS:-5000000}
JOBS=${JOBS:-$(nproc)}
PRESETS=${PRESETS:-standard}
# learned: --std-mode learned (a learned log-std, no preset), its runs named <env>__<method>__learned__s<seed>
STD_MODE=${STD_MODE:-fixed}
SWEEP=${SWEEP:-0}                    # 1: the factor sweep of Fig. 3 on SWEEP_ENVS
SWEEP_ENVS=${SWEEP_ENVS:-Hopper-v4}
# the sweep's factors, Fig. 3's [0, 1) in steps of 0.05 unless given (the ppo_ms runs are factor 0.8)
FACTORS=${FACTORS:-"0.00 0.05 0.10 0.15 0.20 0.25 0.30 0.35 0.40 0.45 0.50 0.55 0.60 0.65 0.70 0.75 0.80 0.85
  0.90 0.95"}
FACTORS=$(echo $FACTORS)
QUESTIONS=${QUESTIONS:-0}            # 1: selected vs mixture, dynamic threshold, weak base, on Hopper-v4
THRESHOLD_FROM=${THRESHOLD_FROM:-seed}  # PPO_MS threshold from: seed, its own seed's PPO run; all, all seeds
DYNAMIC_SEEDS=${DYNAMIC_SEEDS:-0}    # K: also PPO_MS with the dynamic threshold, seeds 1..K, on every env
EVAL_EPISODES=${EVAL_EPISODES:-500}
OUT=${OUT:-runs}
RESULTS=${RESULTS:-${OUT}_report}  # tables and figures (a study page folder: RESULTS=results/<study>)
RECORDS=${RECORDS:-}                 # a folder: each finished run's small records go to RECORDS/<run>/
RECORD_AGENT=${RECORD_AGENT:-0}      # 1: the records also keep the trained agent, agent.pt (about 100 KB)
EVAL_BEST=${EVAL_BEST:-0}            # 1: --save-best, and the noisy test of agent_best.pt too (eval_best.*)
EVAL_CLEAN=${EVAL_CLEAN:-0}          # 1: also the clean test of the final agent (--eval-noise none: eval_clean.*)
# a folder of the factor sweep's tuning records: PPO_MS runs as ppo_ms_tuned, with the factor report.py
# picks there per env (refused until every one of TUNED_FACTORS has TUNED_SEEDS runs), instead of ppo_ms
TUNED_FROM=${TUNED_FROM:-}
TUNED_SEEDS=${TUNED_SEEDS:-3}
TUNED_FACTORS=${TUNED_FACTORS:-"0.00 0.20 0.40 0.60 0.70 0.80 0.90 0.95"}
PRIMARY=${PRIMARY:-$([ -n "$TUNED_FROM" ] && echo ppo_ms_tuned || echo ppo_ms)}  # report.py --primary
EXTRA=${EXTRA:-}                     # flags added to every run
WEAK="--num-steps 4000 --num-minibatches 1 --update-epochs 80 --gae-lambda 1.0 --no-norm-obs --no-norm-reward"
case "$THRESHOLD_FROM" in
  seed | all) ;;
  *) echo "error: THRESHOLD_FROM must be seed or all, not '$THRESHOLD_FROM'" >&2; exit 2 ;;
esac
case "$STD_MODE" in
  fixed) ;;
  learned) PRESETS=learned ;;  # the learned runs' "preset", in their names and report.py's groups
  *) echo "error: STD_MODE must be fixed or learned, not '$STD_MODE'" >&2; exit 2 ;;
esac

echo "run_all.sh: ENVS='$ENVS' SEEDS=$SEEDS TOTAL_TIMESTEPS=$TOTAL_TIMESTEPS JOBS=$JOBS PRESETS='$PRESETS' STD_MODE=$STD_MODE" \
     "SWEEP=$SWEEP QUESTIONS=$QUESTIONS THRESHOLD_FROM=$THRESHOLD_FROM DYNAMIC_SEEDS=$DYNAMIC_SEEDS" \
     "EVAL_EPISODES=$EVAL_EPISODES OUT=$OUT RESULTS=$RESULTS RECORDS='$RECORDS' RECORD_AGENT=$RECORD_AGENT" \
     "EVAL_BEST=$EVAL_BEST EVAL_CLEAN=$EVAL_CLEAN SEED_LIST='$(echo $SEED_LIST)' FACTORS='$FACTORS' TUNED_FROM='$TUNED_FROM'" \
     "TUNED_SEEDS=$TUNED_SEEDS TUNED_FACTORS='$TUNED_FACTORS' PRIMARY=$PRIMARY EXTRA='$EXTRA'" >&2
if { [ "$EVAL_BEST" = 1 ] || [ "$EVAL_CLEAN" = 1 ]; } && [ "$EVAL_EPISODES" = 0 ]; then
  echo "error: EVAL_BEST=1 and EVAL_CLEAN=1 need EVAL_EPISODES > 0" >&2; exit 2
fi

# The files of a finished run: training's, and the noisy test's unless EVAL_EPISODES=0
if [ "$EVAL_EPISODES" = 0 ]; then FILES=(summary.json progress.csv); else
  FILES=(summary.json progress.csv eval.json eval.csv); fi
if [ "$RECORD_AGENT" = 1 ]; then FILES+=(agent.pt); fi
if [ "$EVAL_BEST" = 1 ]; then FILES+=(eval_best.json eval_best.csv); fi
if [ "$EVAL_CLEAN" = 1 ]; then FILES+=(eval_clean.json eval_clean.csv); fi
finished() { [ -f "$OUT/$1/summary.json" ] && { [ "$EVAL_EPISODES" = 0 ] || [ -f "$OUT/$1/eval.json" ]; } &&
  { [ "$EVAL_BEST" = 0 ] || [ -f "$OUT/$1/eval_best.json" ]; } &&
  { [ "$EVAL_CLEAN" = 0 ] || [ -f "$OUT/$1/eval_clean.json" ]; }; }

# one job: <env> <preset> <seed> <method name> <base method or -> [flags...]; skipped when already done.
# With a base method, --ppo-best-return is read first (Eq. 5.1): from the base's run of the same seed, or
# with THRESHOLD_FROM=all from all SEEDS base runs; if a base run did not finish, the run does not start.
job() {
  local env=$1 preset=$2 seed=$3 method=$4 base=$5; shift 5
  local name="${env}__${method}__${preset}__s${seed}" threshold="" run line
  run="$PY ppo_ms.py --env-id $env --seed $seed --total-timesteps $TOTAL_TIMESTEPS"
  if [ "$preset" = learned ]; then run+=" --std-mode learned"; else run+=" --std-preset $preset"; fi
  run+=" --exp-name $method --run-name $name --output-dir $OUT --eval-episodes $EVAL_EPISODES --no-progress"
  run+=" $EXTRA $*"
  if [ "$EVAL_BEST" = 1 ]; then run+=" --save-best"; fi
  if [ "$method" = ppo_ms_tuned ]; then  # the factor, picked on the tuning records
    threshold="f=\$($PY tools/report.py pick-factor --runs $TUNED_FROM --env-id $env --preset $preset"
    threshold+=" --expect-seeds $TUNED_SEEDS --expect-factors $(echo $TUNED_FACTORS | tr ' ' ,)"
    threshold+=" 2> $OUT/$name.log) && "
  fi
  if [ "$base" != - ]; then
    threshold+="t=\$($PY tools/report.py best-return --runs $OUT --env-id $env --preset $preset --exp-name $base"
    if [ "$THRESHOLD_FROM" = seed ]; then threshold+=" --seed $seed"
    else threshold+=" --expect-seeds $SEEDS"; fi
    threshold+=" 2> $OUT/$name.log) && "
    run+=' --ppo-best-return $t'
  fi
  line="test -f $OUT/$name/summary.json"
  if [ "$EVAL_EPISODES" != 0 ]; then line+=" -a -f $OUT/$name/eval.json"; fi
  # Not finished: an interrupted run (its resume.pt) goes on; a trained run whose test is missing gets its
  # test; any other folder trains again from step 0
  local untested="$PY ppo_ms.py --eval-only --checkpoint $OUT/$name --eval-episodes $EVAL_EPISODES"
  untested+=" --output-dir $OUT --run-name $name $EXTRA >> $OUT/$name.log 2>&1"
  local todo="if [ -f $OUT/$name/resume.pt ]; then"
  todo+=" $PY ppo_ms.py --resume $OUT/$name --no-progress >> $OUT/$name.log 2>&1;"
  if [ "$EVAL_EPISODES" != 0 ]; then
    todo+=" elif grep -qs '\"interrupted\": false' $OUT/$name/summary.json; then $untested;"
  fi
  todo+=" else $threshold$run --overwrite > $OUT/$name.log 2>&1; fi"
  # each line makes OUT itself, so that it also runs alone (a fresh clone, GNU parallel, a cluster node)
  line="mkdir -p $OUT && { $line || { $todo; }; }"
  if [ "$EVAL_BEST" = 1 ]; then  # the early-stopped agent's test, in OUT/<run>/best/, then beside eval.json
    local best="$PY ppo_ms.py --eval-only --checkpoint $OUT/$name/agent_best.pt"
    best+=" --eval-episodes $EVAL_EPISODES --output-dir $OUT/$name --run-name best $EXTRA"
    best+=" >> $OUT/$name.log 2>&1"
    best+=" && mv $OUT/$name/best/eval.json $OUT/$name/eval_best.json"
    best+=" && mv $OUT/$name/best/eval.csv $OUT/$name/eval_best.csv"
    line+=" && { test -f $OUT/$name/eval_best.json || { $best; }; }"
  fi
  if [ "$EVAL_CLEAN" = 1 ]; then  # the final agent on clean states, beside eval.json
    local clean="$PY ppo_ms.py --eval-only --checkpoint $OUT/$name --eval-noise none"
    clean+=" --eval-episodes $EVAL_EPISODES --output-dir $OUT --run-name $name $EXTRA >> $OUT/$name.log 2>&1"
    line+=" && { test -f $OUT/$name/eval_clean.json || { $clean; }; }"
  fi
  if [ -n "$RECORDS" ]; then
    local files; files=$(IFS=,; echo "${FILES[*]}")
    line+=" && mkdir -p $RECORDS/$name && cp $OUT/$name/{$files} $RECORDS/$name/"
  fi
  echo "$line"
}

ppo_phase() {
  for preset in $PRESETS; do for env in $ENVS; do for seed in $SEED_LIST; do
    job "$env" "$preset" "$seed" ppo - --no-ms
    if [ "$QUESTIONS" = 1 ] && [ "$env" = Hopper-v4 ]; then
      job "$env" "$preset" "$seed" ppo_weak - --no-ms $WEAK
    fi
  done; done; done
}
ms_phase() {
  for preset in $PRESETS; do for env in $ENVS; do for seed in $SEED_LIST; do
    if [ -n "$TUNED_FROM" ]; then job "$env" "$preset" "$seed" ppo_ms_tuned ppo --ms-threshold-factor '$f'
    else job "$env" "$preset" "$seed" ppo_ms ppo; fi
    if [ "$QUESTIONS" = 1 ] && [ "$env" = Hopper-v4 ]; then
      job "$env" "$preset" "$seed" ppo_ms_selected ppo --behavior-logprob selected
      job "$env" "$preset" "$seed" ppo_ms_dynamic - --ms-threshold-mode dynamic
      job "$env" "$preset" "$seed" ppo_ms_weak ppo_weak $WEAK
    fi
    if [ "$SWEEP" = 1 ] && [[ " $SWEEP_ENVS " == *" $env "* ]]; then
      for f in $FACTORS; do
        job "$env" "$preset" "$seed" "ppo_ms_f$f" ppo --ms-threshold-factor "$f"
      done
    fi
  done; done; done
  for preset in $PRESETS; do for env in $ENVS; do for seed in $(seq 1 "$DYNAMIC_SEEDS"); do
    # Hopper's question runs already hold the dynamic threshold's seeds 1..SEEDS
    if [ "$QUESTIONS" = 1 ] && [ "$env" = Hopper-v4 ] && [ "$seed" -le "$SEEDS" ]; then continue; fi
    job "$env" "$preset" "$seed" ppo_ms_dynamic - --ms-threshold-mode dynamic
  done; done; done
}
report=("$PY" tools/report.py --runs "$OUT" --out "$RESULTS" --primary "$PRIMARY" --expect-seeds "$SEEDS")
if [ "$DYNAMIC_SEEDS" -gt 0 ]; then report+=(--expect-seeds "ppo_ms_dynamic=$DYNAMIC_SEEDS"); fi

if [ "${DRY_RUN:-0}" = 1 ]; then
  echo "# phase 1 (PPO); run it to the end before phase 2, whose thresholds read its results"
  ppo_phase
  echo "# phase 2 (PPO_MS)"
  ms_phase
  echo "${report[*]}"
  exit 0
fi
mkdir -p "$OUT"
# On a new machine the committed records stand for their runs: copied to OUT, they count as finished
if [ -n "$RECORDS" ] && [ -d "$RECORDS" ]; then
  for record in "$RECORDS"/*/; do
    [ -d "$record" ] && [ ! -e "$OUT/$(basename "$record")" ] && cp -r "$record" "$OUT/"
  done
fi

# SLURM=1: the same lines, submitted to SLURM and run nowhere here. Each phase's lines go to
# OUT_slurm/<phase>.lines (beside OUT, as report.py takes every folder in OUT for a run), with the tasks'
# logs, and tools/slurm_task.sh runs line $SLURM_ARRAY_TASK_ID of them. Phase 1 is one array. Phase 2 is
# another, whose task starts once the PPO tasks its threshold reads from have succeeded (afterok on those
# tasks, set task by task while the array is held; a task whose PPO run failed never runs and is
# cancelled, --kill-on-invalid-dep). The report is one job after both, whatever they gave (afterany).
# Partition, account, time and memory come from sbatch's own SBATCH_PARTITION, SBATCH_ACCOUNT,
# SBATCH_TIMELIMIT and SBATCH_MEM_PER_CPU (or SBATCH_MEM_PER_NODE). A task gets SIGTERM 120 s before its
# time limit (ppo_ms.py saves and exits 130; slurm_task.sh requeues the task), and a requeued task goes on
# from its run's resume.pt.
slurm_submit() {
  local dir=${OUT}_slurm line n1 n2 p1 p2 rep i k call pattern deps names=() words=()
  local -A flag
  if ! command -v sbatch > /dev/null; then
    echo "error: SLURM=1 submits with sbatch, and there is none here (tools/slurm.sh start makes a cluster)" >&2
    exit 2
  fi
  mkdir -p "$dir"
  # every job is marked with the study's OUT: a second submission while the first's jobs are queued would
  # run the same runs twice at once, in the same folders
  local mark="run_all.sh OUT=$(cd "$OUT" && pwd)"
  if squeue -h -u "$(id -un)" -o %k | grep -q -x -F -e "$mark"; then
    echo "error: jobs of an earlier SLURM=1 submission into $OUT are still queued (squeue -u $(id -un)" \
      "-o '%i %j %T %k'): wait for them, or scancel them" >&2
    exit 2
  fi
  local sbatch=(sbatch --parsable --requeue --open-mode=append --signal=B:TERM@120 --cpus-per-task=1
    --chdir "$PWD" --comment "$mark")
  ppo_phase > "$dir/phase1.lines"
  ms_phase > "$dir/phase2.lines"
  printf '%q ' "${report[@]}" > "$dir/report.lines"
  echo >> "$dir/report.lines"
  n1=$(wc -l < "$dir/phase1.lines")
  n2=$(wc -l < "$dir/phase2.lines")
  while read -r line; do  # phase 1's run names, task by task
    names+=("$(echo "$line" | grep -o -e '--run-name [^ ]*__[^ ]*' | head -n 1 | cut -d ' ' -f 2)")
  done < "$dir/phase1.lines"
  p1=$("${sbatch[@]}" --job-name ppo_ms_phase1 --array "1-$n1" --output "$dir/phase1_%A_%a.log" \
    tools/slurm_task.sh "$dir/phase1.lines")
  p1=${p1%%;*}
  echo "run_all.sh: phase 1: job $p1, $n1 tasks (task ${p1}_i runs line i of $dir/phase1.lines)," \
    "logs $dir/phase1_${p1}_<i>.log" >&2
  rep=$p1
  if [ "$n2" -gt 0 ]; then
    p2=$("${sbatch[@]}" --job-name ppo_ms_phase2 --array "1-$n2" --output "$dir/phase2_%A_%a.log" --hold \
      --kill-on-invalid-dep=yes tools/slurm_task.sh "$dir/phase2.lines")
    p2=${p2%%;*}
    i=0
    while read -r line; do
      i=$((i + 1))
      # the PPO runs the threshold reads: best-return --env-id E --preset P --exp-name B, with --seed S
      # their run E__B__P__sS, else (THRESHOLD_FROM=all) every seed's
      call=$(echo "$line" | grep -o -e 'best-return [^)]*') || continue
      read -ra words <<< "$call"
      flag=()
      for ((k = 1; k + 1 < ${#words[@]}; k++)); do flag[${words[k]}]=${words[k + 1]}; done
      pattern="${flag[--env-id]}__${flag[--exp-name]}__${flag[--preset]}__s${flag[--seed]:-*}"
      deps=""
      for k in "${!names[@]}"; do
        # shellcheck disable=SC2053  # a glob: with THRESHOLD_FROM=all, every seed
        if [[ ${names[k]} == $pattern ]]; then deps+=":${p1}_$((k + 1))"; fi
      done
      if [ -n "$deps" ]; then scontrol update "JobId=${p2}_$i" "Dependency=afterok$deps"; fi
    done < "$dir/phase2.lines"
    scontrol release "$p2"
    echo "run_all.sh: phase 2: job $p2, $n2 tasks (task ${p2}_i runs line i of $dir/phase2.lines), each" \
      "once the PPO tasks its threshold reads from have succeeded (afterok)," \
      "logs $dir/phase2_${p2}_<i>.log" >&2
    rep+=":$p2"
  fi
  rep=$("${sbatch[@]}" --job-name ppo_ms_report --dependency "afterany:$rep" --output "$dir/report_%j.log" \
    tools/slurm_task.sh "$dir/report.lines")
  rep=${rep%%;*}
  echo "run_all.sh: report: job $rep after both phases (afterany), log $dir/report_$rep.log;" \
    "results in $RESULTS/" >&2
  echo "run_all.sh: watch: squeue -u $(id -un); scontrol show job <job>; sacct -j $p1 (where SLURM keeps" \
    "accounting); a run's own log is $OUT/<run>.log. scontrol requeue <job>_<i> runs a task again, from" \
    "its resume.pt; SLURM=1 ./run_all.sh again submits anew, and skips the finished runs" >&2
}
if [ "${SLURM:-0}" = 1 ]; then
  slurm_submit
  exit 0
fi
failed=()
# run one phase's lines, JOBS at a time; then every run of the phase that did not finish has failed
run_phase() {
  local lines name
  lines=$(cat)
  printf '%s\n' "$lines" | tr '\n' '\0' | xargs -0 -r -n 1 -P "$JOBS" bash -c || true
  for name in $(printf '%s\n' "$lines" | grep -o -e '--run-name [^ ]*__[^ ]*' | cut -d ' ' -f 2); do
    if ! finished "$name"; then
      failed+=("$name")
      echo "run_all.sh: run $name failed, log: $OUT/$name.log" >&2
    fi
  done
}
start=$(date +%s)
run_phase < <(ppo_phase)
run_phase < <(ms_phase)
report_status=0
"${report[@]}" || report_status=$?
echo "run_all.sh: done in $(( $(date +%s) - start )) s; results in $RESULTS/" >&2
if [ ${#failed[@]} -gt 0 ]; then
  echo "run_all.sh: ${#failed[@]} runs failed:" >&2
  for name in "${failed[@]}"; do echo "  $name (log: $OUT/$name.log)" >&2; done
  exit 1
fi
exit "$report_status"
