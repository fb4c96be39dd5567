"""Fusing a neck with a body as in the paper: the body is scaled to the neck's aorta and joined."""

import numpy as np
import pytest

from endonav.vessel_builder.fusion import fuse
from endonav.vessel_builder.synth import synth_body, synth_neck, synth_patient
from endonav.vessel_builder.tree import CoordinateFrame, Label, TreeError, VesselTree


def records(tree: VesselTree, rename: dict | None = None, relabel: dict | None = None):
    rename, relabel = rename or {}, relabel or {}
    ending = {b.end_node: b.name for b in tree.branches}
    out = []
    for b in tree.branches:
        parent = ending.get(b.start_node)
        out.append((rename.get(b.name, b.name), relabel.get(b.name, b.label), b.points, b.radii,
                    rename.get(parent, parent)))
    return out


def test_the_body_is_scaled_by_the_ratio_of_the_aortic_radii_where_they_meet():
    neck, body = synth_neck(3), synth_body(0)
    fused, report = fuse(neck, body)
    r_neck = neck.branch("aorta_descending").radii[0]
    r_body = body.branch("aorta_thoracic").radii[-1]
    assert report.scale == pytest.approx(r_neck / r_body)
    assert report.neck_radius == r_neck and report.body_radius_before == r_body
    assert fused.branch("aorta_thoracic").radii[-1] == pytest.approx(r_neck)
    assert report.body_radius_after == pytest.approx(fused.branch("aorta_descending").radii[0])
    for name in ("RFA", "LIIA", "aorta_abdominal"):
        assert np.allclose(fused.branch(name).radii, body.branch(name).radii * report.scale)
        # positions scaled about the body's top, then moved onto the neck's root
        top = body.branch("aorta_thoracic").points[-1]
        before = np.linalg.norm(body.branch(name).points - top, axis=1)
        after = np.linalg.norm(fused.branch(name).points - report.joined_point, axis=1)
        assert np.allclose(after, report.scale * before)
    # the neck is kept exactly as it was (the paper left the neck unscaled)
    for b in neck.branches:
        assert np.array_equal(fused.branch(b.name).points, b.points)
        assert np.array_equal(fused.branch(b.name).radii, b.radii)


def test_the_fused_tree_is_one_tree_rooted_at_the_right_femoral():
    neck, body = synth_neck(5), synth_body(0)
    fused, report = fuse(neck, body)
    root = [b.name for b in fused.branches if b.start_node == fused.root_node]
    assert root == ["RFA"]
    assert len(fused.branches) == len(neck.branches) + len(body.branches)
    assert set(fused.labels) == set(neck.labels) | set(body.labels)
    assert {b.name: b.label for b in fused.branches} == \
        {**{b.name: b.label for b in neck.branches}, **{b.name: b.label for b in body.branches}}
    # the neck's descending aorta continues from the body's thoracic aorta at the joined node
    assert fused.parent("aorta_descending").name == "aorta_thoracic"
    assert fused.branch("aorta_thoracic").end_node == report.joined_node
    assert np.allclose(fused.nodes[report.joined_node], neck.branch("aorta_descending").points[0])
    # from the insertion one can reach both internal carotids through the aorta
    for target in ("RICA", "LICA"):
        labels = [b.label for b in fused.path_from_root(target)]
        assert labels[0] == Label.RFA and Label.AORTA in labels
    assert fused.insertion_direction @ fused.frame.superior > 0.9
    assert fused.frame == neck.frame


def test_a_neck_without_aorta_descending_is_refused_clearly():
    neck = synth_neck(1)
    renamed = VesselTree.from_rooted_polylines(records(neck, rename={"aorta_descending": "DA"}),
                                               frame=neck.frame, name="bad_neck")
    with pytest.raises(TreeError, match=r"neck tree 'bad_neck' has no branch 'aorta_descending'"):
        fuse(renamed, synth_body(0))


