"""Fluoroscopy-like pictures of a patient, and the projection the navigation task observes with.

:func:`project` is a parallel projection onto a C-arm's detector, in the patient's frame
(``tree.frame``), in millimetres. In the AP view the detector faces the patient's front, image
up is the patient's head, and by radiological convention the patient's left is on the image
*right*. ``"LAT"`` is a left lateral (the detector at the patient's left; the patient faces
image left). Any C-arm angle is ``(lao_deg, cranial_deg)``: rotation about the head-foot axis
towards the patient's left (LAO, negative for RAO; LAO 90 is LAT), then tilt towards the head
(cranial, negative for caudal).

:func:`angiogram` rasterises the contrast a digital subtraction angiogram would show: each
pixel's ray crosses each vessel along a chord ``2 sqrt(r^2 - d^2)``; the chords of different
branches add up (vessels overlapping in projection look denser) and the pixel transmits
``exp(-MU_CONTRAST * thickness)``. :func:`render_patient` draws that with labels, task regions,
the insertion and a scale bar into a PNG.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from .tree import CoordinateFrame, Label, VesselTree

# Attenuation of iodinated contrast per mm of lumen, chosen so a 25 mm thick aorta transmits
# about a quarter of the beam and an 8 mm carotid about two thirds (a DSA-like grey range).
MU_CONTRAST = 0.055
# Devices (platinum/nitinol, radiopaque) are far darker than contrast per mm.
MU_DEVICE = 1.5
DEVICE_RADIUS_MM = 0.45  # a 0.035" guidewire
BACKGROUND = 0.84  # transmitted intensity with no vessel in the way

START_COLOUR = "#2ca02c"
FINISH_COLOUR = "#ff7f0e"
LABEL_COLOUR = "#1f3b99"


def view_axes(frame: CoordinateFrame, view: str | tuple[float, float] = "AP"
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Image right, image up and towards-the-detector unit vectors in file coordinates."""
    sup, left, ant = (np.asarray(a, dtype=float) for a in
                      (frame.superior, frame.left, frame.anterior))
    if isinstance(view, str):
        key = view.upper()
        if key == "AP":
            lao, cran = 0.0, 0.0
        elif key in ("LAT", "LLAT"):
            lao, cran = 90.0, 0.0
        else:
            raise ValueError(f"view must be 'AP', 'LAT' or (lao_deg, cranial_deg), not {view!r}")
    else:
        lao, cran = (float(x) for x in view)
    a, c = math.radians(lao), math.radians(cran)
    towards = math.cos(a) * ant + math.sin(a) * left  # from the patient to the detector
    right = math.cos(a) * left - math.sin(a) * ant
    up = math.cos(c) * sup - math.sin(c) * towards
    towards = math.cos(c) * towards + math.sin(c) * sup
    return right, up, towards


def project(points: np.ndarray, frame: CoordinateFrame,
            view: str | tuple[float, float] = "AP") -> tuple[np.ndarray, np.ndarray]:
    """Image coordinates ``(u, v)`` in mm of ``points`` (..., 3): u to the image right, v up.

    A parallel projection (no magnification) through the file origin; see the module docstring
    for the views.
    """
    right, up, _ = view_axes(frame, view)
    p = np.asarray(points, dtype=float)
    return p @ right, p @ up


class _Canvas:
    """One branch's chord length and the ray depth of that chord's centre, over its own box."""

    def __init__(self, r0: int, r1: int, c0: int, c1: int):
        self.r0, self.r1, self.c0, self.c1 = r0, r1, c0, c1
        self.chord = np.zeros((r1 - r0, c1 - c0))
        self.depth = np.zeros((r1 - r0, c1 - c0))


def _pixel_box(shape, x0, y0, px, lo, hi) -> tuple[int, int, int, int]:
    h, w = shape
    c0 = max(0, int(math.floor((lo[0] - x0) / px)))
    c1 = min(w, int(math.ceil((hi[0] - x0) / px)) + 1)
    r0 = max(0, int(math.floor((y0 - hi[1]) / px)))
    r1 = min(h, int(math.ceil((y0 - lo[1]) / px)) + 1)
    return r0, r1, c0, c1


