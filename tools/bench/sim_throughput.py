"""Control steps per second of devicesim for 1 .. 16384 environments, CPU or GPU.

    python tools/bench/sim_throughput.py --device cuda:0 --envs 1 64 1024 4096 16384 \
        --out bench.json [--devices wire|wire+catheter] [--kernels]

Every environment holds one of ``--patients`` synthetic patients (vessel_builder.synth) and
starts the way the navigation environment and the soak start an episode: the devices laid
along the centerline path to a random point (the wire over 40-90% of the path, the catheter
10 mm behind it; a pool of ``--pool`` such starts is laid once and copied to all
environments). Each environment then gets a fixed random action (translation uniform in
[-40, 40] mm/s, rotation in [-180, 180] deg/s per device). One control step is 1/7.5 s with
all substeps (SolverConfig defaults unless given), rod solves and contacts; the whole step is
one graph (a CUDA graph on a GPU; on the CPU the Warp CPU graph that solver.step captures
and replays). Reported: control steps per second summed over environments,
GPU memory per environment, the fraction of environments flagged faulty at the end (a faulty
environment is frozen and costs less, so a high fraction flatters the number), and with
--kernels the time per kernel (Warp's CUDA timing of one step on a GPU; on the CPU the
recorded launches of a step replayed one by one from Python under a clock, mean of 10 steps,
each with the ~2.5 us of a Python launch that the CPU graph does not pay).
"""

from __future__ import annotations

import argparse
import dataclasses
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


_PATIENTS: dict = {}


