#!/usr/bin/env bash
# Re-run the paper's study (Sec. 5-8): PPO first, then PPO_MS with threshold_MS from PPO's best
# return (Eq. 5.1), every agent noise-tested (Sec. 7), then report.py draws the tables and figures.
# Settings are environment variables; a run whose summary.json and eval.json exist is skipped.
#   QUICK=1 ./run_all.sh          the whole pipeline on a tiny budget (a few minutes)
#   DRY_RUN=1 ./run_all.sh        print one command per line, run nothing
set -euo pipefail
cd "$(dirname "$0")"
PY=${PY:-python}
if [ "${QUICK:-0}" = 1 ]; then
  : "${ENVS:=Hopper-v4 BipedalWalker-v3}" "${SEEDS:=1}" "${TOTAL_TIMESTEPS:=2048}" "${EVAL_EPISODES:=3}"
  EXTRA="${EXTRA:-} --num-steps 512 --num-minibatches 8 --update-epochs 2 --eval-envs 3"
fi
ENVS=${ENVS:-"BipedalWalker-v3 Ant-v4 Hopper-v4 HalfCheetah-v4"}
SEEDS=${SEEDS:-3}
TOTAL_TIMESTEPS=${TOTAL_TIMESTEPS:-5000000}
JOBS=${JOBS:-$(nproc)}
PRESETS=${PRESETS:-standard}
SWEEP=${SWEEP:-0}                    # 1: the factor sweep of Fig. 3 on SWEEP_ENVS
SWEEP_ENVS=${SWEEP_ENVS:-Hopper-v4}
QUESTIONS=${QUESTIONS:-0}            # 1: selected vs mixture, dynamic threshold, weak base, on Hopper-v4
EVAL_EPISODES=${EVAL_EPISODES:-500}
OUT=${OUT:-runs}
RESULTS=${RESULTS:-results}
EXTRA=${EXTRA:-}                     # flags added to every run
WEAK="--num-steps 4000 --num-minibatches 1 --update-epochs 80 --gae-lambda 1.0 --no-norm-obs --no-norm-reward"

echo "run_all.sh: ENVS='$ENVS' SEEDS=$SEEDS TOTAL_TIMESTEPS=$TOTAL_TIMESTEPS JOBS=$JOBS PRESETS='$PRESETS'" \
     "SWEEP=$SWEEP QUESTIONS=$QUESTIONS EVAL_EPISODES=$EVAL_EPISODES OUT=$OUT RESULTS=$RESULTS EXTRA='$EXTRA'" >&2

# one job: <env> <preset> <seed> <method name> [flags...]; skipped when already done
job() {
  local env=$1 preset=$2 seed=$3 method=$4; shift 4
  local name="${env}__${method}__${preset}__s${seed}"
  echo "test -f $OUT/$name/summary.json -a -f $OUT/$name/eval.json || $PY ppo_ms.py --env-id $env --seed $seed" \
       "--total-timesteps $TOTAL_TIMESTEPS --std-preset $preset --exp-name $method --run-name $name --output-dir $OUT" \
       "--eval-episodes $EVAL_EPISODES --no-progress $EXTRA $* > $OUT/$name.log 2>&1"
}
# Eq. 5.1: PPO's best return over that group's runs (resolved when the line runs)
best() { echo "\$($PY report.py best-return --runs $OUT --env-id $1 --preset $2 --exp-name $3)"; }

ppo_phase() {
  for preset in $PRESETS; do for env in $ENVS; do for seed in $(seq 1 "$SEEDS"); do
    job "$env" "$preset" "$seed" ppo --no-ms
    if [ "$QUESTIONS" = 1 ] && [ "$env" = Hopper-v4 ]; then job "$env" "$preset" "$seed" ppo_weak --no-ms $WEAK; fi
  done; done; done
}
ms_phase() {
  for preset in $PRESETS; do for env in $ENVS; do for seed in $(seq 1 "$SEEDS"); do
    job "$env" "$preset" "$seed" ppo_ms --ppo-best-return "$(best "$env" "$preset" ppo)"
    if [ "$QUESTIONS" = 1 ] && [ "$env" = Hopper-v4 ]; then
      job "$env" "$preset" "$seed" ppo_ms_selected --behavior-logprob selected --ppo-best-return "$(best "$env" "$preset" ppo)"
      job "$env" "$preset" "$seed" ppo_ms_dynamic --ms-threshold-mode dynamic
      job "$env" "$preset" "$seed" ppo_ms_weak $WEAK --ppo-best-return "$(best "$env" "$preset" ppo_weak)"
    fi
    if [ "$SWEEP" = 1 ] && [[ " $SWEEP_ENVS " == *" $env "* ]]; then
      for f in 0.00 0.05 0.10 0.15 0.20 0.25 0.30 0.35 0.40 0.45 0.50 0.55 0.60 0.65 0.70 0.75 0.80 0.85 0.90 0.95; do
        job "$env" "$preset" "$seed" "ppo_ms_f$f" --ms-threshold-factor "$f" --ppo-best-return "$(best "$env" "$preset" ppo)"
      done
    fi
  done; done; done
}

if [ "${DRY_RUN:-0}" = 1 ]; then
  echo "# phase 1 (PPO); run it to the end before phase 2, whose thresholds read its results"
  ppo_phase
  echo "# phase 2 (PPO_MS)"
  ms_phase
  echo "$PY report.py --runs $OUT --out $RESULTS"
  exit 0
fi
mkdir -p "$OUT"
run_phase() { tr '\n' '\0' | xargs -0 -r -n 1 -P "$JOBS" bash -c || echo "run_all.sh: some runs failed, see $OUT/*.log" >&2; }
start=$(date +%s)
ppo_phase | run_phase
ms_phase | run_phase
$PY report.py --runs "$OUT" --out "$RESULTS"
echo "run_all.sh: done in $(( $(date +%s) - start )) s; results in $RESULTS/" >&2
