"""Fluoroscopy-like pictures of the simulated devices inside a synthetic patient.

    python tools/render_devices.py [--patient 0] [--out docs/img] [--size 5000] \
        [--usd /tmp/branch_entry.usda]

Writes two PNGs (AP view, ``devicesim.fluoro.FluoroRenderer``: the patient's DSA-like
contrast from ``vessel_builder.render.angiogram``, devices as radiopaque rods of their own
radius; overlapping devices multiply their transmissions, so the catheter with the wire
inside is the darkest part):

* ``devices_branch_entry.png``: the guidewire laid along ``centerline_path`` to 25 mm before
  the right carotid bifurcation, the catheter parked 15 mm behind its tip, then the wire pushed
  at 20 mm/s: a strip of frames as the tip enters the RICA;
* ``devices_rotated_tip.png``: the wire 15 mm out of the catheter in the abdominal aorta, the
  hub turned to 0, 90, 180 and 270 degrees (180 deg/s, then 10 steps at rest each): one panel
  per angle, with the angle the tip's pointing direction actually turned about the wire axis.

Each panel is a crop of one full-patient render (``--size`` pixels on the longer side), so
the scale is the same everywhere (a 10 mm bar is drawn). Physics: default SolverConfig,
mu = 0.1, wire + catheter coaxial, CPU. ``--usd`` also writes the branch-entry run, every
control step, as a USD episode (``endonav.devicesim.usd_episode``) for usdview.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

CONTROL_HZ = 7.5


class CropRenderer:
    """``FluoroRenderer`` frames of a window (mm, image coordinates) of one big render."""

    def __init__(self, tree, view="AP", size_px=4000):
        from endonav.devicesim.fluoro import FluoroRenderer

        self.full = FluoroRenderer(tree, view, size_px)
        self.tree, self.view = tree, view

    def uv(self, points):
        from endonav.vessel_builder.render import project

        return project(np.asarray(points, dtype=float), self.tree.frame, self.view)

    def frame(self, devices, radii, centre_uv, half_mm):
        """RGB crop of half-width ``half_mm`` around image point ``centre_uv``."""
        from endonav.devicesim.fluoro import FluoroRenderer

        f = self.full
        u0, _, _, v1 = f.extent
        cu, cv = centre_uv
        c0 = int(max((cu - half_mm - u0) / f.px, 0))
        c1 = int(min((cu + half_mm - u0) / f.px, f.shape[1]))
        r0 = int(max((v1 - (cv + half_mm)) / f.px, 0))
        r1 = int(min((v1 - (cv - half_mm)) / f.px, f.shape[0]))
        crop = FluoroRenderer.__new__(FluoroRenderer)
        crop.tree, crop.view, crop.px = f.tree, f.view, f.px
        crop.background = f.background[r0:r1, c0:c1]
        crop.extent = (u0 + c0 * f.px, u0 + c1 * f.px, v1 - r1 * f.px, v1 - r0 * f.px)
        crop.shape = crop.background.shape
        # one frame per device, attenuations multiplied: where the wire runs inside the
        # catheter the ray crosses both, so that part is the darkest (FluoroRenderer.frame
        # alone takes the larger chord of overlapping devices)
        bg = np.clip(crop.background, 1e-6, 1.0)
        grey = bg.copy()
        for pts, r in zip(devices, radii, strict=True):
            g = crop.frame([pts], [r])[..., 0].astype(float) / 255.0
            grey *= np.clip(g / bg, 0.0, 1.0)
        return np.repeat((np.clip(grey, 0, 1) * 255).astype(np.uint8)[..., None], 3, axis=2)


def build(tree, specs, friction=0.1):
    from endonav.devicesim import ModelBuilder, SolverCosseratDirect, TubeSet

    tubes = TubeSet.from_vessel_tree(tree)
    b = ModelBuilder(specs, friction=friction)
    b.add_envs([b.add_vasculature(tubes)])
    model = b.finalize("cpu")
    return model, model.state(), model.control(), SolverCosseratDirect(model), tubes


def devices_of(model, state):
    x = state.positions.numpy()
    return [x[model.device_slice(d)].copy() for d in range(model.n_devices)]


def arc_to(path, point):
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    return float(arc[np.argmin(np.linalg.norm(path - point, axis=1))])


def nearest_branch(tree, p, names):
    d = {n: float(np.min(np.linalg.norm(tree.branch(n).points - p, axis=1))) for n in names}
    return min(d, key=d.get)


def branch_entry(tree, out, renderer, steps=16, every=5, usd=None):
    from endonav.devicesim import GUIDEWIRE_0035, MP_CATHETER_0441, centerline_path, reset_envs

    specs = [GUIDEWIRE_0035, MP_CATHETER_0441]
    model, state, control, solver, tubes = build(tree, specs)
    path = centerline_path(tree, branch="RICA")
    bif = np.asarray(tree.branch("RCCA").points[-1])
    start = arc_to(path, bif) - 25.0
    reset_envs(model, state, inserted_length=[start, start - 15.0], path_points=path)
    for _ in range(5):  # let the tips relax to their rest shapes
        solver.step(state, state, control)
    control.translation_speed.assign(np.array([20.0, 0.0], np.float32))
    shots = [(0, devices_of(model, state))]
    episode = [shots[0][1]]
    fault = None
    for s in range(1, steps + 1):
        solver.step(state, state, control)
        if state.fault.numpy()[0]:
            fault = s
            break
        episode.append(devices_of(model, state))
        if s % every == 0:
            shots.append((s, episode[-1]))
    if usd is not None:
        from endonav.devicesim.usd_episode import write_episode

        print("wrote", write_episode(usd, episode, specs, vasculature=tree, fps=CONTROL_HZ))
    tip_branch = nearest_branch(tree, shots[-1][1][0][0], ("RCCA", "RICA", "RECA"))
    radii = [dv.radius for dv in specs]
    cu, cv = renderer.uv(bif)
    frames = [renderer.frame(d, radii, (cu, cv - 12.0), 32.0) for _, d in shots]
    titles = [f"t = {s / CONTROL_HZ:.2f} s, wire +{s * 20 / CONTROL_HZ:.0f} mm" for s, _ in shots]
    suptitle = (
        f"synthetic patient, AP: wire pushed at 20 mm/s from 25 mm below the "
        f"right carotid bifurcation, catheter (darker: wire inside) parked; "
        f"tip ends in {tip_branch}" + ("" if fault is None else f"; FAULT at step {fault}")
    )
    save_strip(frames, titles, suptitle, out / "devices_branch_entry.png", renderer.full.px)
    return dict(tip_branch=tip_branch, fault=fault, steps=[s for s, _ in shots])


def _pointing(x, k):
    t = x[k] - x[k + 2]
    t /= np.linalg.norm(t)
    v = x[0] - x[k]
    v -= (v @ t) * t
    return t, v / np.linalg.norm(v)


def rotated_tip(tree, out, renderer):
    from endonav.devicesim import GUIDEWIRE_0035, MP_CATHETER_0441, centerline_path, reset_envs

    specs = [GUIDEWIRE_0035, MP_CATHETER_0441]
    model, state, control, solver, tubes = build(tree, specs)
    path = centerline_path(tree, branch="aorta_abdominal")
    length = arc_to(path, path[-1]) - 40.0
    reset_envs(model, state, inserted_length=[length, length - 15.0], path_points=path)
    for _ in range(10):
        solver.step(state, state, control)
    k = int(np.searchsorted(state.material_coords.numpy()[model.device_slice(0)], 5.0))
    x0 = devices_of(model, state)[0]
    _, v0 = _pointing(x0, k)
    cu, cv = renderer.uv(x0[0])
    centre = (cu, cv - 7.0)  # the vessel runs up the image: show the catheter tip too
    radii = [dv.radius for dv in specs]
    frames, titles, measured = [], [], []
    acc, prev, commanded = 0.0, 0.0, 0.0
    for target in (0, 90, 180, 270):
        turn = np.radians(target) - commanded
        n = int(round(abs(turn) / (np.pi / CONTROL_HZ)))
        if n:
            control.rotation_speed.assign(np.array([turn / (n / CONTROL_HZ), 0.0], np.float32))
        for s in range(n + 10):
            if s == n:
                control.rotation_speed.assign(np.zeros(2, np.float32))
            solver.step(state, state, control)
            x = devices_of(model, state)[0]
            t, v = _pointing(x, k)
            ref = v0 - (v0 @ t) * t
            ref /= np.linalg.norm(ref)
            a = np.degrees(np.arctan2(np.cross(ref, v) @ t, ref @ v))
            acc += (a - prev + 180.0) % 360.0 - 180.0
            prev = a
        commanded = float(state.rotation.numpy()[0])
        if state.fault.numpy()[0]:
            raise SystemExit(f"render_devices: the rotated-tip run faulted at {target} deg")
        measured.append(acc)
        frames.append(renderer.frame(devices_of(model, state), radii, centre, 14.0))
        titles.append(f"hub {np.degrees(commanded):.0f} deg, tip turned {acc:.0f} deg")
    suptitle = (
        "synthetic patient, AP, abdominal aorta: wire 15 mm out of the catheter, hub "
        "turned in 90 degree steps (the 45 deg tip over 3 mm swings round the axis)"
    )
    save_strip(frames, titles, suptitle, out / "devices_rotated_tip.png", renderer.full.px)
    return dict(commanded_deg=[0, 90, 180, 270], tip_turned_deg=measured)


def save_strip(frames, titles, suptitle, path, px):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(frames), figsize=(3.4 * len(frames), 3.9), squeeze=False)
    for ax, img, title in zip(axes[0], frames, titles, strict=True):
        ax.imshow(img, interpolation="nearest")
        h, w = img.shape[:2]
        bar = 10.0 / px
        ax.plot([0.06 * w, 0.06 * w + bar], [0.93 * h] * 2, color="white", lw=3)
        ax.text(0.06 * w, 0.9 * h, "10 mm", color="white", fontsize=8)
        ax.set_title(title, fontsize=8)
        ax.set_axis_off()
    fig.suptitle(suptitle, fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    print("wrote", path)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--patient", type=int, default=0)
    ap.add_argument("--size", type=int, default=5000, help="full render, longer side (px)")
    ap.add_argument("--out", default="docs/img")
    ap.add_argument(
        "--usd",
        default=None,
        help="also write the branch-entry episode (every step) to this .usda/.usdc",
    )
    args = ap.parse_args(argv)
    import warp as wp

    wp.config.quiet = True
    from endonav.vessel_builder.synth import synth_patient

    tree = synth_patient(args.patient)[0]
    renderer = CropRenderer(tree, "AP", args.size)
    out = Path(args.out)
    print("branch entry:", branch_entry(tree, out, renderer, usd=args.usd))
    print("rotated tip:", rotated_tip(tree, out, renderer))


if __name__ == "__main__":
    main()