def _chord_into(canvas: _Canvas, x0: float, y0: float, px: float,
                a: np.ndarray, b: np.ndarray, ra: float, rb: float) -> None:
    """Max-accumulate the chord through one tapered, sphere-capped segment a->b into canvas.

    ``a``, ``b`` are (u, v, depth) in mm; pixel ``[row, col]`` of the whole image has its
    centre at ``(x0 + col * px, y0 - row * px)``.
    """
    r = max(ra, rb)
    lo = np.minimum(a[:2], b[:2]) - r
    hi = np.maximum(a[:2], b[:2]) + r
    r0, r1, c0, c1 = _pixel_box((canvas.r1, canvas.c1), x0, y0, px, lo, hi)
    r0, c0 = max(r0, canvas.r0), max(c0, canvas.c0)
    if c0 >= c1 or r0 >= r1:
        return
    xs = x0 + np.arange(c0, c1) * px
    ys = y0 - np.arange(r0, r1) * px
    qx, qy = np.meshgrid(xs - a[0], ys - a[1])
    d = b[:2] - a[:2]
    dd = float(d @ d)
    t = np.clip((qx * d[0] + qy * d[1]) / dd, 0.0, 1.0) if dd > 0 else np.zeros_like(qx)
    dist2 = (qx - t * d[0]) ** 2 + (qy - t * d[1]) ** 2
    rad = ra + (rb - ra) * t
    chord = 2.0 * np.sqrt(np.maximum(rad * rad - dist2, 0.0))
    sl = (slice(r0 - canvas.r0, r1 - canvas.r0), slice(c0 - canvas.c0, c1 - canvas.c0))
    better = chord > canvas.chord[sl]
    canvas.chord[sl][better] = chord[better]
    canvas.depth[sl][better] = (a[2] + (b[2] - a[2]) * t)[better]


def _image_grid(tree: VesselTree, view, size_px: int, margin: float = 0.06):
    """Extent of the picture (mm) and its pixel size, from the projected lumen's bounds."""
    us, vs, rs = [], [], []
    for b in tree.branches:
        u, v = project(b.points, tree.frame, view)
        us.append(u)
        vs.append(v)
        rs.append(b.radii)
    u, v, r = np.concatenate(us), np.concatenate(vs), np.concatenate(rs)
    umin, umax = float(np.min(u - r)), float(np.max(u + r))
    vmin, vmax = float(np.min(v - r)), float(np.max(v + r))
    pad = margin * max(umax - umin, vmax - vmin)
    umin, umax, vmin, vmax = umin - pad, umax + pad, vmin - pad, vmax + pad
    mm_per_px = max(umax - umin, vmax - vmin) / size_px
    w = max(1, int(math.ceil((umax - umin) / mm_per_px)))
    h = max(1, int(math.ceil((vmax - vmin) / mm_per_px)))
    return umin, vmax, mm_per_px, w, h


def _meetings(tree: VesselTree) -> dict[int, list[str]]:
    """For each node where several branches meet, their names."""
    at: dict[int, list[str]] = {}
    for b in tree.branches:
        at.setdefault(b.start_node, []).append(b.name)
        at.setdefault(b.end_node, []).append(b.name)
    return {n: names for n, names in at.items() if len(names) > 1}


def _end_radius(b, node: int) -> float:
    return float(b.radii[0] if b.start_node == node else b.radii[-1])


