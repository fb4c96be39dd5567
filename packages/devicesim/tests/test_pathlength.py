"""Pathlength along the centerlines: a hand-computed Y-shaped tree, and the batched kernel
against the NumPy reference."""

import numpy as np
import torch
import warp as wp

from endonav.devicesim.pathlength import CenterlineGraph, PathLengthTables
from endonav.vessel_builder.tree import Branch, VesselTree


def y_tree():
    """Trunk 0 -> (0,0,100); left arm to (-30,0,140) (50 mm); right arm to (40,0,130) (50 mm)."""
    def line(a, b, n=11):
        return np.linspace(a, b, n)

    trunk = line([0, 0, 0], [0, 0, 100])
    left = line([0, 0, 100], [-30, 0, 140])
    right = line([0, 0, 100], [40, 0, 130])
    nodes = np.array([[0, 0, 0], [0, 0, 100], [-30, 0, 140], [40, 0, 130]], float)
    br = (Branch("trunk", "aorta", trunk, np.full(11, 5.0), 0, 1),
          Branch("left", "other", left, np.full(11, 2.0), 1, 2),
          Branch("right", "other", right, np.full(11, 2.0), 1, 3))
    return VesselTree(br, nodes, nodes[0], [0, 0, 1], name="Y")


def test_y_tree_pathlengths_match_hand_computation():
    g = CenterlineGraph.from_tree(y_tree())
    left, right, trunk = g.branch_index("left"), g.branch_index("right"), g.branch_index("trunk")
    # target 20 mm up the left arm: from 10 mm up the right arm: 10 + 20
    assert np.isclose(g.distance([right], [10.0], left, 20.0)[0], 30.0)
    # from the trunk at z = 60: 40 to the bifurcation, then 20
    assert np.isclose(g.distance([trunk], [60.0], left, 20.0)[0], 60.0)
    # on the same branch: the difference of arc lengths, either side
    assert np.isclose(g.distance([left], [45.0], left, 20.0)[0], 25.0)
    # located from 3D points: a point on the right arm 10 mm from the bifurcation
    p = np.array([[0.0, 0.0, 100.0]]) + 10.0 * np.array([[0.8, 0.0, 0.6]])
    assert np.isclose(g.pathlength(p, left, 20.0)[0], 30.0, atol=1e-6)
    # a point off the axis but inside the trunk's lumen projects onto the trunk
    assert np.isclose(g.pathlength(np.array([[3.0, 0.0, 60.0]]), left, 20.0)[0], 60.0)
    # node table: leaf of the right arm is 50 + 20 from the target
    assert np.isclose(g.node_distance_to(left, 20.0)[3], 70.0)


def test_path_points_run_from_the_root_to_the_location():
    g = CenterlineGraph.from_tree(y_tree())
    pts = g.path_points(g.branch_index("right"), 25.0)
    assert np.allclose(pts[0], [0, 0, 0])
    assert np.allclose(pts[-1], [20.0, 0.0, 115.0])
    assert np.isclose(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum(), 125.0)


