#!/bin/bash
# GPU measurements for issues 3, 4 and 5 on the card it lands on, each part under its own time
# limit, logs and JSON in $OUT. Run after staging Warp (../shared/device/README.md):
#   source .device/base/install.sh && PARTS="sim" bash tools/bench/gpu_session.sh
# carry: .device/part2 .device/base .whl .cache/taskD_trees.json (synthetic trees for the env)
# A fresh machine compiles the Warp kernels first (rod_kernels 51 s on an H100): the first part
# of a session needs the longer limit; later calls on the same warm machine reuse the cache.
# PARTS: any of "sim env agents" (default: all); SIM_DEVICES: "wire wire+catheter" (default);
# SIM_RUNS: solver:envs,... per sim run (default "thomas:4096,16384 blocks:1024,4096
# pcr:1,64,1024"; blocks vs thomas was measured on the H100 in the fifth session; add
# twisted:... to time the fused two-sided solver).
# A run named "ref-SOLVER:envs" imports devicesim from $SIM_REF (a copy of another version's
# packages/devicesim/src, carried; its CUDA modules precompiled into the same cache) instead:
# an A/B of two versions of the code on the same card in the same command. "SOLVER+K=V+...:envs"
# passes SolverConfig overrides (e.g. "thomas+rod_block_dim=256:16384").
# One 600 s command holds about three sim runs, so on one warm machine make three calls:
#   PARTS=sim SIM_DEVICES=wire;  PARTS=sim SIM_DEVICES=wire+catheter;  PARTS="env agents"
set -u
O=${OUT:-/tmp/gpu-session}
PARTS=${PARTS:-sim env agents}
mkdir -p "$O"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$O/card.txt"
python3 -m pip install -q --no-index --no-deps --target /tmp/gym .whl/*.whl
S=$PWD/packages
export PYTHONPATH=/tmp/gym:$S/vessel_builder/src:$S/devicesim/src:$S/agents/src:$S/pef/src:${PYTHONPATH:-}
# kernels compiled ahead of time on the dev machine (tools/precompile_cuda.py; carry
# .cache/warp-cuda): the modules load "(cached)" instead of ~75 s of NVRTC
[ -d .cache/warp-cuda ] && export WARP_CACHE_PATH=$PWD/.cache/warp-cuda
part() {  # limit name command...
  local lim=$1 name=$2; shift 2
  echo "=== $name $(date -u +%T) (limit ${lim}s)"
  timeout "$lim" "$@" > "$O/$name.log" 2>&1
  echo "--- $name rc=$? $(date -u +%T)"
  grep -v '^Module\|^Warp\|^   ' "$O/$name.log" | tail -n "${TAIL:-14}"
}
L_SIM=${L_SIM:-130} L_ENV=${L_ENV:-150} L_AG=${L_AG:-130}
sim() {  # devices solver[+KEY=VALUE...] envs...
  local d=$1 r=$2 pp=$PYTHONPATH; shift 2
  if [[ $r == ref-* ]]; then pp=${SIM_REF:?SIM_REF: no reference devicesim src}:$pp; fi
  local solver=${r%%+*} over=() name="sim_${d/+/_}_${r//[+=]/_}"
  [[ $r == *+* ]] && IFS=+ read -r -a over <<< "${r#*+}"
  TAIL=7 PYTHONPATH=$pp part "$L_SIM" "$name" python3 tools/bench/sim_throughput.py \
    --device cuda:0 --devices "$d" --rod-solver "${solver#ref-}" --envs "$@" --steps 20 \
    --kernels --solver "${over[@]}" --out "$O/$name.json"
}
if [[ " $PARTS " == *" sim "* ]]; then
  for D in ${SIM_DEVICES:-wire wire+catheter}; do
    for RUN in ${SIM_RUNS:-thomas:4096,16384 blocks:1024,4096 pcr:1,64,1024}; do
      IFS=, read -r -a ENVS <<< "${RUN#*:}"
      sim "$D" "${RUN%%:*}" "${ENVS[@]}"
    done
  done
fi
if [[ " $PARTS " == *" env "* ]]; then
  part "$L_ENV" env python3 tools/bench/env_throughput.py --device cuda:0 \
    --trees .cache/taskD_trees.json --envs 4096 1024 16384 --steps 10 --repeats 3 --overhead \
    --out "$O/env.json"
fi
if [[ " $PARTS " == *" agents "* ]]; then
  part "$L_AG" agents python3 tools/bench/agents_speed.py --device cuda:0 --compile \
    --skip-eager --sections updates --variants ${AG_VARIANTS:-compile_graph_bf16_lstm,compile_graph_tf32_nolstm,compile_graph_tf32_lstm} \
    --budget $((L_AG - 10)) --out "$O/agents.json"
fi
echo "=== end $(date -u +%T)"
