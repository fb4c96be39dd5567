"""Control steps per second of devicesim for 1 .. 16384 environments, CPU or GPU.

    python tools/bench/sim_throughput.py --device cuda:0 --envs 1 64 1024 4096 16384 \
        --out bench.json [--devices wire|wire+catheter] [--kernels]

Every environment holds a synthetic patient (vessel_builder.synth, one of --patients seeds) and
a 0.035" guidewire (and the MP catheter) pushed in at 40 mm/s while turning at 90 deg/s. One
control step is 1/7.5 s with all substeps, rod solves and contacts. Reported: control steps per
second summed over environments, GPU memory per environment, the fraction of environments
flagged faulty at the end (a faulty environment is frozen, so a high fraction makes the number
meaningless), and with --kernels the time per kernel (Warp's timing, one step).
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import time

import numpy as np
import warp as wp


def card_name() -> str:
    try:
        return subprocess.run(["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"],
                              capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return platform.processor() or platform.machine()


def build(n_envs, device, devices, patients, substeps, iterations):
    from endonav.devicesim import (
        GUIDEWIRE_0035,
        MP_CATHETER_0441,
        ModelBuilder,
        SolverConfig,
        SolverCosseratDirect,
        TubeSet,
    )
    from endonav.vessel_builder.synth import synth_patient

    devs = [GUIDEWIRE_0035] if devices == "wire" else [GUIDEWIRE_0035, MP_CATHETER_0441]
    b = ModelBuilder(devs, initial_inserted=[20.0, 15.0][: len(devs)])
    ids = [b.add_vasculature(TubeSet.from_vessel_tree(synth_patient(s)[0])) for s in patients]
    b.add_envs([ids[i % len(ids)] for i in range(n_envs)])
    model = b.finalize(device)
    solver = SolverCosseratDirect(model, SolverConfig(substeps=substeps, iterations=iterations))
    state = model.state()
    control = model.control()
    speeds = np.tile(np.array([40.0, 35.0][: len(devs)], np.float32), n_envs)
    control.translation_speed.assign(speeds)
    control.rotation_speed.assign(np.full(n_envs * len(devs), np.pi / 2, np.float32))
    return model, solver, state, control


def run(n_envs, device, devices, patients, steps, substeps, iterations, kernels):
    dev = wp.get_device(device)
    if dev.is_cuda:
        wp.synchronize_device(dev)
        free0 = wp.get_mempool_used_mem_current(dev) if wp.is_mempool_enabled(dev) else 0
    model, solver, state, control = build(n_envs, device, devices, patients, substeps,
                                          iterations)
    graph = None
    if dev.is_cuda:
        graph = solver.capture_graph(state, control)
    else:
        solver.step(state, state, control)
    wp.synchronize_device(dev)
    t0 = time.perf_counter()
    for _ in range(steps):
        if graph is not None:
            wp.capture_launch(graph)
        else:
            solver.step(state, state, control)
    wp.synchronize_device(dev)
    elapsed = time.perf_counter() - t0
    row = {
        "envs": n_envs, "steps": steps, "seconds": elapsed,
        "control_steps_per_s": n_envs * steps / elapsed,
        "faulty_fraction": float(state.fault.numpy().mean()),
        "mean_inserted_mm": float(state.inserted_length.numpy().mean()),
    }
    if dev.is_cuda and wp.is_mempool_enabled(dev):
        row["gpu_bytes_per_env"] = (wp.get_mempool_used_mem_current(dev) - free0) / n_envs
    if kernels:
        with wp.ScopedTimer("step", synchronize=True, print=False, cuda_filter=wp.TIMING_KERNEL)\
                as timer:
            solver.step(state, state, control)
        per = {}
        for r in timer.timing_results:
            per[r.name] = per.get(r.name, 0.0) + r.elapsed
        row["kernel_ms_per_step"] = dict(sorted(per.items(), key=lambda kv: -kv[1]))
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--envs", type=int, nargs="+", default=[1, 64, 1024, 4096, 16384])
    ap.add_argument("--devices", choices=["wire", "wire+catheter"], default="wire+catheter")
    ap.add_argument("--patients", type=int, default=4, help="synthetic patient seeds 0..n-1")
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--substeps", type=int, default=10)
    ap.add_argument("--iterations", type=int, default=2)
    ap.add_argument("--kernels", action="store_true")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    wp.config.quiet = True
    wp.init()
    rows = []
    for n in args.envs:
        steps = args.steps or 30  # 20 -> 180 mm inserted: the wire stays in the body tree
        row = run(n, args.device, args.devices, list(range(args.patients)), steps,
                  args.substeps, args.iterations, args.kernels and n == max(args.envs))
        rows.append(row)
        print(f"{n:6d} envs  {row['control_steps_per_s']:12.1f} control steps/s  "
              f"faulty {row['faulty_fraction']:.3f}"
              + (f"  {row['gpu_bytes_per_env'] / 1024:.1f} KiB/env"
                 if "gpu_bytes_per_env" in row else ""), flush=True)
    result = {"device": args.device, "card": card_name(), "devices": args.devices,
              "substeps": args.substeps, "iterations": args.iterations,
              "warp": wp.config.version, "date": time.strftime("%Y-%m-%d"), "rows": rows}
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