def test_necks_breaking_the_other_conventions_are_refused_clearly():
    neck, body = synth_neck(1), synth_body(0)
    relabelled = neck.relabelled({"aorta_descending": Label.OTHER})
    with pytest.raises(TreeError, match="label must be 'aorta'"):
        fuse(relabelled, body)
    # a neck whose aorta_descending is not its root branch
    d = neck.branch("aorta_descending")
    stub = d.points[0] - np.array([[0, 0, 20.0], [0, 0, 0]])
    recs = [("stub", Label.AORTA, stub, np.full(2, d.radii[0]), None)]
    recs += [(n, lab, p, r, "stub" if n == "aorta_descending" else par)
             for n, lab, p, r, par in records(neck)]
    with pytest.raises(TreeError, match="root must be the lower end of 'aorta_descending'"):
        fuse(VesselTree.from_rooted_polylines(recs, frame=neck.frame), body)
    # a descending aorta drawn from the top down
    flipped = VesselTree.tube(d.points[::-1], d.radii[::-1], name="aorta_descending",
                              label=Label.AORTA)
    with pytest.raises(TreeError, match="must run up the descending aorta"):
        fuse(flipped, body)
    with pytest.raises(TreeError, match="share branch names"):
        fuse(neck, VesselTree.from_rooted_polylines(records(body, rename={"RFA": "BCT"})))
    with pytest.raises(TreeError, match="no branch 'aorta_thoracic'"):
        fuse(neck, VesselTree.from_rooted_polylines(records(body, rename={
            "aorta_thoracic": "aorta_top"})))


def test_any_neck_following_the_convention_fuses_even_in_another_frame():
    """A minimal hand-made neck, written in RAS like some Slicer scenes: the body (LPS) is
    turned into the neck's axes, so its legs still hang below the join."""
    z = np.linspace(0, 60, 41)
    desc = np.stack([-25 + 0 * z, -30 + 0 * z, z - 60], axis=1)  # RAS: x right, y anterior
    arch = np.stack([-25 + 25 * (1 - np.cos(np.linspace(0, np.pi, 40))),
                     -30 + 30 * (1 - np.cos(np.linspace(0, np.pi, 40))) * 0.5,
                     25 * np.sin(np.linspace(0, np.pi, 40))], axis=1)
    cca = np.stack([np.full(30, -25.0), np.full(30, -30.0), np.linspace(0, 100, 30)], axis=1)
    neck = VesselTree.from_rooted_polylines([
        ("aorta_descending", Label.AORTA, desc, np.full(41, 10.0), None),
        ("aorta_arch", Label.AORTA, arch, np.full(40, 12.0), "aorta_descending"),
        ("LCCA", Label.LCCA, cca, np.full(30, 3.5), "aorta_descending"),
    ], frame=CoordinateFrame.standard("RAS"), name="hand_made")
    body = synth_body(0)
    fused, report = fuse(neck, body)
    assert report.scale == pytest.approx(10.0 / body.branch("aorta_thoracic").radii[-1])
    assert np.allclose(np.array(report.rotation), np.diag([-1.0, -1.0, 1.0]))
    sup, left = np.asarray(fused.frame.superior), np.asarray(fused.frame.left)
    joint = np.asarray(report.joined_point)
    rfa, lfa = fused.branch("RFA").points[0], fused.branch("LFA").points[-1]
    assert (rfa - joint) @ sup < -300 and (lfa - joint) @ sup < -300
    assert (rfa - lfa) @ left < 0  # the right femoral is still on the patient's right


def test_aligning_tangents_is_an_option_and_the_angle_is_reported():
    neck, body = synth_neck(6), synth_body(0)
    _, plain = fuse(neck, body)
    fused, aligned = fuse(neck, body, align_tangents=True)
    assert not plain.tangents_aligned and 0 <= plain.tangent_angle_deg < 20
    assert aligned.tangents_aligned and aligned.tangent_angle_deg < 0.5
    assert aligned.scale == plain.scale
    assert fused.branch("aorta_thoracic").radii[-1] == pytest.approx(aligned.neck_radius)


def test_synth_patient_fuses_every_neck_with_one_shared_body():
    a, ra = synth_patient(1)
    b, rb = synth_patient(2)
    assert a.metadata["kind"] == "patient" and a.metadata["fusion"]["scale"] == ra.scale
    assert a.metadata["body_seed"] == b.metadata["body_seed"]
    # the same body, only scaled: the femoral's length goes with the scale
    ratio = a.branch("RFA").length / b.branch("RFA").length
    assert ratio == pytest.approx(ra.scale / rb.scale)
    own, _ = synth_patient(2, body_seed=None)
    assert own.metadata["body_seed"] == 2
