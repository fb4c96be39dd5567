#!/bin/bash
# One GPU command that measures issues 3, 4 and 5 on the card it lands on (each part under its
# own time limit, logs and JSON in $OUT). Run after staging Warp (../shared/device/README.md):
#   source .device/base/install.sh && bash tools/bench/gpu_session.sh
# carry: .device/part2 .device/base .whl .cache/taskD_trees.json (synthetic trees for the env)
set -u
O=${OUT:-/tmp/gpu-session}
mkdir -p "$O"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$O/card.txt"
python3 -m pip install -q --no-index --no-deps --target /tmp/gym .whl/*.whl
S=$PWD/packages
export PYTHONPATH=/tmp/gym:$S/vessel_builder/src:$S/devicesim/src:$S/agents/src:$S/pef/src:${PYTHONPATH:-}
part() {  # limit name command...
  local lim=$1 name=$2; shift 2
  echo "=== $name $(date -u +%T) (limit ${lim}s)"
  timeout "$lim" "$@" > "$O/$name.log" 2>&1
  echo "--- $name rc=$? $(date -u +%T)"
  grep -v '^Module\|^Warp\|^   ' "$O/$name.log" | tail -n "${TAIL:-14}"
}
L_SIM=${L_SIM:-90} L_PCR=${L_PCR:-60} L_ENV=${L_ENV:-150} L_AG=${L_AG:-130}
for D in wire+catheter wire; do
  TAIL=8 part "$L_SIM" "sim_${D/+/_}_thomas" python3 tools/bench/sim_throughput.py --device cuda:0 \
    --devices $D --rod-solver thomas --steps 30 --kernels --out "$O/sim_${D/+/_}_thomas.json"
  TAIL=6 part "$L_PCR" "sim_${D/+/_}_pcr" python3 tools/bench/sim_throughput.py --device cuda:0 \
    --devices $D --rod-solver pcr --envs 1 64 256 1024 --steps 30 --kernels \
    --out "$O/sim_${D/+/_}_pcr.json"
done
part "$L_ENV" env python3 tools/bench/env_throughput.py --device cuda:0 \
  --trees .cache/taskD_trees.json --envs 4096 1024 16384 --steps 10 --repeats 3 --overhead \
  --out "$O/env.json"
part "$L_AG" agents python3 tools/bench/agents_speed.py --device cuda:0 --compile --skip-eager \
  --sections updates --variants graph_tf32_nolstm,compile_graph_tf32_nolstm,graph_tf32_lstm,compile_graph_tf32_lstm \
  --budget $((L_AG - 10)) --out "$O/agents.json"
echo "=== end $(date -u +%T)"
