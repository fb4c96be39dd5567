"""The lumen mesh: a watertight union of radius-swept tubes whose volume matches the anatomy."""

from __future__ import annotations

import math

import numpy as np
import pytest

from endonav.vessel_builder.mesh import lumen_mesh
from endonav.vessel_builder.tree import VesselTree


def straight(length=100.0, radius=5.0, n=51):
    z = np.linspace(0.0, length, n)
    return np.stack([np.zeros(n), np.zeros(n), z], axis=1)


def arc(radius_of_curvature, angle, n, centre=(0.0, 0.0, 0.0)):
    t = np.linspace(0.0, angle, n)
    return np.asarray(centre) + radius_of_curvature * np.stack(
        [np.cos(t), np.sin(t), np.zeros(n)], axis=1)


def y_tree():
    trunk = straight(60.0, n=31)
    top = trunk[-1]
    left = top + np.stack([np.linspace(0, 30, 16), np.zeros(16), np.linspace(0, 40, 16)], 1)
    right = top + np.stack([np.linspace(0, -25, 16), np.zeros(16), np.linspace(0, 45, 16)], 1)
    return VesselTree.from_rooted_polylines([
        ("trunk", "aorta", trunk, np.full(31, 6.0), None),
        ("left", "LCCA", left, np.linspace(4.0, 3.0, 16), "trunk"),
        ("right", "RCCA", right, np.linspace(4.0, 3.0, 16), "trunk"),
    ])


def vascular_tree(seed=0, n_branches=30, total_mm=2000.0, spacing_mm=1.5):
    """A random tree of the dataset's size: ~30 branches, ~2000 mm, radii 1.5-15 mm."""
    rng = np.random.default_rng(seed)
    recs, ends, radius_at_end = [], {}, {}
    per = total_mm / n_branches
    for i in range(n_branches):
        parent = None if i == 0 else f"b{rng.integers(0, i)}"
        start = np.zeros(3) if parent is None else ends[parent]
        r0 = 15.0 if parent is None else max(1.5, radius_at_end[parent] * rng.uniform(0.5, 0.9))
        n = int(per / spacing_mm) + 1
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        pts = [start]
        for _ in range(n - 1):  # a smooth random walk (bends of a few degrees per point)
            d = d + rng.normal(scale=0.08, size=3)
            d /= np.linalg.norm(d)
            pts.append(pts[-1] + spacing_mm * d)
        pts = np.array(pts)
        rad = np.linspace(r0, max(1.5, 0.8 * r0), n)
        recs.append((f"b{i}", "other", pts, rad, parent))
        ends[f"b{i}"], radius_at_end[f"b{i}"] = pts[-1], rad[-1]
    return VesselTree.from_rooted_polylines(recs, name=f"random{seed}")


def winding_number(mesh, point):
    """Solid angle of the closed surface seen from ``point`` over 4 pi (van Oosterom-Strackee)."""
    a, b, c = (mesh.vertices[mesh.faces[:, k]] - point for k in range(3))
    la, lb, lc = (np.linalg.norm(x, axis=1) for x in (a, b, c))
    det = np.einsum("ij,ij->i", a, np.cross(b, c))
    div = (la * lb * lc + np.einsum("ij,ij->i", a, b) * lc + np.einsum("ij,ij->i", b, c) * la
           + np.einsum("ij,ij->i", c, a) * lb)
    return float(2 * np.arctan2(det, div).sum() / (4 * np.pi))


@pytest.mark.parametrize("segments", [8, 24, 48])
def test_straight_tube_holds_pi_r2_l(segments):
    r, length = 5.0, 100.0
    mesh = lumen_mesh(VesselTree.tube(straight(length, r), r), segments_per_circle=segments)
    assert mesh.is_watertight
    assert mesh.volume == pytest.approx(math.pi * r**2 * length, rel=0.01)


def test_tapered_tube_holds_a_frustum():
    r0, r1, length = 6.0, 3.0, 80.0
    mesh = lumen_mesh(VesselTree.tube(straight(length, n=41), np.linspace(r0, r1, 41)))
    frustum = math.pi * length * (r0**2 + r0 * r1 + r1**2) / 3
    assert mesh.volume == pytest.approx(frustum, rel=0.01)


