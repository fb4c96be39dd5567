"""Is a subtask reachable at all in the simulator? Random open-loop actions from its start.

    python tools/devicesim_reach_probe.py --patient patient_001 --task A2L --envs 64 --steps 150 \
        [--devices wire|wire+catheter] [--dataset out/ds40] [--json OUT]

Runs ``--envs`` copies of one (patient, subtask) of the Train10-Test0 test split on the CPU,
each with its own random actions (all four action numbers uniform in [-1, 1], redrawn every
``--hold`` control steps; the wire's push drawn from [-0.4, 1] so that the devices advance on
average), autoreset as in training, and reports which branches each environment's wire tip
ever visited, the successes and the faults. The scripted policy (``endonav.devicesim.scripted``)
answers "can a sensible policy do it"; this answers "does any motion get there", without the
policy's assumptions. Experiment code for the A2L / A2R question (devicesim README).

``--policy scripted`` drives the envs with the scripted policy instead. ``--trace R`` replays
every control step in which an environment faults launch by launch from a snapshot of the
state before it, finds the first kernel after which that environment's worst segment passes
R times its rest length (or the fault flag is set), and reports it with the wire's per-vertex
displacement in the launches before (which kernel tore what: devicesim README, Limits); the
step is then run again for real, so the episode goes on as it would have (checked).
"""

from __future__ import annotations

import argparse
import json
import time
from collections import Counter

import numpy as np
import torch


class FaultTracer:
    """Wraps ``env.solver.step``: a control step that flags a new fault is replayed from a
    snapshot launch by launch (``SolverCosseratDirect._substep`` with a checking launcher), the
    first kernel after which the env's worst segment passes ``ratio`` x its rest length is
    recorded (for each env that faulted in that step), and the step is then run again for real
    (the same result: asserted)."""

    def __init__(self, env, ratio: float, window: int = 6, shown: int = 40):
        self.env, self.ratio, self.window, self.shown = env, ratio, window, shown
        self.model, self.solver = env.model, env.solver
        self.snapshot = self.model.state()
        self.records: list[dict] = []
        self._step = self.solver.step
        self.solver.step = self._traced

    def _worst(self, e: int):
        """(stretch, device, segment) of env e's most stretched segment."""
        m, st = self.model, self.env.state
        x = st.positions.numpy().reshape(m.n_envs, -1, 3)[e]
        u = st.material_coords.numpy().reshape(m.n_envs, -1)[e]
        best = (0.0, -1, -1)
        for d in range(m.n_devices):
            sl = m.device_slice(d)
            ratio = (np.linalg.norm(np.diff(x[sl], axis=0), axis=1)
                     / np.maximum(np.abs(np.diff(u[sl])), 1e-9))
            k = int(np.nanargmax(ratio))
            best = max(best, (float(ratio[k]), d, k))
        return best

    def _traced(self, state_in, state_out, control, dt):
        st = self.env.state
        self.snapshot.assign(st)
        before = st.fault.numpy().copy()
        self._step(state_in, state_out, control, dt)
        new = np.flatnonzero(st.fault.numpy() & ~before)
        if new.size == 0:
            return
        after = st.fault.numpy().copy()
        for e in new:
            self._trace(int(e), control, dt)
        st.assign(self.snapshot)
        self._step(state_in, state_out, control, dt)  # the real step, as it was
        assert np.array_equal(st.fault.numpy(), after), "the traced step did not replay"

    def _trace(self, e: int, control, dt: float) -> None:
        """Replay the step from the snapshot launch by launch, watching env ``e``."""
        import warp as wp

        st, m, sol = self.env.state, self.model, self.solver
        st.assign(self.snapshot)
        wire = m.device_slice(0)
        found, recent = {}, []

        def launch(kernel, *a, **kw):
            xb = st.positions.numpy().reshape(m.n_envs, -1, 3)[e, wire][: self.shown].copy()
            wp.launch(kernel, *a, **kw)
            if found:
                return
            xa = st.positions.numpy().reshape(m.n_envs, -1, 3)[e, wire][: self.shown]
            recent.append((kernel.key, np.round(np.linalg.norm(xa - xb, axis=1), 2).tolist()))
            worst = self._worst(e)
            if worst[0] > self.ratio or st.fault.numpy()[e]:
                found.update(kernel=kernel.key, stretch=round(worst[0], 3), device=worst[1],
                             segment=worst[2], recent=recent[-self.window:])

        p = sol.params(dt / sol.config.substeps)
        for k in range(sol.config.substeps):
            sol._substep(st, control, p, launch)
            if found:
                found["substep"] = k
                break
        if not found:
            worst = self._worst(e)
            found.update(kernel="check_stretch", stretch=round(worst[0], 3), device=worst[1],
                         segment=worst[2], substep=-1, recent=recent[-self.window:])
        slaved = sol._slaved.numpy().reshape(m.n_envs, -1)[e, wire]
        inserted = st.inserted_length.numpy().reshape(m.n_envs, -1)[e]
        found.update(env=e, first_carried=int(np.argmax(slaved)) if slaved.any() else -1,
                     inserted_mm=[round(float(v), 1) for v in inserted])
        self.records.append(found)

    def summary(self) -> dict:
        kernels = Counter(r["kernel"] for r in self.records)
        return {"ratio": self.ratio, "first_kernel": dict(kernels.most_common()),
                "faults": self.records}


