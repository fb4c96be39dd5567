"""Synthetic neck and body trees: reproducible, anatomically shaped, following the conventions."""

import json

import numpy as np
import pytest

from endonav.vessel_builder.synth import (
    NeckParams,
    lumen_clashes,
    synth_body,
    synth_neck,
    synth_patient,
)
from endonav.vessel_builder.tree import Label, VesselTree

SEEDS = range(8)
NECK_LABELS = {Label.AORTA, Label.BCT, Label.RSA, Label.RCCA, Label.RICA, Label.RECA, Label.RVA,
               Label.LCCA, Label.LICA, Label.LECA, Label.LSA, Label.LVA}
BODY_LABELS = {Label.RFA, Label.REIA, Label.RIIA, Label.RCIA, Label.AORTA, Label.LCIA,
               Label.LIIA, Label.LEIA, Label.LFA}


def arch_elevation_ratio(neck: VesselTree) -> float:
    """Madhwal's measure from the geometry: top of the arch to the BCT origin, in LCCA
    diameters."""
    top = max(b.points[:, 2].max() for b in neck.with_label(Label.AORTA))
    bct_origin = neck.nodes[neck.branch("BCT").start_node]
    return (top - bct_origin[2]) / (2 * neck.branch("LCCA").radii[0])


def test_the_same_seed_gives_the_same_tree_bit_for_bit():
    assert synth_neck(11).same_as(synth_neck(11))
    assert synth_body(11).same_as(synth_body(11))
    a, ra = synth_patient(11)
    b, rb = synth_patient(11)
    assert a.same_as(b) and ra == rb and a.metadata == b.metadata


def test_different_seeds_give_different_trees():
    assert not synth_neck(1).same_as(synth_neck(2))
    assert not synth_body(1).same_as(synth_body(2))
    assert NeckParams.draw(np.random.default_rng(1)) != NeckParams.draw(np.random.default_rng(2))


def test_forcing_a_parameter_leaves_every_other_draw_alone():
    free = NeckParams.draw(np.random.default_rng(5))
    forced = NeckParams.draw(np.random.default_rng(5), bovine=not free.bovine)
    assert forced.bovine is not free.bovine
    assert {k: v for k, v in vars(forced).items() if k != "bovine"} == \
        {k: v for k, v in vars(free).items() if k != "bovine"}


@pytest.mark.parametrize("arch_type, lo, hi", [("I", 0.0, 1.0), ("II", 1.0, 2.0),
                                               ("III", 2.0, np.inf)])
def test_arch_type_sets_the_arch_elevation_madhwal(arch_type, lo, hi):
    for seed in SEEDS:
        neck = synth_neck(seed, arch_type=arch_type)
        assert neck.metadata["arch_type"] == arch_type
        assert lo < arch_elevation_ratio(neck) < hi


def test_an_elevation_ratio_alone_implies_its_arch_type_and_a_contradiction_is_refused():
    assert synth_neck(0, arch_elevation_ratio=2.5).metadata["arch_type"] == "III"
    with pytest.raises(ValueError, match="type III arch, not type I"):
        synth_neck(0, arch_type="I", arch_elevation_ratio=2.5)
    with pytest.raises(ValueError, match="arch_type must be one of"):
        synth_neck(0, arch_type="IV")
    with pytest.raises(ValueError, match="rica_tortuosity"):
        synth_neck(0, rica_tortuosity="spiral")
    with pytest.raises(TypeError, match="unknown parameter"):
        synth_neck(0, arch_tipe="I")


def test_a_bovine_arch_gives_bct_and_lcca_one_origin():
    for seed in SEEDS:
        bovine = synth_neck(seed, bovine=True)
        assert bovine.branch("LCCA").start_node == bovine.branch("BCT").start_node
        normal = synth_neck(seed, bovine=False)
        assert normal.branch("LCCA").start_node != normal.branch("BCT").start_node
        assert normal.parent("LCCA").label == Label.AORTA


def test_a_vertebral_from_the_arch_leaves_the_aorta_between_lcca_and_lsa():
    neck = synth_neck(3, lva_from_arch=True, bovine=False)
    assert neck.parent("LVA").label == Label.AORTA
    chain = [b.name for b in neck.path_from_root("aorta_ascending")]
    order = [next(i for i, nm in enumerate(chain) if neck.branch(nm).end_node
                  == neck.branch(v).start_node) for v in ("LSA", "LVA", "LCCA", "BCT")]
    assert order == sorted(order) and len(set(order)) == 4
    usual = synth_neck(3, lva_from_arch=False)
    assert usual.parent("LVA").label == Label.LSA


def test_every_neck_and_body_carries_all_required_labels():
    for seed in SEEDS:
        assert NECK_LABELS <= set(synth_neck(seed).labels)
        assert BODY_LABELS <= set(synth_body(seed).labels)


