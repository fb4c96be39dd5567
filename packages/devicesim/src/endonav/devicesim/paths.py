"""Insertion paths: the polylines along which devices are pre-inserted at a reset.

A centerline path through a vessel tree has corners where one branch leaves another (a Slicer
T-junction joins a child curve to a point of its parent, so the path turns 60-80 degrees
there in the stEVE patient). A rod laid along such a corner starts with a kink that the solver
undoes in a few substeps with large, fast motion (the catheter's distal segment was stretched
27x in the first substep of one real-patient reset, and the environment faulted).
:func:`smooth_path` rounds those corners inside the lumen before the devices are laid.
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter1d


def smooth_path(path: np.ndarray, access_direction=None, sigma: float = 3.0, step: float = 0.5,
                tubes=None, clearance: float = 0.6) -> np.ndarray:
    """``path`` (k, 3, from the insertion point) resampled every ``step`` mm and smoothed by a
    Gaussian of ``sigma`` mm of arc length; the first point stays at the insertion point.
    Before the start the path is continued along ``access_direction`` (the devices arrive on
    that axis; default: the first segment's direction) so the smoothing does not bend the
    entry; past the end it is continued straight. With ``tubes`` (a
    :class:`~endonav.devicesim.vessels.TubeSet`) the result must lie ``clearance`` mm inside
    the lumen everywhere; otherwise sigma is halved (down to sigma / 4) and, failing that, the
    path is returned resampled but unsmoothed. Arc length shrinks by the corners cut (a few
    tenths of a mm per corner)."""
    path = np.asarray(path, dtype=np.float64)
    if path.ndim != 2 or path.shape[1] != 3 or len(path) < 2 or not np.all(np.isfinite(path)):
        raise ValueError("smooth_path: path must be a finite (k >= 2, 3) polyline")
    if not (np.isfinite(sigma) and sigma >= 0 and np.isfinite(step) and step > 0):
        raise ValueError(f"smooth_path: sigma = {sigma!r} must be >= 0 and step = {step!r} > 0")
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    if arc[-1] <= 0:
        raise ValueError("smooth_path: the path has zero length")
    count = max(int(np.ceil(arc[-1] / step)), 2)
    a = np.linspace(0.0, arc[-1], count + 1)
    pts = np.stack([np.interp(a, arc, path[:, k]) for k in range(3)], axis=1)
    h = arc[-1] / count
    access = pts[1] - pts[0] if access_direction is None else np.asarray(access_direction, float)
    access = access / np.linalg.norm(access)
    out_dir = pts[-1] - pts[-2]
    out_dir = out_dir / max(np.linalg.norm(out_dir), 1e-12)
    for s in (sigma, sigma / 2, sigma / 4):
        if s <= 0:
            break
        pad = int(np.ceil(4.0 * s / h))
        ramp = h * np.arange(1, pad + 1)[:, None]
        full = np.vstack([pts[0] - access * ramp[::-1], pts, pts[-1] + out_dir * ramp])
        smooth = gaussian_filter1d(full, s / h, axis=0, mode="nearest")[pad:pad + len(pts)]
        smooth[0] = pts[0]
        if tubes is None or np.all(tubes.signed_distance(smooth[1:]) < -clearance):
            return smooth
    return pts