def _union_length(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Per pixel, the length of the union of intervals ``[lo[k], hi[k]]`` (inf = no interval)."""
    order = np.argsort(lo, axis=0)
    lo = np.take_along_axis(lo, order, axis=0)
    hi = np.take_along_axis(hi, order, axis=0)
    total = np.zeros(lo.shape[1:])
    reach = np.full(lo.shape[1:], -np.inf)
    for k in range(lo.shape[0]):
        valid = np.isfinite(lo[k])
        with np.errstate(invalid="ignore"):  # inf - inf where there is no interval
            gain = hi[k] - np.maximum(lo[k], reach)
        total += np.where(valid & (gain > 0), gain, 0.0)
        reach = np.where(valid, np.maximum(reach, hi[k]), reach)
    return total


def angiogram(tree: VesselTree, view: str | tuple[float, float] = "AP", size_px: int = 900,
              devices: Sequence[np.ndarray] | Mapping[str, np.ndarray] | None = None,
              ) -> tuple[np.ndarray, tuple[float, float, float, float]]:
    """A DSA-like transmission image (1 = no attenuation) and its extent ``(u0, u1, v0, v1)``.

    ``size_px`` is the longer side. ``devices`` are polylines (n, 3) in file coordinates drawn
    as radiopaque wires. The image's row 0 is the top (most superior in AP).
    """
    u0, v1, px, w, h = _image_grid(tree, view, size_px)
    _, _, towards = view_axes(tree.frame, view)
    canvases: dict[str, _Canvas] = {}
    for b in tree.branches:  # within a branch: max, so its own joints are not counted twice
        u, v = project(b.points, tree.frame, view)
        uvd = np.stack([u, v, b.points @ towards], axis=1)
        r = float(b.radii.max())
        box = _pixel_box((h, w), u0, v1, px, uvd[:, :2].min(0) - r, uvd[:, :2].max(0) + r)
        canvas = canvases[b.name] = _Canvas(*box)
        for i in range(len(uvd) - 1):
            _chord_into(canvas, u0, v1, px, uvd[i], uvd[i + 1], b.radii[i], b.radii[i + 1])
    thickness = np.zeros((h, w))
    for c in canvases.values():  # different branches add up: overlapping vessels look denser
        thickness[c.r0:c.r1, c.c0:c.c1] += c.chord
    # ... except near a node, where the branches meeting there share lumen: count it once.
    for node, names in _meetings(tree).items():
        r = 2.0 * max(_end_radius(tree.branch(n), node) for n in names)
        nu, nv = project(tree.nodes[node], tree.frame, view)
        r0, r1, c0, c1 = _pixel_box((h, w), u0, v1, px, np.array([nu - r, nv - r]),
                                    np.array([nu + r, nv + r]))
        if r0 >= r1 or c0 >= c1:
            continue
        lo = np.full((len(names), r1 - r0, c1 - c0), np.inf)
        hi = np.full_like(lo, np.inf)
        total = np.zeros(lo.shape[1:])
        for k, name in enumerate(names):
            c = canvases[name]
            a0, a1, b0, b1 = max(r0, c.r0), min(r1, c.r1), max(c0, c.c0), min(c1, c.c1)
            if a0 >= a1 or b0 >= b1:
                continue
            chord = c.chord[a0 - c.r0:a1 - c.r0, b0 - c.c0:b1 - c.c0]
            depth = c.depth[a0 - c.r0:a1 - c.r0, b0 - c.c0:b1 - c.c0]
            inside = chord > 0
            sub = (slice(a0 - r0, a1 - r0), slice(b0 - c0, b1 - c0))
            lo[k][sub] = np.where(inside, depth - chord / 2, np.inf)
            hi[k][sub] = np.where(inside, depth + chord / 2, np.inf)
            total[sub] += chord
        thickness[r0:r1, c0:c1] -= total - _union_length(lo, hi)
    np.maximum(thickness, 0.0, out=thickness)
    dense = np.zeros_like(thickness)
    if devices is not None:
        items = devices.values() if isinstance(devices, Mapping) else devices
        r = max(DEVICE_RADIUS_MM, 0.6 * px)
        for pts in items:
            p = np.asarray(pts, dtype=float)
            u, v = project(p, tree.frame, view)
            uvd = np.stack([u, v, p @ towards], axis=1)
            box = _pixel_box((h, w), u0, v1, px, uvd[:, :2].min(0) - r, uvd[:, :2].max(0) + r)
            canvas = _Canvas(*box)
            for i in range(len(uvd) - 1):
                _chord_into(canvas, u0, v1, px, uvd[i], uvd[i + 1], r, r)
            dense[canvas.r0:canvas.r1, canvas.c0:canvas.c1] += canvas.chord
    image = BACKGROUND * np.exp(-MU_CONTRAST * thickness - MU_DEVICE * dense)
    return image, (u0, u0 + w * px, v1 - h * px, v1)


def _nice_length(span_mm: float) -> float:
    for step in (5, 10, 20, 25, 50, 100, 200, 250, 500):
        if step >= 0.15 * span_mm:
            return float(step)
    return 1000.0


def _label_anchor(tree: VesselTree, label: str) -> np.ndarray:
    """Mid-length point of the chain of branches carrying ``label``."""
    chain = tree.with_label(label)
    total = sum(b.length for b in chain)
    s = 0.5 * total
    for b in chain:
        if s <= b.length:
            return b.point_at(s)
        s -= b.length
    return chain[-1].point_at(chain[-1].length)


def uv_mid(tree: VesselTree, view) -> float:
    """Image u of the body's midline: the mean u of the aorta (of everything, without one)."""
    chain = tree.with_label(Label.AORTA) or list(tree.branches)
    u, _ = project(np.concatenate([b.points for b in chain]), tree.frame, view)
    return float(np.mean(u))


def render_patient(tree: VesselTree, path_png: str | Path, regions: Mapping | None = None,
                   view: str | tuple[float, float] = "AP",
                   devices: Sequence[np.ndarray] | Mapping[str, np.ndarray] | None = None,
                   size_px: int = 900, title: str | None = None) -> Path:
    """Draw ``tree`` as an annotated fluoroscopy-like projection into ``path_png``.

    Vessels show as contrast (darker where thicker or overlapping), labelled at their
    mid-length (branches labelled ``other`` are not); task regions are drawn along the
    centerline, start regions dashed green and target regions orange with the task's name;
    the insertion is an arrow; a scale bar gives millimetres. R and L mark the patient's sides.
    """
    import matplotlib.patheffects as pe
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    image, extent = angiogram(tree, view, size_px, devices)
    h, w = image.shape
    dpi = 100
    fig = Figure(figsize=(w / dpi + 0.4, h / dpi + 0.7), dpi=dpi, facecolor="#202020")
    FigureCanvasAgg(fig)
    ax = fig.add_axes((0.2 / (w / dpi + 0.4), 0.2 / (h / dpi + 0.7),
                       (w / dpi) / (w / dpi + 0.4), (h / dpi) / (h / dpi + 0.7)))
    rng = np.random.default_rng(0)  # quantum mottle, fixed so pictures are reproducible
    shown = np.clip(image + rng.normal(0.0, 0.012, image.shape), 0.0, 1.0)
    ax.imshow(shown, cmap="gray", vmin=0.0, vmax=1.0, extent=extent, interpolation="bilinear")
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])
    ax.set_axis_off()
    halo = [pe.withStroke(linewidth=3, foreground="white")]
    span = max(extent[1] - extent[0], extent[3] - extent[2])
    font = max(7, min(11, int(size_px / 90)))

    mid = float(uv_mid(tree, view))
    renderer = fig.canvas.get_renderer()
    placed = []  # window boxes of the texts placed so far

    def place(text, xy, dx, dy=0.0, **kw):
        """Annotate ``xy`` with ``text`` offset (dx, dy) points, shifted up/down to not overlap."""
        for shift in (0, 10, -10, 20, -20, 30, -30, 40, -40):
            ann = ax.annotate(text, xy, xytext=(dx, dy + shift), textcoords="offset points",
                              va="center", **kw)
            box = ann.get_window_extent(renderer).expanded(1.05, 1.1)
            if not any(box.overlaps(other) for other in placed):
                break
            ann.remove()
        else:
            ann = ax.annotate(text, xy, xytext=(dx, dy), textcoords="offset points",
                              va="center", **kw)
            box = ann.get_window_extent(renderer)
        placed.append(box)
        return ann

    def uv(p):
        u, v = project(np.asarray(p, dtype=float), tree.frame, view)
        return u, v

    # Task regions: targets (finish) solid, starts dashed, each target named.
    named_finish = set()
    for task, region in (regions or {}).items():
        for iv in region.start:
            b = tree.branch(iv.branch)
            s = np.linspace(iv.s0, iv.s1, max(2, int((iv.s1 - iv.s0) / 0.5) + 2))
            u, v = uv(b.point_at(s))
            ax.plot(u, v, color=START_COLOUR, lw=4.5, ls=(0, (2, 1.2)), alpha=0.9,
                    solid_capstyle="butt", zorder=3)
        for iv in region.finish:
            b = tree.branch(iv.branch)
            s = np.linspace(iv.s0, iv.s1, max(2, int((iv.s1 - iv.s0) / 0.5) + 2))
            u, v = uv(b.point_at(s))
            ax.plot(u, v, color=FINISH_COLOUR, lw=3.0, alpha=0.95, solid_capstyle="butt",
                    zorder=4)
        if region.finish:
            iv = max(region.finish, key=lambda x: x.length)
            u, v = uv(tree.branch(iv.branch).point_at(0.5 * (iv.s0 + iv.s1)))
            key = (round(float(u)), round(float(v)))
            if key not in named_finish:
                named_finish.add(key)
                inner = -1 if u < mid else 1  # outwards, beside its vessel
                place(task, (u, v), 8 * inner, ha="left" if inner > 0 else "right",
                      color=FINISH_COLOUR, fontsize=font, fontweight="bold",
                      path_effects=[pe.withStroke(linewidth=3, foreground="black")], zorder=6)

    # Anatomical labels at each labelled chain's mid-length.
    for label in tree.labels:
        if label == Label.OTHER:
            continue
        u, v = uv(_label_anchor(tree, label))
        outer = -1 if u < mid else 1  # outwards, away from the midline
        place(str(label), (u, v), 8 * outer, ha="left" if outer > 0 else "right",
              color=LABEL_COLOUR, fontsize=font, path_effects=halo, zorder=5)
        ax.plot([u], [v], "o", ms=2.5, color=LABEL_COLOUR, zorder=5)

    # The insertion: an arrow into the vessel along the insertion direction.
    p, d = tree.insertion_point, tree.insertion_direction
    u0_, v0_ = uv(p)
    u1_, v1_ = uv(p + d * 0.06 * span)
    if math.hypot(u1_ - u0_, v1_ - v0_) < 1e-3 * span:  # seen end-on: just a marker
        u1_, v1_ = u0_, v0_ + 0.04 * span
    ax.annotate("", xy=(u1_, v1_), xytext=(2 * u0_ - u1_, 2 * v0_ - v1_),
                arrowprops={"arrowstyle": "-|>", "color": "#d62728", "lw": 2}, zorder=6)
    place("insertion", (u0_, v0_), 8, -12, color="#d62728", fontsize=font, path_effects=halo,
          zorder=6)

    # Devices, if any, are already dark wires in the image; outline their tips.
    if devices is not None:
        items = devices.values() if isinstance(devices, Mapping) else devices
        for pts in items:
            u, v = uv(np.asarray(pts, dtype=float)[-1])
            ax.plot([u], [v], "o", ms=5, mfc="none", mec="#d62728", zorder=6)

    # Scale bar, bottom left.
    bar = _nice_length(extent[1] - extent[0])
    x0 = extent[0] + 0.04 * (extent[1] - extent[0])
    y0 = extent[2] + 0.04 * (extent[3] - extent[2])
    ax.plot([x0, x0 + bar], [y0, y0], color="black", lw=3, solid_capstyle="butt", zorder=6)
    ax.text(x0 + bar / 2, y0 + 0.012 * span, f"{bar:g} mm", ha="center", va="bottom",
            fontsize=font, path_effects=halo, zorder=6)

    # Side markers and the view, as on a fluoroscopy monitor.
    right, _, _ = view_axes(tree.frame, view)
    left_axis = np.asarray(tree.frame.left, dtype=float)
    side = float(right @ left_axis)
    name = view if isinstance(view, str) else f"LAO {view[0]:g} / CRAN {view[1]:g}"
    for xpos, ha, sign in ((0.02, "left", -1), (0.98, "right", 1)):
        if abs(side) > 0.3:
            letter = "L" if sign * side > 0 else "R"
        else:
            ant = float(right @ np.asarray(tree.frame.anterior, dtype=float))
            letter = "A" if sign * ant > 0 else "P"
        ax.text(xpos, 0.98, letter, transform=ax.transAxes, ha=ha, va="top", fontsize=font + 4,
                fontweight="bold", color="white",
                path_effects=[pe.withStroke(linewidth=3, foreground="black")])
    ax.text(0.5, 0.98, title if title is not None else f"{tree.name}  ({name})",
            transform=ax.transAxes, ha="center", va="top", fontsize=font, color="white",
            path_effects=[pe.withStroke(linewidth=3, foreground="black")])
    handles = []
    if regions:
        from matplotlib.lines import Line2D

        handles = [Line2D([], [], color=START_COLOUR, lw=4, ls=(0, (2, 1.2)), label="start"),
                   Line2D([], [], color=FINISH_COLOUR, lw=3, label="target")]
        ax.legend(handles=handles, loc="lower right", fontsize=font, framealpha=0.8)

    path = Path(path_png)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi, facecolor=fig.get_facecolor())
    return path
