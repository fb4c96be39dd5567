"""The observation: 2D fluoroscopic tracking of the guidewire tip (paper, eq. obs).

    o_t = [p_t, p_{t-1}, p_goal, a_{t-1}]      18 numbers

``p_t`` holds the image coordinates of three points on the guidewire: its distal tip and the
points 2 mm and 4 mm behind it *along the wire* (material coordinates 0, 2, 4 mm, interpolated
between the rod's vertices), as ``(u_tip, v_tip, u_2, v_2, u_4, v_4)``. ``p_goal`` is the
target's image position and ``a_{t-1}`` the previous action (in [-1, 1]).

Projection: the C-arm projection of ``vessel_builder.render.project`` (parallel, AP by
default; any ``(lao_deg, cranial_deg)`` or "LAT"): ``u`` to the image right (the patient's
left in AP), ``v`` up (the head).

Normalisation: per patient, ``(uv - c) / h`` with ``c`` the centre of the box holding the
projected lumen (over all of the patient's augmentation variants) and ``h`` half its *longer*
side. One scale for both axes keeps angles and the aspect ratio; every point inside the lumen
maps into [-1, 1] (the values are clipped there). A unit is therefore about 300-350 mm for a
groin-to-head patient (half its height), the same for every point of one patient.
"""

from __future__ import annotations

import numpy as np
import torch

from endonav.vessel_builder.render import view_axes

TRACKED_MM = (0.0, 2.0, 4.0)  # paper: three points 2 mm apart starting at the tip
OBS_SIZE = 18
_QUERIES: dict = {}  # points_along's material coordinates per (at, dtype, device)


def points_along(positions: torch.Tensor, material: torch.Tensor,
                 at: tuple[float, ...] = TRACKED_MM) -> torch.Tensor:
    """Points at material coordinates ``at`` (mm from the tip) on each rod.

    ``positions`` [E, n, 3] and ``material`` [E, n] (ascending from 0 at the tip). Returns
    [E, len(at), 3]; a coordinate beyond the rod's end gives its last vertex.
    """
    key = (tuple(float(x) for x in at), material.dtype, material.device)
    q = _QUERIES.get(key)
    if q is None:  # made once: a host-to-device copy per call would sync a CUDA stream
        q = _QUERIES[key] = torch.tensor(key[0], dtype=material.dtype, device=material.device)
    q = q.expand(material.shape[0], -1).contiguous()
    n = material.shape[1]
    hi = torch.searchsorted(material.contiguous(), q).clamp(1, n - 1)
    lo = hi - 1
    u_lo = torch.gather(material, 1, lo)
    u_hi = torch.gather(material, 1, hi)
    t = ((q - u_lo) / (u_hi - u_lo).clamp_min(1e-9)).clamp(0.0, 1.0).unsqueeze(-1)
    x_lo = torch.gather(positions, 1, lo.unsqueeze(-1).expand(-1, -1, 3))
    x_hi = torch.gather(positions, 1, hi.unsqueeze(-1).expand(-1, -1, 3))
    return x_lo + t * (x_hi - x_lo)


class Fluoroscope:
    """Projection and normalisation for every vasculature the environment holds.

    ``trees[g]`` is vasculature ``g`` and ``patient_of[g]`` its patient (variants of one patient
    share its normalisation box).
    """

    def __init__(self, trees, patient_of, view="AP", device="cpu") -> None:
        self.view = view
        patient_of = np.asarray(patient_of, dtype=np.int64)
        axes = np.zeros((len(trees), 2, 3))
        lo = np.full((patient_of.max() + 1, 2), np.inf)
        hi = np.full((patient_of.max() + 1, 2), -np.inf)
        for g, tree in enumerate(trees):
            right, up, _ = view_axes(tree.frame, view)
            axes[g] = (right, up)
            for b in tree.branches:
                uv = b.points @ axes[g].T
                p = patient_of[g]
                lo[p] = np.minimum(lo[p], (uv - b.radii[:, None]).min(0))
                hi[p] = np.maximum(hi[p], (uv + b.radii[:, None]).max(0))
        centre = 0.5 * (lo + hi)
        half = 0.5 * (hi - lo).max(axis=1)
        self.axes = torch.as_tensor(axes, dtype=torch.float32, device=device)
        self.centre = torch.as_tensor(centre[patient_of], dtype=torch.float32, device=device)
        self.half = torch.as_tensor(half[patient_of], dtype=torch.float32, device=device)

    def image_mm(self, points: torch.Tensor, graph: torch.Tensor) -> torch.Tensor:
        """Image coordinates (mm) of ``points`` [E, k, 3] seen in each env's vasculature."""
        return torch.einsum("eij,ekj->eki", self.axes[graph], points)

    def normalise(self, uv_mm: torch.Tensor, graph: torch.Tensor) -> torch.Tensor:
        """[E, k, 2] mm -> [-1, 1] (module docstring)."""
        out = (uv_mm - self.centre[graph].unsqueeze(1)) / self.half[graph].view(-1, 1, 1)
        return out.clamp(-1.0, 1.0)

    def __call__(self, points: torch.Tensor, graph: torch.Tensor) -> torch.Tensor:
        """Normalised image coordinates [E, 2 k] of points [E, k, 3]."""
        return self.normalise(self.image_mm(points, graph), graph).flatten(1)


def observation(p_t: torch.Tensor, p_prev: torch.Tensor, p_goal: torch.Tensor,
                a_prev: torch.Tensor) -> torch.Tensor:
    """eq. (obs): [p_t, p_{t-1}, p_goal, a_{t-1}], float32 [E, 18]."""
    return torch.cat([p_t, p_prev, p_goal, a_prev], dim=1).to(torch.float32)