def test_batched_kernel_equals_reference_on_two_graphs():
    tree = y_tree()
    shifted = tree.transformed(np.diag([1.0, 1.0, 1.2]), name="Y2", radius_scale=1.0)
    graphs = [CenterlineGraph.from_tree(tree), CenterlineGraph.from_tree(shifted)]
    tables = PathLengthTables(graphs, "cpu")
    rng = np.random.default_rng(0)
    n = 64
    env_graph = rng.integers(0, 2, n).astype(np.int32)
    target_b = rng.integers(0, 3, n)
    target_s = rng.uniform(0, 40, n)
    points = rng.uniform([-30, -3, 0], [40, 3, 150], (n, 3))
    T = np.stack([tables.target_row(g, b, s)
                  for g, b, s in zip(env_graph, target_b, target_s, strict=True)])
    gb = np.array([tables.branch_offset[g] + b for g, b in zip(env_graph, target_b, strict=True)],
                  np.int32)
    out = [torch.zeros(n, dtype=torch.int32)] + [torch.zeros(n) for _ in range(3)]
    tables.launch(wp.array(points.astype(np.float32), dtype=wp.vec3, device="cpu"),
                  wp.array(env_graph, dtype=wp.int32, device="cpu"),
                  wp.array(gb, dtype=wp.int32, device="cpu"),
                  wp.array(target_s.astype(np.float32), device="cpu"),
                  wp.array(T, device="cpu"), *[wp.from_torch(t) for t in out])
    wp.synchronize()
    for i in range(n):
        ref = graphs[env_graph[i]].pathlength(points[i:i + 1], target_b[i], target_s[i])[0]
        assert abs(out[3][i].item() - ref) < 1e-3 * max(1.0, ref), (i, out[3][i].item(), ref)


def test_a_point_in_the_parent_under_a_side_branch_ostium_is_located_in_the_parent():
    """A 10 mm aorta (split at z = 50) with a 3 mm side branch leaving at right angles: the
    branch's first 10 mm run inside the aorta. A point in the aorta 8 mm off its axis, right
    under the ostium, is deeper in the branch's tube (-3) than in the aorta's (-2); it must be
    located in the aorta, at z = 50, not 8 mm along the side branch."""
    z = np.linspace(0.0, 50.0, 11)
    low = np.stack([np.zeros(11), np.zeros(11), z], 1)
    high = low + [0.0, 0.0, 50.0]
    side = np.stack([np.zeros(11), np.linspace(0.0, 30.0, 11), np.full(11, 50.0)], 1)
    nodes = np.array([[0, 0, 0], [0, 0, 50], [0, 0, 100], [0, 30, 50]], float)
    br = (Branch("aorta_low", "aorta", low, np.full(11, 10.0), 0, 1),
          Branch("aorta_high", "aorta", high, np.full(11, 10.0), 1, 2),
          Branch("side", "other", side, np.full(11, 3.0), 1, 3))
    g = CenterlineGraph.from_tree(VesselTree(br, nodes, nodes[0], [0, 0, 1], name="T"))
    b, s, _ = g.locate(np.array([[0.0, 8.0, 50.0], [0.0, 20.0, 50.0]]))
    assert g.branch_names[b[0]] in ("aorta_low", "aorta_high")
    assert np.isclose(s[0], 50.0 if g.branch_names[b[0]] == "aorta_low" else 0.0, atol=1e-6)
    # 20 mm out, past the aortic wall (10 mm), the point is in the side branch
    assert g.branch_names[b[1]] == "side" and np.isclose(s[1], 20.0)
    # the kernel agrees with the reference
    tables = PathLengthTables([g], "cpu")
    pts = wp.array(np.array([[0.0, 8.0, 50.0]], np.float32), dtype=wp.vec3, device="cpu")
    one = wp.zeros(1, dtype=wp.int32, device="cpu")
    tb = wp.array([g.branch_index("side")], dtype=wp.int32, device="cpu")
    ts = wp.array([10.0], dtype=float, device="cpu")
    tt = wp.array(tables.target_row(0, g.branch_index("side"), 10.0)[None], dtype=float,
                  device="cpu")
    ob, os_, orad, opl = (wp.zeros(1, dtype=wp.int32, device="cpu"),
                          wp.zeros(1, dtype=float, device="cpu"),
                          wp.zeros(1, dtype=float, device="cpu"),
                          wp.zeros(1, dtype=float, device="cpu"))
    tables.launch(pts, one, tb, ts, tt, ob, os_, orad, opl)
    assert g.branch_names[int(ob.numpy()[0])] == g.branch_names[b[0]]
    assert np.isclose(opl.numpy()[0], 10.0, atol=1e-4)  # from the node, 10 mm up the branch
