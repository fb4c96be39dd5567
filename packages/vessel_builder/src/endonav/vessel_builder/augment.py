"""Training augmentation: scale a patient's height and width (paper: factors in [0.7, 1.3]).

Height is the patient's superior axis and width the left-right axis of the tree's
:class:`~endonav.vessel_builder.tree.CoordinateFrame`; the anterior-posterior depth and the
vessel radii stay as they are (the anatomy is stretched, the lumen is not), and the insertion
point does not move. The transform is one 3x3 matrix, so applying it per episode costs a matrix
product over the centerline points (tens of microseconds for a whole patient); a simulator can
apply :func:`augmentation_matrix` to its own arrays instead of rebuilding a tree.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .tree import TreeError, VesselTree

FACTOR_RANGE = (0.7, 1.3)  # paper, "Dataset": height and width scaled before each attempt


@dataclass(frozen=True)
class Augmentation:
    """Scale factors along the patient's superior (height) and left (width) axes."""

    height: float = 1.0
    width: float = 1.0

    def __post_init__(self) -> None:
        for name, v in (("height", self.height), ("width", self.width)):
            if not np.isfinite(v) or v <= 0:
                raise TreeError(f"augmentation {name} factor must be finite and > 0, got {v}")

    @classmethod
    def draw(cls, rng: np.random.Generator | int,
             factor_range: tuple[float, float] = FACTOR_RANGE) -> Augmentation:
        """Factors drawn uniformly from ``factor_range``; the same seed gives the same factors."""
        lo, hi = factor_range
        if not (0 < lo <= hi and np.isfinite(hi)):
            raise TreeError(f"augmentation range must satisfy 0 < low <= high, got {factor_range}")
        g = np.random.default_rng(rng) if not isinstance(rng, np.random.Generator) else rng
        h, w = g.uniform(lo, hi, size=2)
        return cls(float(h), float(w))


def augmentation_matrix(tree: VesselTree, aug: Augmentation) -> np.ndarray:
    """The 3x3 matrix that scales file coordinates along the patient axes (about the origin)."""
    axes = tree.frame.matrix()  # rows: superior, left, anterior (orthonormal)
    return axes.T @ np.diag([aug.height, aug.width, 1.0]) @ axes


def augment(tree: VesselTree, aug: Augmentation) -> VesselTree:
    """``tree`` stretched by ``aug`` about its insertion point; radii unchanged."""
    out = tree.transformed(augmentation_matrix(tree, aug), origin=tree.insertion_point,
                           radius_scale=1.0)
    meta = dict(out.metadata)
    meta["augmentation"] = {"height": aug.height, "width": aug.width}
    from dataclasses import replace

    return replace(out, metadata=meta)