def test_bent_tube_holds_pi_r2_times_centerline_length():
    # Pappus: a tube bent along an arc (radius of curvature > r) keeps the volume pi r^2 L.
    r, big_r = 3.0, 20.0
    pts = arc(big_r, math.pi / 2, 60)
    mesh = lumen_mesh(VesselTree.tube(pts, r))
    assert mesh.is_watertight
    assert mesh.volume == pytest.approx(math.pi * r**2 * big_r * math.pi / 2, rel=0.01)


def test_y_tree_union_is_watertight_and_counts_the_overlap_once():
    tree = y_tree()
    mesh = lumen_mesh(tree)
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.body_count == 1
    tubes = [lumen_mesh(VesselTree.tube(b.points, b.radii)).volume for b in tree.branches]
    assert max(tubes) < mesh.volume < sum(tubes)


def test_inward_flips_the_signed_volume():
    tree = y_tree()
    out, inward = lumen_mesh(tree), lumen_mesh(tree, inward=True)
    assert out.volume > 0
    assert inward.volume == pytest.approx(-out.volume)
    assert inward.is_watertight


@pytest.mark.parametrize("case", ["kink", "tight_bend", "self_crossing_loop"])
def test_awkward_centerlines_still_mesh_watertight(case):
    if case == "kink":  # a 90 degree corner: no mitre, a sphere fills the joint
        pts = np.array([[0, 0, 0], [0, 0, 30], [30, 0, 30]], float)
        r = 4.0
    elif case == "tight_bend":  # bend radius 3 mm < vessel radius 5 mm: rings cross
        pts, r = arc(3.0, math.pi, 20), 5.0
    else:  # a coil whose tube runs back through itself
        t = np.linspace(0, 2.2 * math.pi, 120)
        pts = np.stack([10 * np.cos(t), 10 * np.sin(t), 2 * t], axis=1)
        r = 4.0
    mesh = lumen_mesh(VesselTree.tube(pts, r))
    assert mesh.is_watertight
    assert mesh.body_count == 1
    assert mesh.volume > 0


def test_resolution_is_the_callers():
    tree = VesselTree.tube(np.array([[0, 0, 0], [0, 0, 40.0]]), 3.0)
    coarse = lumen_mesh(tree, segments_per_circle=12, max_edge_mm=40.0)
    fine = lumen_mesh(tree, segments_per_circle=48, max_edge_mm=2.0)
    assert len(fine.faces) > 4 * len(coarse.faces)
    assert fine.edges_unique_length.max() < coarse.edges_unique_length.max()


def test_a_dataset_sized_patient_meshes_watertight():
    # meshing speed is measured by tools/bench/dataset_build.py, not here
    tree = vascular_tree()
    assert 1900 < tree.total_length < 2100 and len(tree.branches) == 30
    mesh = lumen_mesh(tree)
    assert mesh.is_watertight and mesh.volume > 0


def test_bad_resolution_is_refused():
    tree = VesselTree.tube(straight(), 5.0)
    with pytest.raises(ValueError, match="segments_per_circle"):
        lumen_mesh(tree, segments_per_circle=2)
    with pytest.raises(ValueError, match="max_edge_mm"):
        lumen_mesh(tree, max_edge_mm=0)


def test_the_real_patient_meshes_watertight_as_one_body(steve_tree):
    tree, _ = steve_tree
    mesh = lumen_mesh(tree)
    assert mesh.is_watertight and mesh.body_count == 1
    # centerline points lie inside the lumen: winding number 1 (0 outside)
    pts = np.concatenate([b.points[1:-1] for b in tree.branches])[::50]  # ends lie on caps
    assert np.allclose([winding_number(mesh, p) for p in pts], 1.0, atol=1e-6)
    assert winding_number(mesh, pts.max(0) + 50.0) == pytest.approx(0.0, abs=1e-6)


def test_a_densely_sampled_long_branch_keeps_its_volume():
    z = np.linspace(0.0, 1000.0, 2001)  # a point every 0.5 mm, gently winding
    tube = VesselTree.tube(np.stack([20 * np.sin(z / 50), np.zeros_like(z), z], 1), 3.0)
    mesh = lumen_mesh(tube)
    assert mesh.volume == pytest.approx(math.pi * 9 * tube.total_length, rel=0.01)
