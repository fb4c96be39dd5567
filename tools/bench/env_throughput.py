"""Navigation env steps per second against the raw physics, same model, same starts, same card.

    python tools/bench/env_throughput.py --device cuda:0 --envs 1024 4096 16384 --out env.json

Every sub-environment navigates a synthetic patient (vessel_builder.synth, ``--patients``
seeds) with the guidewire (``--devices``) under a constant push-and-turn action. Per row and
repeat (``--repeats``, medians reported), both columns start from the same ``env.reset(seed=r)``
state (devices laid along the centerline paths to the episodes' start points, as the env
does):

- ``physics``: the solver's control step alone (``wp.capture_launch`` of the captured graph on
  CUDA, ``solver.step`` on the CPU), ``--steps`` times. Faulted sub-environments stay frozen
  here (the solver skips them), so ``fault_fraction`` -- the share of sub-environments faulted
  by the end of the physics run -- says how much cheaper than real work that column may be;
- ``env``: ``NavVecEnv.step`` -- action scaling, the physics step, tracked points, projection,
  the pathlength kernel, reward, success, truncation, info, and the autoreset of ended
  episodes (a fault truncates and resets at once, so faulted sub-environments keep working);
- ``ratio`` = env / physics (issue 4 asks >= 0.8 at 4096 envs on the H100), the resets per
  env step.

``--profile`` adds, for one more env step, counts of the host-side operations per step (torch
``item``/``cpu``/``numpy``/``tolist``/``bool``, i.e. host syncs on CUDA; host-to-device
``torch.as_tensor``/``torch.tensor`` from NumPy; Warp launches, graph launches, Warp ``numpy``
reads) and the step's cProfile top functions. The JSON (``--out``) holds every repeat.
"""

from __future__ import annotations

import argparse
import cProfile
import gc
import io
import json
import pstats
import statistics
import subprocess
import time
from collections import Counter

import numpy as np
import torch
import warp as wp


