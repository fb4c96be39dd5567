#!/bin/bash
# Training throughput, reference policies and learning runs on the GPU machine, after staging
# Warp (../shared/device/README.md). The last staged run:
#   carry .device/partN .device/base .whl .cache/warp-cuda out/ds40-lite
#   source .device/base/install.sh && PARTS="bench jobs" JOBS="..." bash tools/bench/gpu_learn.sh
# PARTS: any of "bench" (tools/bench/train_throughput.py rows, alone on the card) and "jobs".
# JOBS: ';'-separated "NAME: tools/train_nav.py arguments" runs (or JOBS_FILE: one per line,
# '#' comments), side by side on the card, each
# in /tmp/learn-NAME on the machine (a later call on the warm machine resumes them there); a
# job whose arguments say --policy evaluates a reference policy instead. SLIM: job names whose
# best checkpoint comes back as a bf16 model (no optimiser, no target Qs) in $OUT/model-NAME.
# Logs, curves and references come back in $OUT/results.tgz.
# LIMIT (s, default 590): the whole command; BENCH_LIMIT: seconds for the bench part; BENCH_ONLY:
# the names of the bench rows to run (default all).
set -u
LIMIT=${LIMIT:-590}
R=/tmp/gpu-results
PARTS=${PARTS:-bench jobs}
mkdir -p "$R" "${OUT:=/tmp/gpu-out}"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$R/card.txt"
python3 -m pip install -q --no-index --no-deps --target /tmp/gym .whl/*.whl 2>/dev/null
S=$PWD/packages
export PYTHONPATH=/tmp/gym:$S/vessel_builder/src:$S/devicesim/src:$S/agents/src:$S/pef/src:$PWD/tools:${PYTHONPATH:-}
export PYTHONUNBUFFERED=1
[ -d .cache/warp-cuda ] && export WARP_CACHE_PATH=$PWD/.cache/warp-cuda
filt() { grep -v '^Module\|^Warp\|^   '; }
bench() {  # one train_throughput.py invocation, its table appended to bench.txt
  local name=$1; shift
  [[ -n "${BENCH_ONLY:-}" && " $BENCH_ONLY " != *" $name "* ]] && return
  timeout $((BENCH_END - SECONDS > 5 ? BENCH_END - SECONDS : 5)) python3 \
    tools/bench/train_throughput.py --data out/ds40-lite --out "$R/bench-$name.json" "$@" 2>&1 \
    | filt | tee -a "$R/bench.txt" | tail -n 5
}
if [[ " $PARTS " == *" bench "* ]]; then
  BENCH_END=$((SECONDS + ${BENCH_LIMIT:-200}))
  bench paper-fp32 --algo tdmpc2 --num-envs 256 --seconds 8 --profile 4
  bench paper-bf16 --algo tdmpc2 --num-envs 64 256 1024 --seconds 8 --profile 4 --tf32 --amp bf16
  bench paper-bf16-1024 --algo tdmpc2 --num-envs 1024 --seconds 8 --profile 4 --tf32 --amp bf16
  bench fixedh-bf16 --algo tdmpc2 --num-envs 1024 --seconds 8 --profile 4 --tf32 --amp bf16 \
    --set adaptive_horizon=false
  bench learncfg-bf16 --algo tdmpc2 --num-envs 1024 --seconds 8 --profile 4 --tf32 --amp bf16 \
    --set adaptive_horizon=false --set num_samples=256 --set iterations=4 --set num_elites=32 \
    --set num_pi_trajs=12
  bench sac --algo sac --num-envs 256 1024 --seconds 8 --tf32
fi
if [ -n "${JOBS_FILE:-}" ]; then
  JOBS=$(grep -v '^ *#' "$JOBS_FILE" | grep ':' | paste -sd ';')
fi
if [[ " $PARTS " == *" jobs "* && -n "${JOBS:-}" ]]; then
  left=$((LIMIT - SECONDS - 50))
  mins=$(python3 -c "print(max(0.3, ($left - 150) / 60))")
  IFS=';' read -ra J <<< "$JOBS"
  names=()
  for j in "${J[@]}"; do
    name=$(echo "${j%%:*}" | tr -d ' '); names+=("$name")
    # shellcheck disable=SC2086
    timeout -s INT "$left" python3 tools/train_nav.py --out "/tmp/learn-$name" --minutes "$mins" \
      ${j#*:} > "$R/$name.log" 2>&1 &
  done
  wait
  for name in "${names[@]}"; do
    echo "=== $name"; filt < "$R/$name.log" | tail -n 4
    cp /tmp/learn-$name/curve.json "$R/curve-$name.json" 2>/dev/null
    cp /tmp/learn-$name/reference-*.json "$R/" 2>/dev/null
  done
  for name in ${SLIM:-}; do
    [ -d /tmp/learn-$name/best ] && python3 - "$name" <<'PY'
import os, sys
from endonav.agents.checkpoint import load_state, save_state
t = load_state(f"/tmp/learn-{sys.argv[1]}/best")
model = {k: v.bfloat16() if v.is_floating_point() else v
         for k, v in t["agent"]["model"].items() if not k.startswith("_target")}
save_state(f"{os.environ['OUT']}/model-{sys.argv[1]}", {"algo": t["algo"], "config": t["config"],
           "model": model, "extra": t["extra"]})
PY
  done
fi
tar czf "$OUT/results.tgz" -C "$R" .
echo "=== end after ${SECONDS} s"