def build(n_envs, device, devices, patients, substeps, iterations, pool=64, seed=0,
          rod_solver="auto", length_passes=None, overrides=()):
    from endonav.devicesim import (
        GUIDEWIRE_0035,
        MP_CATHETER_0441,
        ModelBuilder,
        SolverConfig,
        SolverCosseratDirect,
        TubeSet,
        relax_envs,
        reset_envs,
    )
    from endonav.devicesim.soak import random_start
    from endonav.vessel_builder.synth import synth_patient

    devs = [GUIDEWIRE_0035] if devices == "wire" else [GUIDEWIRE_0035, MP_CATHETER_0441]
    nd = len(devs)
    key = tuple(patients)
    if key not in _PATIENTS:  # built once per run of the script
        trees = [synth_patient(s)[0] for s in patients]
        _PATIENTS[key] = (trees, [TubeSet.from_vessel_tree(t) for t in trees])
    trees, tubes = _PATIENTS[key]
    rng = np.random.default_rng(seed)
    pool = min(pool, n_envs)
    starts = [random_start(trees[k % len(trees)], rng, nd) for k in range(pool)]

    def make(n):
        b = ModelBuilder(devs)
        ids = [b.add_vasculature(t) for t in tubes]
        b.add_envs([ids[(e % pool) % len(ids)] for e in range(n)])
        return b.finalize(device)

    # lay the pool once (NumPy, per environment), then copy it to every environment
    small = make(pool)
    ss = small.state()
    for k, (path, lengths) in enumerate(starts):
        reset_envs(small, ss, envs=[k], inserted_length=lengths, path_points=path)
    model = make(n_envs)
    state = model.state()
    reps = -(-n_envs // pool)
    for name in ("positions", "orientations", "material_coords", "inserted_length",
                 "rotation"):
        a = getattr(ss, name).numpy()
        per = a.shape[0] // pool
        tiled = np.tile(a.reshape(pool, per, *a.shape[1:]), (reps,) + (1,) * (a.ndim))
        getattr(state, name).assign(tiled[:n_envs].reshape(n_envs * per, *a.shape[1:]))
    relax_envs(model, state)
    extra = {} if length_passes is None else {"length_passes": length_passes}
    solver = SolverCosseratDirect(model, dataclasses.replace(
        SolverConfig.from_overrides(overrides), rod_solver=rod_solver, **extra,
        **{k: v for k, v in (("substeps", substeps), ("iterations", iterations)) if v}))
    control = model.control()
    control.translation_speed.assign(rng.uniform(-40.0, 40.0, n_envs * nd).astype(np.float32))
    control.rotation_speed.assign(np.radians(rng.uniform(-180.0, 180.0, n_envs * nd))
                                  .astype(np.float32))
    return model, solver, state, control


def cpu_kernel_times(solver, state, control, steps: int = 10) -> dict:
    """Milliseconds per control step of each kernel on the CPU (where Warp launches run in the
    calling thread): a step's launches recorded (``record_cmd``) and replayed one by one under
    a clock, in their order, ``steps`` times, summed by kernel and averaged. Each includes
    Python's ~2.5 us per launch, which the solver's CPU graph does not pay."""
    from endonav.devicesim.solver import CONTROL_DT

    cmds: list = []
    solver._launch_step(state, control, solver.params(CONTROL_DT / solver.config.substeps),
                        lambda *a, **kw: cmds.append(wp.launch(*a, record_cmd=True, **kw)))
    per: dict = {}
    for _ in range(steps):
        for cmd in cmds:
            t = time.perf_counter()
            cmd.launch()
            key = cmd.kernel.key
            per[key] = per.get(key, 0.0) + (time.perf_counter() - t) * 1e3 / steps
    return dict(sorted(per.items(), key=lambda kv: -kv[1]))


def run(n_envs, device, devices, patients, steps, substeps, iterations, kernels, pool=64,
        rod_solver="auto", length_passes=None, redraw=0, overrides=()):
    dev = wp.get_device(device)
    if dev.is_cuda:
        wp.synchronize_device(dev)
        free0 = wp.get_mempool_used_mem_current(dev) if wp.is_mempool_enabled(dev) else 0
    model, solver, state, control = build(n_envs, device, devices, patients, substeps,
                                          iterations, pool, rod_solver=rod_solver,
                                          length_passes=length_passes, overrides=overrides)
    # --redraw K: a new random action every K steps (like the soak), drawn before the timing
    # and copied device-to-device inside it; 0 keeps the first action for the whole run
    draws = []
    if redraw > 0:
        rng = np.random.default_rng(1)
        m = control.translation_speed.shape[0]
        for _ in range(-(-steps // redraw)):
            draws.append((
                wp.array(rng.uniform(-40.0, 40.0, m).astype(np.float32), device=device),
                wp.array(np.radians(rng.uniform(-180.0, 180.0, m)).astype(np.float32),
                         device=device)))
    graph = None
    if dev.is_cuda:
        graph = solver.capture_graph(state, control)
    else:
        solver.step(state, state, control)
    wp.synchronize_device(dev)
    t0 = time.perf_counter()
    for k in range(steps):
        if draws and k % redraw == 0:
            wp.copy(control.translation_speed, draws[k // redraw][0])
            wp.copy(control.rotation_speed, draws[k // redraw][1])
        if graph is not None:
            wp.capture_launch(graph)
        else:
            solver.step(state, state, control)
    wp.synchronize_device(dev)
    elapsed = time.perf_counter() - t0
    row = {
        "envs": n_envs, "steps": steps, "seconds": elapsed, "rod_solver": solver.rod_solver,
        "redraw": redraw, "cpu_shards": solver.cpu_shards,
        "control_steps_per_s": n_envs * steps / elapsed,
        "faulty_fraction": float(state.fault.numpy().mean()),
        "mean_inserted_mm": float(state.inserted_length.numpy().mean()),
    }
    if dev.is_cuda and wp.is_mempool_enabled(dev):
        row["gpu_bytes_per_env"] = (wp.get_mempool_used_mem_current(dev) - free0) / n_envs
    if kernels and not dev.is_cuda:
        row["kernel_ms_per_step"] = cpu_kernel_times(solver, state, control)
    elif kernels:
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
    ap.add_argument("--substeps", type=int, default=None, help="default: SolverConfig's")
    ap.add_argument("--iterations", type=int, default=None, help="default: SolverConfig's")
    ap.add_argument("--pool", type=int, default=64, help="distinct episode starts")
    ap.add_argument("--kernels", action="store_true")
    ap.add_argument("--redraw", type=int, default=0,
                    help="new random actions every K steps (0: one action for the whole run)")
    ap.add_argument("--length-passes", type=int, default=None,
                    help="SolverConfig.length_passes (default: its default)")
    ap.add_argument("--rod-solver", default="auto",
                    choices=["auto", "thomas", "pcr", "blocks", "twisted"],
                    help="SolverConfig.rod_solver (auto: solver.choose_rod_solver)")
    ap.add_argument("--solver", nargs="*", default=[], metavar="KEY=VALUE",
                    help="more SolverConfig overrides (e.g. rod_block_dim=256 thomas_apply=inline)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    wp.config.quiet = True
    wp.init()
    rows = []
    for n in args.envs:
        row = run(n, args.device, args.devices, list(range(args.patients)), args.steps,
                  args.substeps, args.iterations, args.kernels and n == max(args.envs),
                  args.pool, args.rod_solver, args.length_passes, args.redraw, args.solver)
        rows.append(row)
        print(f"{n:6d} envs  {row['rod_solver']:6s} {row['control_steps_per_s']:12.1f} "
              f"control steps/s  {1e3 * row['seconds'] / row['steps']:8.2f} ms/step  "
              f"faulty {row['faulty_fraction']:.3f}"
              + (f"  {row['cpu_shards']} threads" if row["cpu_shards"] > 1 else "")
              + (f"  {row['gpu_bytes_per_env'] / 1024:.1f} KiB/env"
                 if "gpu_bytes_per_env" in row else ""), flush=True)
    from endonav.devicesim import SolverConfig

    cfg = SolverConfig()
    result = {"device": args.device, "card": card_name(), "devices": args.devices,
              "substeps": args.substeps or cfg.substeps,
              "iterations": args.iterations or cfg.iterations,
              "warp": wp.config.version, "date": time.strftime("%Y-%m-%d"),
              "solver_overrides": list(args.solver), "rows": rows}
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