def test_the_neck_follows_the_aortic_chain_convention():
    for seed in SEEDS:
        neck = synth_neck(seed)
        root = [b for b in neck.branches if b.start_node == neck.root_node]
        assert [b.name for b in root] == ["aorta_descending"]
        chain = neck.path_from_root("aorta_ascending")
        assert all(b.label == Label.AORTA for b in chain)
        assert chain[-1] in neck.leaves()
        assert neck.parent("LSA").name == "aorta_descending"  # its end: top of the descending
        depth = -neck.branch("aorta_descending").points[0, 2]  # below the arch top (z = 0)
        assert 40 < depth < 90
        assert neck.frame.system == "LPS" and neck.metadata["kind"] == "neck"


def test_the_body_runs_from_the_right_femoral_up_to_the_top_of_the_descending_aorta():
    for seed in SEEDS:
        body = synth_body(seed)
        chain = [b.name for b in body.path_from_root("aorta_thoracic")]
        assert chain == ["RFA", "REIA", "RCIA", "aorta_abdominal", "aorta_thoracic"]
        assert body.branch("aorta_thoracic") in body.leaves()
        top = body.branch("aorta_thoracic").points[-1]
        assert top[2] == max(b.points[:, 2].max() for b in body.branches)
        assert body.insertion_direction @ [0, 0, 1] > 0.9  # up the femoral
        assert body.parent("LCIA").name == "RCIA" and body.parent("RIIA").name == "REIA"


def median_radius(tree: VesselTree, label: str) -> float:
    return float(np.median(np.concatenate([b.radii for b in tree.with_label(label)])))


def test_radii_lie_in_the_literature_ranges():
    # lumen radius ranges (mm): Hager 2002, Krejza 2006, Jeng & Yip 2004, Sandgren 1999, Gray's
    ranges = {Label.AORTA: (9.5, 18), Label.BCT: (4.5, 7.5), Label.RCCA: (2.8, 4.2),
              Label.LCCA: (2.8, 4.2), Label.RICA: (1.8, 3.3), Label.LICA: (1.8, 3.3),
              Label.RECA: (1.2, 2.4), Label.LECA: (1.2, 2.4), Label.RVA: (1.1, 2.4),
              Label.LVA: (1.1, 2.4), Label.RSA: (3.0, 5.1), Label.LSA: (3.0, 5.1)}
    body_ranges = {Label.AORTA: (7.0, 13.0), Label.RCIA: (3.8, 5.6), Label.LCIA: (3.8, 5.6),
                   Label.REIA: (3.2, 4.4), Label.LEIA: (3.2, 4.4), Label.RFA: (3.0, 4.3),
                   Label.LFA: (3.0, 4.3), Label.RIIA: (2.0, 3.6), Label.LIIA: (2.0, 3.6)}
    for seed in SEEDS:
        for tree, table in ((synth_neck(seed), ranges), (synth_body(seed), body_ranges)):
            for label, (lo, hi) in table.items():
                assert lo <= median_radius(tree, label) <= hi, (seed, label)
            every = np.concatenate([b.radii for b in tree.branches])
            assert every.min() > 0.9 and every.max() < 19


def test_centerlines_are_sampled_every_one_to_two_mm_and_radii_taper_smoothly():
    for tree in (synth_neck(4), synth_body(4)):
        for b in tree.branches:
            step = np.linalg.norm(np.diff(b.points, axis=0), axis=1)
            assert step.max() < 2.0 and (len(step) < 3 or step.min() > 0.9), b.name
            jump = np.abs(np.diff(b.radii)) / b.radii[:-1]
            assert jump.max() < 0.05, b.name
        # no corner sharper than 45 degrees between successive segments (kinks are rounded)
        for b in tree.branches:
            d = np.diff(b.points, axis=0)
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            assert np.min(np.sum(d[1:] * d[:-1], axis=1), initial=1.0) > np.cos(np.radians(45))


def test_the_ap_projection_has_the_head_up_and_the_patients_left_on_the_plus_x_side():
    for seed in SEEDS:
        neck = synth_neck(seed)
        assert neck.branch("RICA").points[:, 0].mean() < 0 < neck.branch("LICA").points[:, 0].mean()
        assert neck.branch("RSA_2").points[-1, 0] < -40 and neck.branch("LSA").points[-1, 0] > 0
        assert neck.branch("RICA").points[-1, 2] > 150  # intracranial, well above the arch
        asc, desc = neck.branch("aorta_ascending"), neck.branch("aorta_descending")
        assert asc.points[:, 0].mean() < desc.points[:, 0].mean()  # ascending on the right
        assert asc.points[:, 1].mean() < desc.points[:, 1].mean()  # and in front
        body = synth_body(seed)
        assert body.branch("RFA").points[0, 0] < 0 < body.branch("LFA").points[-1, 0]
        # the access site lies over the femoral head, 12 cm or more below the aortic bifurcation
        assert body.branch("RFA").points[0, 2] < body.branch("RCIA").points[-1, 2] - 120


