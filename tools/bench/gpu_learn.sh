#!/bin/bash
# Training throughput and a single-task learning run on the GPU machine, after staging Warp
# (../shared/device/README.md). The last staged run:
#   carry .device/partN .device/base .whl .cache/warp-cuda out/ds40-lite
#   source .device/base/install.sh && bash tools/bench/gpu_learn.sh
# PARTS: "bench learn" (default both). The learning run lives in /tmp/learn-$TASK on the
# machine and resumes there on a later call while the machine stays warm; its curve, log and
# the best checkpoint come back in $OUT.
# LIMIT (s, default 590): the whole command; BENCH_S: seconds per throughput row.
set -u
LIMIT=${LIMIT:-590}
O=${OUT:-/tmp/gpu-learn}
PARTS=${PARTS:-bench learn}
TASK=${TASK:-A1}
mkdir -p "$O"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$O/card.txt"
python3 -m pip install -q --no-index --no-deps --target /tmp/gym .whl/*.whl 2>/dev/null
S=$PWD/packages
export PYTHONPATH=/tmp/gym:$S/vessel_builder/src:$S/devicesim/src:$S/agents/src:$S/pef/src:$PWD/tools:${PYTHONPATH:-}
[ -d .cache/warp-cuda ] && export WARP_CACHE_PATH=$PWD/.cache/warp-cuda
filt() { grep -v '^Module\|^Warp\|^   '; }
if [[ " $PARTS " == *" bench "* ]]; then
  timeout ${BENCH_LIMIT:-220} python3 tools/bench/train_throughput.py --data out/ds40-lite \
    --num-envs ${BENCH_ENVS:-64 256 1024} --algo tdmpc2 --seconds ${BENCH_S:-12} \
    --out "$O/train_throughput_tdmpc2.json" 2>&1 | filt | tail -n 12
  timeout 100 python3 tools/bench/train_throughput.py --data out/ds40-lite \
    --num-envs ${SAC_ENVS:-256 1024} --algo sac --seconds 8 \
    --out "$O/train_throughput_sac.json" 2>&1 | filt | tail -n 6
fi
if [[ " $PARTS " == *" learn "* ]]; then
  left=$((LIMIT - SECONDS - 45))
  mins=$(python3 -c "print(max(0.5, ($left - 60) / 60))")
  timeout -s INT "$left" python3 tools/train_nav.py --data out/ds40-lite --task "$TASK" \
    --num-envs ${ENVS:-1024} --segment ${SEGMENT:-250000} --eval-interval ${EVAL_INTERVAL:-250000} \
    --minutes "$mins" --out /tmp/learn-$TASK ${EXTRA:-} > "$O/learn-$TASK.log" 2>&1
  echo "train_nav rc=$? after ${SECONDS} s"
  filt < "$O/learn-$TASK.log" | tail -n 25
  cp /tmp/learn-$TASK/curve.json "$O/curve-$TASK.json" 2>/dev/null
  [ -d /tmp/learn-$TASK/best ] && cp -r /tmp/learn-$TASK/best "$O/best-$TASK"
fi
echo "=== end after ${SECONDS} s"