def card_name() -> str:
    try:
        return subprocess.run(["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"],
                              capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "cpu"


def _sync(env) -> None:
    if env.torch_device.type == "cuda":
        torch.cuda.synchronize(env.torch_device)
    wp.synchronize_device(env.device)


def _physics_step(env) -> None:
    if env._graph is not None:
        wp.capture_launch(env._graph, stream=env._stream)
    else:
        env.solver.step(env.state, env.state, env.control)


class HostOps:
    """Counts host-side tensor/array operations while active (monkeypatched wrappers)."""

    TENSOR = ("item", "cpu", "numpy", "tolist", "__bool__", "__int__", "__float__")

    def __init__(self) -> None:
        self.counts: Counter = Counter()
        self._saved: list = []

    def _wrap(self, owner, name, label, pred=None):
        orig = getattr(owner, name)
        counts = self.counts

        def wrapper(*a, **k):
            if pred is None or pred(*a, **k):
                counts[label] += 1
            return orig(*a, **k)

        self._saved.append((owner, name, orig))
        setattr(owner, name, wrapper)

    def __enter__(self):
        for n in self.TENSOR:
            self._wrap(torch.Tensor, n, f"torch.Tensor.{n}")

        def from_host(x, *a, **k):
            return isinstance(x, (np.ndarray, list, tuple, int, float, np.generic))

        self._wrap(torch, "as_tensor", "torch.as_tensor(host data)", from_host)
        self._wrap(torch, "tensor", "torch.tensor(host data)", from_host)
        self._wrap(wp, "launch", "wp.launch")
        self._wrap(wp, "capture_launch", "wp.capture_launch")
        self._wrap(wp.array, "numpy", "wp.array.numpy")
        self._wrap(wp.array, "assign", "wp.array.assign")
        return self

    def __exit__(self, *exc):
        for owner, name, orig in reversed(self._saved):
            setattr(owner, name, orig)
        return False


def profile_step(env, act, steps: int = 3) -> dict:
    """Host operations per env step (mean over ``steps``) and the cProfile top 12."""
    env.step(act)
    _sync(env)
    prof = cProfile.Profile()
    with HostOps() as ops:
        prof.enable()
        for _ in range(steps):
            env.step(act)
        prof.disable()
    _sync(env)
    s = io.StringIO()
    pstats.Stats(prof, stream=s).sort_stats("tottime").print_stats(12)
    return {"per_step": {k: v / steps for k, v in sorted(ops.counts.items())},
            "cprofile_top": s.getvalue()}


def run(n, args, patients):
    from endonav.devicesim.env import NavConfig, NavVecEnv

    t0 = time.perf_counter()
    env = NavVecEnv(patients, n, args.split, 0, device=args.device,
                    config=NavConfig(devices=args.devices))
    build_s = time.perf_counter() - t0
    act = torch.tensor([0.5, 0.25, 0.4, 0.0], device=env.torch_device).repeat(n, 1)
    env.reset(seed=0)
    env.step(act)  # compile / capture outside the timings
    _physics_step(env)
    _sync(env)
    reps = []
    for r in range(0 if args.overhead_only else args.repeats):
        env.reset(seed=r)
        _sync(env)
        t0 = time.perf_counter()
        for _ in range(args.steps):
            _physics_step(env)
        _sync(env)
        physics = n * args.steps / (time.perf_counter() - t0)
        fault_fraction = float(env._fault.float().mean())
        env.reset(seed=r)
        _sync(env)
        resets = torch.zeros((), dtype=torch.int64, device=env.torch_device)
        t0 = time.perf_counter()
        for _ in range(args.steps):
            _, _, te, tr, _ = env.step(act)
            resets += (te | tr).sum()
        _sync(env)
        full = n * args.steps / (time.perf_counter() - t0)
        reps.append({"physics_steps_per_s": physics, "env_steps_per_s": full,
                     "ratio": full / physics, "fault_fraction": fault_fraction,
                     "resets_per_step": int(resets) / args.steps})
    med = {k: statistics.median(rp[k] for rp in reps) for k in reps[0]} if reps else {}
    row = {"envs": n, "steps": args.steps, "repeats": args.repeats,
           "build_s": round(build_s, 2), **med, "runs": reps}
    if args.profile:
        row["profile"] = profile_step(env, act)
    if med:
        print(f"{n:6d} envs  physics {med['physics_steps_per_s']:10.1f}/s  env "
              f"{med['env_steps_per_s']:10.1f}/s  ratio {med['ratio']:.3f}  faulted "
              f"{med['fault_fraction']:.3f}  resets/step {med['resets_per_step']:.2f}",
              flush=True)
    if args.overhead or args.overhead_only:
        rate = args.fault_rate
        if rate is None:
            rate = max(med.get("resets_per_step", 0.0) / n, 0.01)
        row.update(overhead(env, act, rate, args))
        print(f"{n:6d} envs  env overhead {row['overhead_ms_per_step']:.2f} ms/step (physics "
              f"stubbed, {rate:.3f} of the envs faulting per step)", flush=True)
    del env
    gc.collect()
    if torch.cuda.is_available():
        torch.cuda.empty_cache()
    return row


def overhead(env, act, rate: float, args) -> dict:
    """Everything ``env.step`` does besides the physics: the solver replaced by a stub that
    flags a ``rate`` share of the sub-environments as faulted each step (so that many resets
    happen). Spoils ``env`` (call last)."""
    n = env.num_envs
    gen = torch.Generator(device=env.torch_device).manual_seed(0)

    def stub(*_a, **_k):
        with env._torch_stream():
            hit = torch.rand(n, generator=gen, device=env.torch_device) < rate
            env._fault.copy_(hit.to(env._fault.dtype))

    env._graph = None
    env.solver.step = stub
    times = []
    for r in range(args.repeats):
        env.reset(seed=r)
        env.step(act)
        _sync(env)
        t0 = time.perf_counter()
        for _ in range(args.steps):
            env.step(act)
        _sync(env)
        times.append((time.perf_counter() - t0) / args.steps * 1e3)
    return {"overhead_ms_per_step": statistics.median(times), "overhead_runs_ms": times,
            "overhead_fault_rate": rate}


def save_trees(trees, path: str) -> None:
    """The synthetic trees as JSON, for a machine without SciPy (vessel_builder.synth needs
    it; the tree, its task regions and the augmentation do not)."""
    data = [{"name": t.name, "nodes": t.nodes.tolist(),
             "insertion_point": t.insertion_point.tolist(),
             "insertion_direction": t.insertion_direction.tolist(),
             "frame": [t.frame.system, list(t.frame.superior), list(t.frame.left),
                       list(t.frame.anterior)],
             "branches": [[b.name, str(b.label), b.points.tolist(), b.radii.tolist(),
                           b.start_node, b.end_node] for b in t.branches]} for t in trees]
    with open(path, "w") as f:
        json.dump({"format": "endonav-bench-trees/1", "trees": data}, f)


def load_trees(path: str) -> list:
    from endonav.vessel_builder.tree import Branch, CoordinateFrame, VesselTree

    with open(path) as f:
        data = json.load(f)
    if data.get("format") != "endonav-bench-trees/1":
        raise SystemExit(f"{path}: not a tree file written by --save-trees")
    return [VesselTree(tuple(Branch(n, lab, np.array(p), np.array(r), int(a), int(b))
                             for n, lab, p, r, a, b in t["branches"]), np.array(t["nodes"]),
                       np.array(t["insertion_point"]), np.array(t["insertion_direction"]),
                       CoordinateFrame(t["frame"][0], *map(tuple, t["frame"][1:])), t["name"])
            for t in data["trees"]]


def table(result: dict) -> str:
    lines = [f"card: {result['card']}, device {result['device']}, {result['date']}, warp "
             f"{result['warp']}, torch {result['torch']}, {result['devices']}, split "
             f"{result['split']}, {result['steps']} steps x {result['repeats']} repeats "
             "(medians)", "",
             "| envs | physics env-steps/s | env env-steps/s | env / physics | faulted after "
             "physics run | resets / env step |", "|---|---|---|---|---|---|"]
    for r in result["rows"]:
        if "ratio" in r:
            lines.append(f"| {r['envs']} | {r['physics_steps_per_s']:,.0f} | "
                         f"{r['env_steps_per_s']:,.0f} | {r['ratio']:.2f} | "
                         f"{r['fault_fraction']:.3f} | {r['resets_per_step']:.2f} |")
    over = [r for r in result["rows"] if "overhead_ms_per_step" in r]
    if over:
        lines += ["", "| envs | env overhead ms/step (physics stubbed) | stub fault rate |",
                  "|---|---|---|"]
        lines += [f"| {r['envs']} | {r['overhead_ms_per_step']:.2f} | "
                  f"{r['overhead_fault_rate']:.3f} |" for r in over]
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--envs", type=int, nargs="+", default=[256, 1024, 4096])
    ap.add_argument("--devices", choices=["wire", "wire+catheter"], default="wire")
    ap.add_argument("--split", choices=["train", "eval", "test"], default="train")
    ap.add_argument("--patients", type=int, default=2)
    ap.add_argument("--variants", type=int, default=4, help="augmentation copies (train)")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--overhead", action="store_true",
                    help="also time env.step with the physics stubbed out (overhead())")
    ap.add_argument("--overhead-only", action="store_true",
                    help="only the stubbed-physics overhead (CPU proxy at large sizes)")
    ap.add_argument("--fault-rate", type=float, default=None,
                    help="share of envs the stub faults per step (default: the measured "
                         "resets per step / envs, at least 0.01)")
    ap.add_argument("--trees", default=None, help="patients' trees from --save-trees' JSON")
    ap.add_argument("--save-trees", default=None, help="write the synthetic trees and stop")
    ap.add_argument("--torch-threads", type=int, default=None,
                    help="torch.set_num_threads (1 on a small shared CPU: the env's tensors "
                         "are small and two threads on two busy cores cost more than they win)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    wp.config.quiet = True
    wp.init()
    if args.torch_threads:
        torch.set_num_threads(args.torch_threads)
    from endonav.devicesim.tasks import NavPatient

    variants = args.variants if args.split == "train" else 0
    if args.trees:  # the same patients as synthetic_patients(range(n), variants)
        trees = load_trees(args.trees)[:args.patients]
        patients = [NavPatient.make(f"synth_{s}", t, None, variants, 0)
                    for s, t in enumerate(trees)]
    else:
        from endonav.devicesim.env import synthetic_patients

        patients = synthetic_patients(range(args.patients), variants=variants)
    if args.save_trees:
        save_trees([p.tree for p in patients], args.save_trees)
        print(f"wrote {args.save_trees}")
        return
    rows = []
    result = {"device": args.device, "card": card_name(), "devices": args.devices,
              "split": args.split, "patients": args.patients, "steps": args.steps,
              "repeats": args.repeats, "warp": wp.config.version, "torch": torch.__version__,
              "torch_threads": torch.get_num_threads(),
              "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "rows": rows}
    for n in args.envs:
        try:
            rows.append(run(n, args, patients))
        except (RuntimeError, MemoryError) as exc:  # e.g. CUDA out of memory at 16384
            print(f"{n:6d} envs  failed: {exc}", flush=True)
            rows.append({"envs": n, "error": str(exc)})
            break
        finally:
            if args.out:  # after every row: a run cut short keeps what it measured
                with open(args.out, "w") as f:
                    json.dump(result, f, indent=1)
    ok = dict(result, rows=[r for r in rows if "error" not in r])
    print(table(ok))
    for r in ok["rows"]:
        if "profile" in r:
            print(f"\nhost operations per env step at {r['envs']} envs:",
                  json.dumps(r["profile"]["per_step"]))
            print(r["profile"]["cprofile_top"])
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
