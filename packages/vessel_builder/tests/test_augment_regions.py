"""Augmentation scales along the patient axes; task regions follow the labels."""

import numpy as np
import pytest

from endonav.vessel_builder.augment import Augmentation, augment, augmentation_matrix
from endonav.vessel_builder.regions import task_regions
from endonav.vessel_builder.tree import CoordinateFrame, Label, TreeError, VesselTree


def line(a, b, n=21):
    return np.linspace(a, b, n)


def mini_patient() -> VesselTree:
    """Femoral/iliac 50 mm, aorta 300 mm up to the LSA origin, arch 30 mm, LCCA 100 mm into
    a 100 mm LICA; LSA and an ascending aorta as side branches. LPS, +z superior."""
    z = np.array([0, 0, 1.0])
    return VesselTree.from_rooted_polylines([
        ("iliac", Label.RCIA, line([0, 0, 0], 50 * z), [4] * 21, None),
        ("aorta_descending", Label.AORTA, line(50 * z, 350 * z), [10] * 21, "iliac"),
        ("LSA", Label.LSA, line(350 * z, [40, 0, 360]), [4] * 21, "aorta_descending"),
        ("arch", Label.AORTA, line(350 * z, [0, -30, 350]), [12] * 21, "aorta_descending"),
        ("LCCA", Label.LCCA, line([0, -30, 350], [0, -30, 450]), [3] * 21, "arch"),
        ("LICA", Label.LICA, line([0, -30, 450], [0, -30, 550]), [2] * 21, "LCCA"),
        ("aorta_ascending", Label.AORTA, line([0, -30, 350], [0, -60, 300]), [13] * 21, "arch"),
    ], frame=CoordinateFrame.standard("LPS"))


def test_regions_of_a_hand_built_patient():
    r = task_regions(mini_patient())
    assert set(r) == {"A1", "A2L", "A3L"}  # no right carotid, so no A2R/A3R
    (il, ao) = r["A1"].start
    assert (il.branch, il.s0, il.s1) == ("iliac", 0.0, pytest.approx(50.0))
    assert (ao.branch, ao.s0, ao.s1) == ("aorta_descending", 0.0, pytest.approx(100.0))
    (top,) = r["A1"].finish
    assert (top.branch, top.s0, top.s1) == ("aorta_descending", pytest.approx(260.0),
                                            pytest.approx(300.0))
    assert r["A2L"].start == r["A1"].finish
    (fin,) = r["A2L"].finish
    assert (fin.branch, fin.s0, fin.s1) == ("LCCA", pytest.approx(40.0), pytest.approx(80.0))
    (ent,) = r["A2L"].entry
    assert (ent.s0, ent.s1) == (pytest.approx(5.0), pytest.approx(40.0))
    (ica,) = r["A3L"].finish
    assert (ica.branch, ica.s0, ica.s1) == ("LICA", pytest.approx(10.0), pytest.approx(80.0))


def test_sampled_targets_lie_in_their_region():
    t = mini_patient()
    pts = task_regions(t)["A3L"].sample(t, "finish", np.random.default_rng(0), n=200)
    assert np.allclose(pts[:, :2], [0, -30])
    assert pts[:, 2].min() >= 460 - 1e-9 and pts[:, 2].max() <= 530 + 1e-9


def test_real_patient_has_all_five_tasks(steve_tree):
    tree, _ = steve_tree
    r = task_regions(tree)
    assert list(r) == ["A1", "A2L", "A2R", "A3L", "A3R"]
    assert {iv.branch for iv in r["A2R"].finish} == {"RCCA"}
    assert {iv.branch for iv in r["A3L"].finish} == {"LICA"}


def test_tree_without_aorta_has_no_regions():
    with pytest.raises(TreeError, match="no aorta-labelled branch"):
        task_regions(VesselTree.tube(line([0, 0, 0], [0, 0, 10]), 2.0))


def test_augmentation_scales_height_and_width_about_the_insertion():
    t = mini_patient()
    a = augment(t, Augmentation(height=1.2, width=0.8))
    # LPS: superior is +z, left is +x; the anterior-posterior (y) depth is kept
    tip = a.branch("LSA").points[-1]
    assert tip == pytest.approx([40 * 0.8, 0, 360 * 1.2])
    assert a.branch("arch").points[-1] == pytest.approx([0, -30, 350 * 1.2])
    assert np.array_equal(a.insertion_point, t.insertion_point)
    assert np.array_equal(a.branch("LCCA").radii, t.branch("LCCA").radii)
    assert a.metadata["augmentation"] == {"height": 1.2, "width": 0.8}


def test_augmentation_follows_a_rotated_frame(steve_tree):
    tree, _ = steve_tree
    m = augmentation_matrix(tree, Augmentation(1.3, 0.7))
    sup, left, ant = (np.asarray(v) for v in (tree.frame.superior, tree.frame.left,
                                               tree.frame.anterior))
    assert m @ sup == pytest.approx(1.3 * sup)
    assert m @ left == pytest.approx(0.7 * left)
    assert m @ ant == pytest.approx(ant)


def test_draw_is_deterministic_and_in_range():
    a, b = Augmentation.draw(7), Augmentation.draw(7)
    assert a == b and a != Augmentation.draw(8)
    draws = [Augmentation.draw(s) for s in range(200)]
    hs = np.array([d.height for d in draws] + [d.width for d in draws])
    assert hs.min() >= 0.7 and hs.max() <= 1.3 and hs.std() > 0.1
    with pytest.raises(TreeError, match="height factor must be finite and > 0"):
        Augmentation(height=-1.0)
