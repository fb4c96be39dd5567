"""The vessel tree validates itself and answers graph questions."""

import numpy as np
import pytest

from endonav.vessel_builder.tree import Branch, Label, TreeError, VesselTree


def y_tree() -> VesselTree:
    """A trunk along +z splitting into a left and a right daughter."""
    trunk = np.array([[0, 0, 0], [0, 0, 50.0]])
    left = np.array([[0, 0, 50.0], [20, 0, 80]])
    right = np.array([[0, 0, 50.0], [-20, 0, 80]])
    return VesselTree.from_rooted_polylines([
        ("trunk", Label.AORTA, trunk, [5, 5], None),
        ("left", Label.LCCA, left, [3, 3], "trunk"),
        ("right", Label.RCCA, right, [3, 3], "trunk"),
    ])


def test_y_tree_topology_and_length():
    t = y_tree()
    assert t.root_node == 0
    assert [b.name for b in t.children("trunk")] == ["left", "right"]
    assert t.parent("left").name == "trunk"
    assert t.parent("trunk") is None
    assert [b.name for b in t.path_from_root("right")] == ["trunk", "right"]
    assert {b.name for b in t.leaves()} == {"left", "right"}
    assert t.total_length == pytest.approx(50 + 2 * np.hypot(20, 30))
    assert np.allclose(t.insertion_direction, [0, 0, 1])


def test_point_and_radius_interpolate_along_arc_length():
    b = Branch("b", Label.OTHER, [[0, 0, 0], [10, 0, 0], [10, 10, 0]], [2, 4, 6], 0, 1)
    assert np.allclose(b.point_at(15.0), [10, 5, 0])
    assert b.radius_at(5.0) == pytest.approx(3.0)
    assert b.length == pytest.approx(20.0)


@pytest.mark.parametrize("bad, message", [
    ({"radius": -1.0}, "point 1: radius must be finite and > 0"),
    ({"radius": 0.0}, "point 1: radius must be finite and > 0"),
    ({"radius": np.nan}, "point 1: radius must be finite and > 0"),
    ({"coord": np.nan}, "point 1: non-finite coordinate"),
])
def test_bad_values_name_the_branch_and_point(bad, message):
    pts = np.array([[0, 0, 0], [0, 0, 10.0], [0, 0, 20]])
    rad = np.array([2.0, 2.0, 2.0])
    if "radius" in bad:
        rad[1] = bad["radius"]
    else:
        pts[1, 0] = bad["coord"]
    with pytest.raises(TreeError, match=f"branch 'tube', {message}"):
        VesselTree.tube(pts, rad)


def test_cycle_is_rejected():
    t = y_tree()
    bridge = Branch("bridge", Label.OTHER, [t.nodes[2], t.nodes[3]], [1, 1], 2, 3)
    with pytest.raises(TreeError, match="reached by several branches"):
        VesselTree(t.branches + (bridge,), t.nodes, t.insertion_point, t.insertion_direction)


def test_disconnected_is_rejected():
    t = y_tree()
    nodes = np.vstack([t.nodes, [[100, 0, 0], [110, 0, 0]]])
    lone = Branch("lone", Label.OTHER, nodes[4:6], [1, 1], 4, 5)
    with pytest.raises(TreeError, match="not one connected tree"):
        VesselTree(t.branches + (lone,), nodes, t.insertion_point, t.insertion_direction)


def test_branch_end_off_its_node_is_rejected():
    t = y_tree()
    b = t.branches[1]
    moved = Branch(b.name, b.label, b.points + [0, 0, 1.0], b.radii, b.start_node, b.end_node)
    with pytest.raises(TreeError, match="branch 'left', point 0: is 1 mm from its node 1"):
        VesselTree((t.branches[0], moved, t.branches[2]), t.nodes, t.insertion_point,
                   t.insertion_direction)


def test_transform_scales_points_about_origin_and_radii():
    t = y_tree().transformed(np.diag([2.0, 2.0, 2.0]), origin=np.zeros(3))
    assert t.branch("left").points[-1] == pytest.approx([40, 0, 160])
    assert t.branch("trunk").radii[0] == pytest.approx(10.0)
    assert t.same_as(t) and not t.same_as(y_tree())


def test_segments_cover_every_polyline_edge():
    t = y_tree()
    seg = t.segments()
    assert seg["p0"].shape == (3, 3)
    assert np.allclose(np.linalg.norm(seg["p1"] - seg["p0"], axis=1).sum(), t.total_length)
