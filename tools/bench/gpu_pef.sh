#!/bin/bash
# The reduced Train10-Test0 pyramid (issue 6) on the GPU machine, in one command after staging:
#   run 1 (carry .device/part1 .whl-pef/a):  bash .device/part1/keep.sh && python3 tools/pef_stage_ray.py keep
#   run 2 (carry .device/part2 .device/base .whl-pef/b .whl out/ds40-lite, within the warm window):
#     source .device/base/install.sh && bash tools/bench/gpu_pef.sh
# Later calls on the same warm machine (carry .device/base .whl out/ds40-lite) resume the same
# root: `source .device/base/install.sh && bash tools/bench/gpu_pef.sh`.
# install.sh puts Warp on PYTHONPATH: everything here is *appended* to it (a session lost its
# run to a PYTHONPATH that replaced it: every node failed with "No module named 'warp'").
# SKIP (default "scaling"): phases of pef_gpu_run.py to leave out. The probe runs by default: it
# compiles the Warp kernels once (~60 s) before the 12 Ray workers start; without it the first
# wave of nodes took 201-211 s against 79-83 s for later waves (fifth session, H100), every
# worker compiling at once. A resume on the warm machine can pass SKIP="probe scaling".
# LIMIT (s, default 540): the whole command; the run gets SIGINT before it, so summary.json,
# log.txt and the report (if reached) are written to $OUT/pef whatever happens.
set -u
LIMIT=${LIMIT:-540}
O=${OUT:-/tmp/gpu-pef}
[ -d /tmp/pef-ray/ray ] || python3 tools/pef_stage_ray.py install >/dev/null || exit 1
python3 -m pip install -q --no-index --no-deps --target /tmp/gym .whl/*.whl 2>/dev/null
S=$PWD/packages
export PYTHONPATH=/tmp/pef-ray:/tmp/gym:$S/vessel_builder/src:$S/devicesim/src:$S/agents/src:$S/pef/src:${PYTHONPATH:-}
# kernels compiled ahead of time on the dev machine (tools/precompile_cuda.py; carry
# .cache/warp-cuda): the modules load "(cached)" instead of ~75 s of NVRTC
[ -d .cache/warp-cuda ] && export WARP_CACHE_PATH=$PWD/.cache/warp-cuda
python3 -c "import warp, ray, gymnasium; print('warp', warp.__version__, 'ray', ray.__version__)" || exit 1
nvidia-smi --query-gpu=name --format=csv,noheader
left=$((LIMIT - SECONDS - 20))
timeout -s INT -k 10 "$left" python3 tools/pef_gpu_run.py --out "$O/pef" --budget $((left - 5)) \
  --parallel "${PARALLEL:-12}" --skip ${SKIP:-scaling} > "$O/pef.log" 2>&1
echo "pef_gpu_run rc=$? after ${SECONDS} s"
grep -v '^Module\|^Warp\|^   ' "$O/pef.log" | tail -n "${TAIL:-40}"