def worst_stretch(env) -> np.ndarray:
    """[envs] the largest segment length / rest length over every device of each env."""
    m, st = env.model, env.state
    x = st.positions.numpy().reshape(m.n_envs, -1, 3)
    u = st.material_coords.numpy().reshape(m.n_envs, -1)
    out = np.zeros(m.n_envs)
    for d in range(m.n_devices):
        sl = m.device_slice(d)
        ratio = (np.linalg.norm(np.diff(x[:, sl], axis=1), axis=2)
                 / np.maximum(np.abs(np.diff(u[:, sl], axis=1)), 1e-9))
        out = np.maximum(out, ratio.max(axis=1))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", default="out/ds40")
    ap.add_argument("--patient", default="patient_001")
    ap.add_argument("--task", default="A2L", choices=["A1", "A2L", "A2R", "A3L", "A3R"])
    ap.add_argument("--devices", default="wire", choices=["wire", "wire+catheter"])
    ap.add_argument("--envs", type=int, default=64)
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--hold", type=int, default=5, help="control steps per random draw")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--solver", nargs="*", default=[], metavar="KEY=VALUE",
                    help="SolverConfig overrides, e.g. length_passes=6 substeps=30")
    ap.add_argument("--policy", choices=["random", "scripted"], default="random")
    ap.add_argument("--trace", type=float, default=0.0, metavar="RATIO",
                    help="trace faulting steps kernel by kernel (first launch past RATIO "
                         "stretch, e.g. 1.25); 0: off")
    ap.add_argument("--catheter-lead", action="store_true",
                    help="scripted: the catheter leads at turns (ScriptedPolicy.catheter_lead)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)

    import warp as wp

    wp.config.quiet = True
    from endonav.devicesim.env import NavConfig, dataset_env
    from endonav.devicesim.solver import SolverConfig

    try:
        solver = SolverConfig.from_overrides(args.solver)
    except ValueError as exc:
        ap.error(f"--solver: {exc}")
    over = {k: getattr(solver, k) for k in (kv.partition("=")[0] for kv in args.solver)}
    n = args.envs
    env = dataset_env(args.dataset, "Train10-Test0", "test", n, "test", 0, "cpu",
                      NavConfig(devices=args.devices, max_steps=args.steps,
                                solver=solver),
                      configurations=[{"vasculature": args.patient, "task": args.task}] * n)
    names = [nm for g in env.graphs for nm in g.branch_names]
    obs, _ = env.reset(seed=0)
    tracer = FaultTracer(env, args.trace) if args.trace > 0 else None
    policy = None
    if args.policy == "scripted":
        from endonav.devicesim.scripted import ScriptedPolicy

        policy = ScriptedPolicy(catheter_lead=args.catheter_lead)
    rng = np.random.default_rng(args.seed)
    visited = [set() for _ in range(n)]
    successes = faults = episodes = 0
    stretch: list[np.ndarray] = []  # per step, the running envs' worst segment stretch
    t0 = time.time()
    a = np.zeros((n, env.single_action_space.shape[0]), np.float32)
    for k in range(args.steps):
        if policy is not None:
            act = policy(obs, env)
        else:
            if k % args.hold == 0:
                a = rng.uniform(-1.0, 1.0, a.shape).astype(np.float32)
                a[:, 0] = rng.uniform(-0.4, 1.0, n)
            act = torch.as_tensor(a)
        obs, _, term, trunc, info = env.step(act)
        stretch.append(worst_stretch(env)[~(term | trunc).numpy()])
        for e in range(n):
            visited[e].add(names[int(env._loc_branch[e])])
        done = (term | trunc).numpy()
        if done.any():
            episodes += int(done.sum())
            successes += int(term.numpy().sum())
            faults += int(np.asarray(info["final_info"]["fault"])[done].sum())
    counts = Counter(b for s in visited for b in s)
    worst = np.concatenate(stretch) if stretch else np.zeros(0)
    res = {"patient": args.patient, "task": args.task, "devices": args.devices, "envs": n,
           "solver": over,
           "steps": args.steps, "hold": args.hold, "seed": args.seed,
           "wall_s": round(time.time() - t0, 1), "episodes_ended": episodes,
           "successes": successes, "faults": faults,
           "policy": args.policy,
           "envs_whose_tip_visited": dict(counts.most_common()),
           # after each step, over the envs still running: the worst segment's length / rest
           "worst_stretch": {"env_steps": int(worst.size),
                             **({f"p{q}": round(float(np.percentile(worst, q)), 3)
                                 for q in (50, 99)} if worst.size else {}),
                             **{f"above_{t}": int((worst > t).sum())
                                for t in (1.1, 1.25, 1.5, 2.0)}}}
    if tracer is not None:
        res["trace"] = tracer.summary()
    print(json.dumps(res, indent=1))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
