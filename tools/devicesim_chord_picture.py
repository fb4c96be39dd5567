"""Picture of the chord-point containment (devicesim, SolverConfig.chord_points, crease_points).

    python tools/devicesim_chord_picture.py [--out docs/devicesim/chord_points_bend.png]

The geometry of ``test_long_segments_keep_their_chord_points_in_a_tight_bend``: a straight-tipped
wire of 15 vertices spread evenly over its inserted length (segments up to 10.6 mm) pushed 20 ->
148 mm through a 90 degree bend of 6 mm centreline radius in a 1.5 mm tube. Panels, left to
right: only the segment midpoints kept inside (``chord_points=1``, no crease points); 3 points on
segments over 4 mm (``chord_points=3``); the midpoint and each segment's crease point
(``crease_points``); both (the defaults). Each panel shows the step at which a point along a
segment (15 per segment checked) was farthest beyond the wall, and that point.
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import matplotlib
import numpy as np
import warp as wp

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from endonav.devicesim import (  # noqa: E402
    GUIDEWIRE_0035,
    ModelBuilder,
    SolverConfig,
    SolverCosseratDirect,
    TubeSet,
)

BEND = 6.0  # mm, centreline radius
RADIUS = 1.5  # mm, tube radius


def bend_polyline():
    pts = [[x, 0.0, 0.0] for x in np.arange(0.0, 40.0, 0.5)]
    pts += [[40.0 + BEND * np.sin(a), BEND - BEND * np.cos(a), 0.0]
            for a in np.linspace(0.0, np.pi / 2, 40)[1:]]
    pts += [[40.0 + BEND, y, 0.0] for y in np.arange(BEND + 0.5, BEND + 80.0, 0.5)]
    return np.array(pts)


def worst_step(tube, chord_points, crease, steps=24):
    """(worst penetration mm, vertices at that step, the worst point) over a 40 mm/s push."""
    dv = replace(GUIDEWIRE_0035, name="coarse", n_vertices=15, tip_arcs=())
    b = ModelBuilder([dv], initial_inserted=[20.0], uniform_spacing=True, friction=0.1)
    b.add_envs([b.add_vasculature(tube)])
    model = b.finalize("cpu")
    state, control = model.state(), model.control()
    control.translation_speed.assign(np.full(1, 40.0, np.float32))
    solver = SolverCosseratDirect(model, SolverConfig(chord_points=chord_points,
                                                               crease_points=crease))
    frac = np.linspace(0.0, 1.0, 17)[1:-1]
    worst = (-np.inf, None, None)
    for _ in range(steps):
        solver.step(state, state, control)
        x = state.positions.numpy()
        pts = (x[:-1, None] + frac[None, :, None] * np.diff(x, axis=0)[:, None]).reshape(-1, 3)
        pen = tube.signed_distance(pts) + dv.radius
        if pen.max() > worst[0]:
            worst = (float(pen.max()), x.copy(), pts[int(pen.argmax())])
    return worst


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="docs/devicesim/chord_points_bend.png")
    args = ap.parse_args(argv)
    wp.config.quiet = True
    pts = bend_polyline()
    tube = TubeSet.from_polyline(pts, np.full(len(pts), RADIUS))
    fig, axes = plt.subplots(1, 4, figsize=(18, 5))
    arc = np.linspace(0.0, np.pi / 2, 100)
    cases = ((1, False), (3, False), (1, True), (3, True))
    for ax, (chord_points, crease) in zip(axes, cases, strict=True):
        pen, x, point = worst_step(tube, chord_points, crease)
        for r in (BEND - RADIUS, BEND + RADIUS):  # the tube's walls in the bend's plane
            ax.plot(40.0 + r * np.sin(arc), BEND - r * np.cos(arc), "k-", lw=1)
        for y in (-RADIUS, RADIUS):
            ax.plot([0.0, 40.0], [y, y], "k-", lw=1)
        for xw in (40.0 + BEND - RADIUS, 40.0 + BEND + RADIUS):
            ax.plot([xw, xw], [BEND, BEND + 80.0], "k-", lw=1)
        ax.plot(x[:, 0], x[:, 1], "o-", color="tab:blue", ms=3, lw=1, label="wire (vertices)")
        ax.plot(point[0], point[1], "rx", ms=10, label=f"worst point {pen:.2f} mm beyond")
        ax.set_xlim(25, 55)
        ax.set_ylim(-5, 25)
        ax.set_aspect("equal")
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("y (mm)")
        ax.set_title(f"chord_points={chord_points}, crease_points={crease}")
        ax.legend(fontsize=8, loc="upper left")
    fig.suptitle("15-vertex wire pushed through a 6 mm bend (1.5 mm tube): the worst step")
    fig.savefig(args.out, dpi=90)
    print(args.out)


if __name__ == "__main__":
    main()