def test_carotid_lengths_are_anatomical():
    for seed in SEEDS:
        neck = synth_neck(seed)
        assert 70 < neck.branch("RCCA").length < 125
        assert neck.branch("LCCA").length > neck.branch("RCCA").length - 10  # left is longer
        assert 30 < neck.branch("BCT").length < 60
        assert 95 < neck.branch("RICA").length < 260


def test_tortuosity_kinds_change_the_ica_as_described():
    straight = synth_neck(2, lica_tortuosity="straight").branch("LICA")
    coil = synth_neck(2, lica_tortuosity="coil", lica_tortuosity_size=0.0).branch("LICA")
    assert coil.length - straight.length > 0.8 * 2 * np.pi * 5.0  # one loop of radius >= 5 mm

    def sharpest_turn_deg(b, window_mm=12.0):
        d = np.diff(b.points, axis=0)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        k = int(window_mm / 1.5)
        return float(np.degrees(np.arccos(np.clip(np.sum(d[k:] * d[:-k], axis=1), -1, 1)).max()))

    cervical = slice(0, 50)  # the first ~75 mm, below the skull base
    kink = synth_neck(2, lica_tortuosity="kink", lica_tortuosity_size=1.0).branch("LICA")
    pts = kink.points[cervical]
    cut = type(kink)(kink.name, kink.label, pts, kink.radii[cervical], 0, 1)
    straight_cut = type(straight)(straight.name, straight.label, straight.points[cervical],
                                  straight.radii[cervical], 0, 1)
    assert sharpest_turn_deg(cut) > 120  # a 30-degree interior angle: a 150-degree fold
    assert sharpest_turn_deg(straight_cut) < 45


def test_no_vessel_runs_inside_another_away_from_its_origin():
    forced = [{}, {"arch_type": "III", "bovine": True}, {"arch_type": "I", "lva_from_arch": True},
              {"rica_tortuosity": "coil", "rica_tortuosity_size": 1.0,
               "lica_tortuosity": "kink", "lica_tortuosity_size": 1.0},
              {"rica_tortuosity": "tortuous", "rica_tortuosity_size": 1.0,
               "lica_tortuosity": "coil", "lica_tortuosity_size": 1.0}]
    for seed in range(4):
        for ov in forced:
            assert lumen_clashes(synth_neck(seed, **ov)) == [], (seed, ov)
        assert lumen_clashes(synth_body(seed)) == []


def test_the_clash_check_finds_a_vessel_running_through_another():
    trunk = np.stack([np.zeros(60), np.zeros(60), np.linspace(0, 118, 60)], axis=1)
    side = np.stack([np.linspace(0, 40, 30), np.zeros(30), np.full(30, 60.0)], axis=1)
    back = np.stack([np.linspace(40, 40, 20), np.zeros(20), np.linspace(60, 100, 20)], axis=1)
    through = np.stack([np.linspace(40, -20, 40), np.zeros(40), np.full(40, 100.0)], axis=1)
    tree = VesselTree.from_rooted_polylines([
        ("trunk_a", Label.AORTA, trunk[:31], np.full(31, 5.0), None),
        ("trunk_b", Label.AORTA, trunk[30:], np.full(30, 5.0), "trunk_a"),
        ("side", Label.OTHER, side, np.full(30, 2.0), "trunk_a"),
        ("back", Label.OTHER, back, np.full(20, 2.0), "side"),
        ("through", Label.OTHER, through, np.full(40, 2.0), "back"),
    ])
    clashes = lumen_clashes(tree)
    assert {frozenset((c[0], c[2])) for c in clashes} == {frozenset(("through", "trunk_b"))}


def test_metadata_is_plain_json_with_the_parameters():
    neck, body = synth_neck(9, arch_type="II"), synth_body(9)
    assert json.loads(json.dumps(neck.metadata))["arch_type"] == "II"
    assert neck.metadata["seed"] == 9 and body.metadata["kind"] == "body"
    assert set(vars(NeckParams.draw(np.random.default_rng(9)))) <= set(neck.metadata)
    patient, _ = synth_patient(9)
    meta = json.loads(json.dumps(patient.metadata))
    assert meta["kind"] == "patient" and meta["arch_type"] == synth_neck(9).metadata["arch_type"]
    assert meta["neck"]["seed"] == 9 and "scale" in meta["fusion"]
