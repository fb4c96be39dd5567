"""The main job, small: a shipped trained TD-MPC2 controller navigating the real simulator.

    python -m endonav.pef.showcase [--out out/demo] [--controller FILE] [--patients 3]
        [--planner prior|mppi] [--samples 64 --iterations 2] [--max-steps 450]

1. **Patients.** The controller's description names its training dataset (vessel-builder
   seed, size, split and each training patient's seed and SHA-256). The demo builds the first
   ``--patients`` of those training patients into ``OUT/dataset`` (about 5 s each, the
   dataset builder's own code, so the files are the ones trained on) and compares their
   checksums with the recorded ones; a matching folder from an earlier run is reused.
2. **Evaluation.** One episode per (patient, task) on the held-out test targets of those
   patients (the Train10-Test0 protocol), all at once in one ``devicesim`` vector env with the
   guidewire and the catheter, on the CPU; the agent acts with its policy prior by default
   (MPPI with the paper's 512 samples x 6 iterations costs seconds per control step on two
   CPU cores; ``--planner mppi`` runs a reduced MPPI). The table gives SR, PT and PR per task
   (``endonav.pef.evaluation``).
3. **Picture.** One episode (the first success of the hardest task that has one, else the
   failure that came closest) as an animated GIF: a fluoroscopy-like view of the whole patient
   beside a zoom on the devices' tips, with task, patient, time and step written on it
   (``OUT/episode.gif``, its last frame as ``OUT/episode.png``).

Everything is written under ``OUT``; ``OUT/showcase.json`` holds the episodes, the metrics,
the checksums and the timings. The controller is :data:`CONTROLLER` unless ``--controller``
names another (``endonav.pef.controller`` describes the format).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from .controller import TASKS, Controller, ControllerError, controller_paths, load_controller

CONTROLLERS = Path(__file__).resolve().parent / "controllers"
CONTROLLER = CONTROLLERS / "nav_tdmpc2_5m.json"  # the controller the demo ships with
# the training dataset when a controller does not record one: tools/train_nav.py's out/ds40
DEFAULT_DATASET = {"seed": 0, "patients": 40, "split": "Train10-Test0",
                   "build": {"segments_per_circle": 16, "max_edge_mm": 4.0}}
HARDEST_FIRST = ("A3L", "A3R", "A2L", "A2R", "A1")
DEVICE_RGB = ((0, 0, 0), (95, 95, 95))  # guidewire, catheter
TARGET_RGB = (255, 127, 14)  # devicesim.fluoro's target ring
BOX_RGB = (80, 170, 255)  # the zoom's outline on the overview
OUTCOME_RGB = (255, 200, 120)
LEGEND = "guidewire (black) in the catheter (grey); orange ring: the target's success radius"
EVAL_SEED = 1


class ShowcaseError(RuntimeError):
    """The demo cannot run as asked (a missing controller, an impossible patient choice)."""


# --------------------------------------------------------------------------------- patients
@dataclass(frozen=True)
class PatientSpec:
    id: str
    index: int
    seed: int
    sha256: str | None  # as trained on (None: the controller does not record it)


def training_patients(meta: dict) -> tuple[dict, list[PatientSpec]]:
    """The controller's training dataset (seed, size, split, build settings, splits) and its
    training patients, sorted by id. Without a record: the 40-patient seed-0 dataset's
    Train10-Test0 patients, derived as the dataset builder derives them."""
    from endonav.vessel_builder.dataset import make_splits, patient_seeds

    ds = meta.get("dataset")
    if ds and ds.get("train"):
        info = {k: ds[k] for k in ("seed", "patients", "split") if k in ds}
        info["build"] = dict(ds.get("build") or DEFAULT_DATASET["build"])
        info["splits"] = ds.get("splits")
        specs = []
        for row in ds["train"]:
            pid = str(row["id"])
            try:
                index = int(pid.rsplit("_", 1)[1])
            except (IndexError, ValueError):
                raise ShowcaseError(f"dataset record: patient id {pid!r} is not patient_NNN"
                                    ) from None
            specs.append(PatientSpec(pid, index, int(row["seed"]), row.get("sha256")))
        return info, sorted(specs, key=lambda s: s.id)
    info = dict(DEFAULT_DATASET)
    ids = [f"patient_{i:03d}" for i in range(info["patients"])]
    info["splits"] = make_splits(info["seed"], ids)
    seeds = patient_seeds(info["seed"], info["patients"])
    train = sorted(info["splits"][info["split"]]["train"])
    return info, [PatientSpec(p, int(p[-3:]), seeds[int(p[-3:])], None) for p in train]


def build_patients(folder: str | Path, info: dict, specs: Sequence[PatientSpec],
                   workers: int | None = None) -> dict:
    """Build ``specs`` into ``folder`` as a dataset (manifest listing just them, with the
    training dataset's seed and splits, so the environment draws the same targets) unless the
    folder already holds exactly these patients intact. Returns the manifest, with each row's
    ``trained_sha256`` and ``matches`` (None where nothing was recorded)."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    from endonav.vessel_builder.dataset import FORMAT, MANIFEST, Dataset, _build_one, sha256_file

    folder = Path(folder)
    want = [s.id for s in specs]
    manifest = None
    if (folder / MANIFEST).is_file():
        try:
            old = Dataset.open(folder).manifest
            rows = {r["id"]: r for r in old["patients"]}
            if (sorted(rows) == sorted(want) and old.get("seed") == info["seed"] and
                    all((folder / rows[p]["file"]).is_file() and
                        sha256_file(folder / rows[p]["file"]) == rows[p]["sha256"]
                        and rows[p]["seed"] == s.seed for p, s in zip(want, specs))):
                manifest = old
        except Exception:
            manifest = None
    if manifest is None:
        if folder.exists():
            shutil.rmtree(folder)  # the demo owns this folder
        folder.mkdir(parents=True)
        build = info.get("build") or DEFAULT_DATASET["build"]
        jobs = [(s.index, s.seed, folder, int(build["segments_per_circle"]),
                 float(build["max_edge_mm"])) for s in specs]
        t0 = time.perf_counter()
        workers = max(1, min(workers or os.cpu_count() or 1, len(jobs)))
        if workers == 1:
            rows = [_build_one(j) for j in jobs]
        else:
            ctx = mp.get_context("fork" if os.name == "posix" else "spawn")
            with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
                rows = list(pool.map(_build_one, jobs))
        manifest = {"format": FORMAT, "seed": info["seed"], "patients": rows,
                    "splits": info["splits"],
                    "build": {"seconds": round(time.perf_counter() - t0, 2), "workers": workers,
                              **build},
                    "subset_of": {"patients": info.get("patients"), "split": info.get("split")}}
        tmp = folder / f".{MANIFEST}.tmp"
        tmp.write_text(json.dumps(manifest, indent=1))
        os.replace(tmp, folder / MANIFEST)
    recorded = {s.id: s.sha256 for s in specs}
    for r in manifest["patients"]:
        r["trained_sha256"] = recorded.get(r["id"])
        r["matches"] = None if r["trained_sha256"] is None else r["sha256"] == r["trained_sha256"]
    return manifest


# ------------------------------------------------------------------------------- evaluation
@dataclass
class Recording:
    """One sub-environment's first episode: the device polylines before every step."""

    env: int
    patient: str
    task: str
    target: np.ndarray
    target_radius: float
    frames: list[list[np.ndarray]] = field(default_factory=list)
    row: dict | None = None  # the episode's final info (success, distance, steps, ...)


def evaluate(controller: Controller, dataset: str | Path, patients: Sequence[str],
             tasks: Sequence[str], max_steps: int, seed: int = EVAL_SEED,
             progress: Callable[[int, int], None] | None = None,
             timing: dict | None = None) -> list[Recording]:
    """One episode per (task, patient) on the test targets, all sub-environments at once;
    returns them with their device polylines at every step. ``timing`` (a dict) receives the
    seconds spent acting (``act_s``) and stepping the simulator (``sim_s``)."""
    from endonav.agents.loop import TorchVecEnv
    from endonav.devicesim.env import make_env

    configs = [{"vasculature": p, "task": t, "task_id": TASKS.index(t)}
               for t in tasks for p in patients]
    env = make_env(configs, "test", seed, len(configs), dataset=str(dataset),
                   eval_steps=max_steps, device="cpu", devices=controller.devices)
    nav = env.env
    agent = controller.agent
    obs_dim = int(env.single_observation_space.shape[0])
    if obs_dim != agent.obs_dim or int(env.single_action_space.shape[0]) != agent.action_dim:
        raise ShowcaseError(
            f"{controller.path}: the controller takes {agent.obs_dim} observations and gives "
            f"{agent.action_dim} actions; the {controller.devices} environment has {obs_dim} "
            f"and {int(env.single_action_space.shape[0])}")
    tenv = TorchVecEnv(env, "cpu")
    n = tenv.num_envs
    threads = torch.get_num_threads()
    # one torch thread: the simulator's shards use the cores, and a torch pool competing with
    # them makes the policy's small matmuls ~20x slower on two cores
    torch.set_num_threads(1)
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        obs, info = tenv.reset(seed=seed)
        recs = []
        for e, c in enumerate(configs):  # sub-environment e runs configuration e first
            recs.append(Recording(e, c["vasculature"], c["task"],
                                  nav._target_point[e].numpy().copy(),
                                  float(nav._target_radius[e]), [nav.devices_now(e)]))
        task = info["task_id"].long() if controller.multi_task else None
        state = agent.new_acting_state(n)
        first = torch.ones(n, dtype=torch.bool)
        alive = np.ones(n, bool)
        act_s = sim_s = 0.0
        for k in range(max_steps):
            t0 = time.perf_counter()
            action = agent.act(obs, first, state, task=task, eval_mode=True)
            t1 = time.perf_counter()
            obs, _, term, trunc, _, info = tenv.step(action)
            t2 = time.perf_counter()
            act_s, sim_s = act_s + t1 - t0, sim_s + t2 - t1
            done = (term | trunc).numpy()
            if done.any():
                fin = info["final_info"]
                for e in np.flatnonzero(done & alive):
                    recs[e].row = {key: v[e].item() for key, v in fin.items()
                                   if torch.is_tensor(v) and tuple(v.shape) == (n,)}
                alive &= ~done
            for e in np.flatnonzero(alive):
                recs[e].frames.append(nav.devices_now(e))
            if controller.multi_task:
                task = info["task_id"].long()
            first = torch.as_tensor(done)
            if progress:
                progress(k + 1, int(alive.sum()))
            if not alive.any():
                break
    env.close()
    torch.set_num_threads(threads)
    if timing is not None:
        timing.update(act_s=round(act_s, 1), sim_s=round(sim_s, 1))
    return recs


def episodes_of(recs: Sequence[Recording], dt: float):
    from .evaluation import Episode

    return [Episode(config_index=r.env, task_id=TASKS.index(r.task), success=bool(r.row["success"]),
                    steps=int(r.row["steps"]), time_s=float(r.row["steps"]) * dt,
                    initial_distance=float(r.row["initial_distance"]),
                    final_distance=float(r.row["distance"])) for r in recs]


def pick_episode(recs: Sequence[Recording]) -> Recording:
    """The first success of the hardest task that has one, else the closest failure."""
    for task in HARDEST_FIRST:
        for r in recs:
            if r.task == task and r.row["success"]:
                return r
    return max(recs, key=lambda r: r.row["path_ratio"])


# --------------------------------------------------------------------------------- pictures
def _font(size: int):
    from PIL import ImageFont

    try:
        import matplotlib

        return ImageFont.truetype(os.path.join(matplotlib.get_data_path(), "fonts", "ttf",
                                               "DejaVuSans.ttf"), size)
    except Exception:
        return ImageFont.load_default(size=size)


def _crop(full, centre_px: tuple[float, float], half_px: int):
    """A FluoroRenderer showing a square window (in pixels) of ``full``'s background."""
    from endonav.devicesim.fluoro import FluoroRenderer

    h, w = full.shape
    side = 2 * half_px
    c0 = int(np.clip(round(centre_px[0]) - half_px, 0, max(w - side, 0)))
    r0 = int(np.clip(round(centre_px[1]) - half_px, 0, max(h - side, 0)))
    c1, r1 = min(c0 + side, w), min(r0 + side, h)
    crop = FluoroRenderer.__new__(FluoroRenderer)
    crop.tree, crop.view, crop.px = full.tree, full.view, full.px
    crop.background = full.background[r0:r1, c0:c1]
    u0, _, _, v1 = full.extent
    crop.extent = (u0 + c0 * full.px, u0 + c1 * full.px, v1 - r1 * full.px, v1 - r0 * full.px)
    crop.shape = crop.background.shape
    return crop


def episode_frames(tree, frames: Sequence[Sequence[np.ndarray]], radii: Sequence[float],
                   target: np.ndarray, target_radius: float, title: str,
                   caption: Callable[[int], str], outcome: str, view="AP",
                   every: int = 1, size: int = 440) -> list[np.ndarray]:
    """RGB frames (uint8) of one episode: the whole patient (left, with the zoom's outline)
    and a zoom on the tips and the target (right), ``title`` and ``caption(step)`` above,
    ``outcome`` on the last frame. ``frames[k]`` are the device polylines (tip first) before
    step k; every ``every``-th is drawn, and the last always."""
    from PIL import Image, ImageDraw

    from endonav.devicesim.fluoro import FluoroRenderer

    overview = FluoroRenderer(tree, view, size)
    tips = np.array([d[0] for f in frames for d in f] + [np.asarray(target)], float)
    tip_col, tip_row = overview._pixel(tips)
    span_mm = max(float(np.ptp(tip_col)), float(np.ptp(tip_row))) * overview.px + 40.0
    span_mm = float(np.clip(span_mm, 70.0, 260.0))
    px = span_mm / size  # zoom resolution: the zoom window fills `size` pixels
    u0, u1, v0, v1 = overview.extent
    full = FluoroRenderer(tree, view, int(math.ceil(max(u1 - u0, v1 - v0) / px)))
    zc, zr = full._pixel(tips)
    zoom = _crop(full, (0.5 * (zc.min() + zc.max()), 0.5 * (zr.min() + zr.max())), size // 2)
    zu0, zu1, zv0, zv1 = zoom.extent
    box_c = [(zu0 - u0) / overview.px, (zu1 - u0) / overview.px]
    box_r = [(v1 - zv1) / overview.px, (v1 - zv0) / overview.px]
    head, foot, gap = 46, 24, 6
    ow, zh, zw = overview.shape[1], zoom.shape[0], zoom.shape[1]
    width, height = ow + gap + zw, head + max(size, zh) + foot
    big, small = _font(16), _font(12)
    bar_mm = 10.0 if span_mm < 150 else 20.0
    picks = list(range(0, len(frames), max(1, int(every))))
    if picks[-1] != len(frames) - 1:
        picks.append(len(frames) - 1)
    # static panels (contrast, target ring); the devices are drawn on them as polylines
    panels = [(overview, overview.frame([], [], target, target_radius), (0, head)),
              (zoom, zoom.frame([], [], target, target_radius), (ow + gap, head))]
    out = []
    for k in picks:
        canvas = Image.new("RGB", (width, height), (18, 18, 18))
        for renderer, background, (x, y) in panels:
            panel = Image.fromarray(background)
            pd = ImageDraw.Draw(panel)
            for i in reversed(range(len(frames[k]))):  # outer device first, the wire on top
                col, row = renderer._pixel(frames[k][i])
                # the catheter at its outer diameter, the wire at half its own: it shows
                # running inside the catheter (the two are of nearly equal diameter)
                w = 2.0 * float(radii[i]) / renderer.px
                w = max(4, round(w)) if i else max(2, round(0.5 * w))
                pd.line(list(zip(col.tolist(), row.tolist(), strict=True)),
                        fill=DEVICE_RGB[min(i, len(DEVICE_RGB) - 1)], width=w, joint="curve")
            canvas.paste(panel, (x, y))
        d = ImageDraw.Draw(canvas)
        d.rectangle([box_c[0], head + box_r[0], box_c[1], head + box_r[1]],
                    outline=BOX_RGB, width=1)
        d.text((8, 4), title, fill=(240, 240, 240), font=big)
        d.text((8, 25), caption(k), fill=(200, 200, 200), font=small)
        x1 = ow + gap + zw - 12
        x0 = x1 - bar_mm / zoom.px
        y = head + zh - 14
        d.line([(x0, y), (x1, y)], fill=(255, 255, 255), width=3)
        d.text((x0, y - 16), f"{bar_mm:.0f} mm", fill=(255, 255, 255), font=small)
        last = k == picks[-1]
        d.text((8, height - foot + 4), outcome if last else LEGEND,
               fill=OUTCOME_RGB if last else (170, 170, 170), font=small)
        out.append(np.asarray(canvas))
    return out


def write_gif(frames: Sequence[np.ndarray], path: str | Path, frame_s: float,
              hold_last_s: float = 2.0) -> Path:
    """An animated GIF, ``frame_s`` seconds a frame, the last held ``hold_last_s``."""
    from PIL import Image

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # one fixed palette: 248 greys and the picture's colours, so that small coloured marks
    # (the target ring, the zoom's outline) keep their colour in every frame
    colours = [TARGET_RGB, BOX_RGB, OUTCOME_RGB, (255, 255, 255), (0, 0, 0)]
    greys = np.linspace(0, 255, 256 - len(colours)).round().astype(int)
    palette = [c for rgb in [*colours, *[(g, g, g) for g in greys]] for c in rgb]
    ref = Image.new("P", (1, 1))
    ref.putpalette(palette)
    imgs = [Image.fromarray(f).quantize(palette=ref, dither=Image.Dither.NONE) for f in frames]
    durations = [int(round(1000 * frame_s))] * len(imgs)
    durations[-1] = int(round(1000 * max(hold_last_s, frame_s)))
    tmp = path.with_name(f".{path.name}.tmp")
    imgs[0].save(tmp, format="GIF", save_all=True, append_images=imgs[1:], duration=durations,
                 loop=0, optimize=True)
    os.replace(tmp, path)
    return path


# ------------------------------------------------------------------------------------ main
def planner_settings(planner: str, samples: int, iterations: int) -> tuple[dict, str]:
    """(load_controller overrides, the words the table header uses for them)."""
    if planner == "prior":
        return {"mpc": False}, "policy prior (no MPPI)"
    if planner == "mppi":
        elites = max(1, min(64, samples // 8))
        pi = max(1, min(24, samples // 8))
        return ({"mpc": True, "num_samples": samples, "iterations": iterations,
                 "num_elites": elites, "num_pi_trajs": pi},
                f"MPPI {samples} samples x {iterations} iterations")
    raise ValueError(f"planner {planner!r}: prior or mppi")


def run(out: str | Path, controller_path: str | Path = CONTROLLER, patients: int = 3,
        planner: str = "prior", samples: int = 64, iterations: int = 2,
        max_steps: int | None = None, console=None) -> dict:
    """The whole demo (module docstring); returns what ``OUT/showcase.json`` holds."""
    from rich.console import Console
    from rich.table import Table

    from endonav.devicesim.env import EVAL_STEPS
    from endonav.devicesim.solver import CONTROL_DT

    from .evaluation import metrics

    console = console or Console()
    t_start = time.perf_counter()
    out = Path(out)
    weights, desc = controller_paths(controller_path)
    if not desc.is_file() or not weights.is_file():
        raise ShowcaseError(
            f"no trained controller at {desc if not desc.is_file() else weights}: the demo "
            f"needs {desc.name} and {weights.name} there (written by tools/export_controller.py "
            "from a tools/train_nav.py run's best/ folder), or --controller naming another")
    overrides, planner_words = planner_settings(planner, samples, iterations)
    ctl = load_controller(desc, "cpu", **overrides)
    max_steps = int(max_steps or EVAL_STEPS)
    info, specs = training_patients(ctl.meta)
    if not 1 <= patients <= len(specs):
        raise ShowcaseError(f"--patients {patients}: the controller was trained on "
                            f"{len(specs)} patients")
    specs = specs[:patients]
    tasks = [t for t in TASKS if t in ctl.tasks]
    timings = {}

    t = time.perf_counter()
    with console.status(f"building {len(specs)} training patients "
                        f"({', '.join(s.id for s in specs)})"):
        manifest = build_patients(out / "dataset", info, specs)
    timings["patients_s"] = round(time.perf_counter() - t, 1)
    checks = [r["matches"] for r in manifest["patients"]]
    if all(c is True for c in checks):
        check_words = "identical (SHA-256) to the files it was trained on"
    elif any(c is False for c in checks):
        bad = [r["id"] for r in manifest["patients"] if r["matches"] is False]
        check_words = (f"[yellow]differ from the training files (SHA-256): {bad}; the geometry "
                       "comes from the same seeds, the bytes do not match[/yellow]")
    else:
        check_words = "not checked (the controller records no training checksums)"
    console.print(f"patients {', '.join(s.id for s in specs)} built in "
                  f"{timings['patients_s']} s into {out / 'dataset'}: {check_words}")

    t = time.perf_counter()
    n_env = len(specs) * len(tasks)
    status = console.status(f"evaluating: {n_env} episodes at once")
    status.start()

    def progress(step: int, running: int) -> None:
        status.update(f"evaluating: step {step}/{max_steps}, {running} of {n_env} episodes "
                      f"running, {time.perf_counter() - t:.0f} s")

    try:
        recs = evaluate(ctl, out / "dataset", [s.id for s in specs], tasks, max_steps,
                        progress=progress, timing=timings)
    finally:
        status.stop()
    timings["evaluation_s"] = round(time.perf_counter() - t, 1)
    timings["env_steps"] = int(sum(r.row["steps"] for r in recs))

    eps = episodes_of(recs, CONTROL_DT)
    tr = ctl.meta.get("training") or {}
    params = sum(p.numel() for p in ctl.agent.model.parameters()) - sum(
        p.numel() for p in ctl.agent.model._target_Qs.parameters())
    console.print(f"[bold]{ctl.name}[/bold]: TD-MPC2 ({params / 1e6:.1f}M parameters) acting "
                  f"with the {planner_words} on the CPU; real simulator (devicesim, "
                  f"{ctl.devices}); held-out test targets of {len(specs)} training patient(s), "
                  f"one episode per patient and task, limit {max_steps} steps "
                  f"({max_steps * CONTROL_DT:.0f} s); evaluation seed {EVAL_SEED}, one trained "
                  f"controller (one training seed): a few episodes, not a measurement")
    table = Table(title=f"{ctl.name}, {planner_words}: SR, PT, PR per task")
    for col in ("task", "episodes", "SR %", "PT s (successes)", "PR % (failures)"):
        table.add_column(col, justify="right" if col != "task" else "left")

    def fmt(mean, std):
        return "-" if mean is None else f"{mean:.1f} ± {std:.1f}"

    by_task = {}
    for task in tasks + ["all"]:
        sel = [e for e, r in zip(eps, recs) if task in ("all", r.task)]
        m = metrics(sel)
        by_task[task] = m.to_json()
        table.add_row(task, str(m.episodes), f"{m.sr:.0f}", fmt(m.pt, m.pt_std),
                      fmt(m.pr, m.pr_std), end_section=task == tasks[-1])
    console.print(table)
    if tr:
        console.print(f"trained: {tr.get('env_steps')} env steps, success rate "
                      f"{tr.get('sr')} % in its own evaluation, on {tr.get('card')}, "
                      f"{tr.get('date')}")

    t = time.perf_counter()
    pick = pick_episode(recs)
    every = max(1, math.ceil(len(pick.frames) / 120))
    radii = [s.radius for s in _env_specs(ctl.devices)]
    from endonav.vessel_builder.dataset import Dataset

    tree = Dataset.open(out / "dataset").load(pick.patient).tree
    row = pick.row
    end_t = row["steps"] * CONTROL_DT
    outcome = (f"target reached at t = {end_t:.1f} s (step {row['steps']})" if row["success"]
               else f"not reached: {'fault' if row.get('fault') else 'time limit'} at "
                    f"t = {end_t:.1f} s, path ratio {row['path_ratio']:.0f} %")
    title = (f"{pick.task}  {pick.patient}  held-out target  |  {ctl.name}, "
             f"{planner_words}")

    def caption(k: int) -> str:
        return (f"t = {k * CONTROL_DT:5.1f} s   step {k:3d} / {max_steps}   "
                f"(AP view, shown at {2.0:.0f}x speed)")

    frames = episode_frames(tree, pick.frames, radii, pick.target, pick.target_radius, title,
                            caption, outcome, every=every)
    gif = write_gif(frames, out / "episode.gif", every * CONTROL_DT / 2.0)
    from PIL import Image

    Image.fromarray(frames[-1]).save(out / "episode.png")
    timings["picture_s"] = round(time.perf_counter() - t, 1)
    timings["total_s"] = round(time.perf_counter() - t_start, 1)
    console.print(f"episode picture: {gif} ({len(frames)} frames, {pick.task} {pick.patient}, "
                  f"{'success' if row['success'] else 'failure'}) and {out / 'episode.png'}")
    console.print(f"done in {timings['total_s']:.0f} s (patients {timings['patients_s']} s, "
                  f"evaluation {timings['evaluation_s']} s for {timings['env_steps']} env "
                  f"steps, picture {timings['picture_s']} s)")
    result = {
        "controller": {"path": str(ctl.path), "name": ctl.name, "sha256":
                       ctl.meta["weights"].get("sha256"), "training": tr},
        "planner": {"name": planner, **overrides, "words": planner_words},
        "devices": ctl.devices, "max_steps": max_steps, "seed": EVAL_SEED,
        "patients": [{k: r[k] for k in ("id", "seed", "sha256", "trained_sha256", "matches")}
                     for r in manifest["patients"]],
        "metrics": by_task,
        "episodes": [{"patient": r.patient, "task": r.task, **r.row} for r in recs],
        "picture": {"gif": str(gif), "png": str(out / "episode.png"), "patient": pick.patient,
                    "task": pick.task, "frames": len(frames), "every": every},
        "timings": timings,
    }
    (out / "showcase.json").write_text(json.dumps(result, indent=1))
    return result


def _env_specs(devices: str):
    from endonav.devicesim.env import NavConfig

    return NavConfig(devices=devices).device_specs()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="out/demo")
    ap.add_argument("--controller", default=str(CONTROLLER),
                    help="a controller's .json (or .safetensors, or their common stem)")
    ap.add_argument("--patients", type=int, default=3,
                    help="how many of the controller's training patients to evaluate on")
    ap.add_argument("--planner", choices=("prior", "mppi"), default="prior")
    ap.add_argument("--samples", type=int, default=64, help="MPPI samples (--planner mppi)")
    ap.add_argument("--iterations", type=int, default=2, help="MPPI iterations")
    ap.add_argument("--max-steps", type=int, default=None,
                    help="episode limit (default: the paper's 450 evaluation steps)")
    args = ap.parse_args(argv)
    from rich.console import Console

    console = Console()
    if not console.is_terminal:  # logs and CI: wide enough for the table
        console = Console(width=120)
    torch.set_num_threads(max(1, min(torch.get_num_threads(), os.cpu_count() or 1)))
    try:
        run(args.out, args.controller, args.patients, args.planner, args.samples,
            args.iterations, args.max_steps, console)
    except (ShowcaseError, ControllerError) as err:
        console.print(f"[red]demo failed:[/red] {err}")
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
