"""Anatomical labels for branches that came without one, from topology and the patient axes.

:func:`infer_labels` works on a tree oriented from the insertion (femoral access) and starts
from the *arch landmarks*: at least one common carotid labelled ``LCCA`` or ``RCCA`` (by the
Slicer importer from the file names or a labels file). A tree without them (an iliac or carotid
bifurcation drawn on its own, a coronary tree, a phantom's test piece) is returned unchanged: the
step finds nothing, which :func:`has_arch_landmarks` tells beforehand. With them, the rules,
applied in this order (each labelled branch records the rule that named it):

1. **CCA into ICA.** A named common carotid longer than 150 mm whose end has no ICA/ECA split
   was drawn through the bifurcation into the ICA. It is cut where its radius first drops below
   75% of its median over 20-100 mm (the bulb and the ICA are narrower than the CCA, typically
   3.5 mm against 2.5 mm radius); the distal piece becomes the ICA.
2. **Aorta.** The path from the insertion to the first carotid origin runs up the femoral, the
   iliacs and the aorta. The aortic bifurcation is the highest node on that path where a side
   branch reaches down to the level of the insertion (the other leg). Path branches above it are
   aorta; the one below is the common iliac of the insertion side, the rest external iliac
   (several branches) or femoral (the branch holding the insertion). From the carotid origin the
   aorta continues through the widest child until the aortic root.
3. **Other leg.** The side branch at the aortic bifurcation is the contralateral common iliac;
   at its end the child that heads most lateral-anterior is the femoral (external iliac and
   femoral drawn as one), the other the internal iliac. At the insertion side's iliac
   bifurcation the side branch is the internal iliac.
4. **Arch branches.** A child of the aorta holding the right carotid is the BCT (also when it
   holds both carotids: a bovine trunk); one holding no carotid is the subclavian of its side.
5. **Subclavians and vertebrals.** In a BCT or LSA subtree, branches outside the carotid and
   vertebral subtrees are subclavian. A named vertebral whose end carries another piece of the
   same vertebral and an unnamed branch was drawn from the subclavian: that proximal piece and
   the unnamed branch are subclavian. The unnamed child at a vertebral's end is the basilar.
6. **Carotid bifurcation.** At a CCA's end (not cut by rule 1) the child reaching highest is the
   ICA, the other the ECA; their continuations through the widest child keep the label.
7. Everything else is ``other`` (intracranial, visceral and muscular branches).
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from .tree import Branch, Label, VesselTree

CCA_THROUGH_ICA_MM = 150.0
ARCH_LANDMARKS = (Label.LCCA, Label.RCCA)  # label inference starts from one of these
NO_LANDMARKS = "not inferred: no branch labelled LCCA or RCCA (the arch landmarks)"


def has_arch_landmarks(labels: Iterable[str | None]) -> bool:
    """Whether ``labels`` (e.g. ``tree.labels``) hold an arch landmark, LCCA or RCCA, so that
    :func:`infer_labels` has something to start from."""
    return any(lab in ARCH_LANDMARKS for lab in labels)


def _side(tree: VesselTree, point: np.ndarray, ref: np.ndarray) -> str:
    return "L" if (point - ref) @ np.asarray(tree.frame.left) > 0 else "R"


def _height(tree: VesselTree, p: np.ndarray) -> float:
    return float(np.asarray(p) @ np.asarray(tree.frame.superior))


def _top(tree: VesselTree, b: Branch) -> float:
    """Highest point of a branch along the superior axis."""
    return float(np.max(b.points @ np.asarray(tree.frame.superior)))


def _split_long_cca(tree: VesselTree, rules: dict[str, str]) -> VesselTree:
    names = {b.name for b in tree.branches}
    for side in ("L", "R"):
        ccas = tree.with_label(f"{side}CCA")
        if not ccas or tree.with_label(f"{side}ICA"):
            continue
        b = ccas[-1]
        if b.length < CCA_THROUGH_ICA_MM:
            continue
        s = b.arc_length
        ref_mask = (s > 20) & (s < 100)
        if ref_mask.sum() < 3:
            continue
        ref = float(np.median(b.radii[ref_mask]))
        k = 9
        pad = np.pad(b.radii, k // 2, mode="edge")
        smooth = np.median(np.lib.stride_tricks.sliding_window_view(pad, k), axis=1)
        cut = None
        for i in np.flatnonzero((s > 60) & (smooth < 0.75 * ref)):
            ahead = (s >= s[i]) & (s <= s[i] + 15)
            if np.all(smooth[ahead] < 0.85 * ref) and 0 < i < len(s) - 1:
                cut = int(i)
                break
        if cut is None:
            continue
        ica = f"{side}ICA" if f"{side}ICA" not in names else f"{b.name}_ica"
        tree = tree.split_branch(b.name, cut, names=(b.name, ica) if b.name != ica else None,
                                 labels=(f"{side}CCA", f"{side}ICA"))
        rules[ica] = (f"rule 1: {b.name} cut at {s[cut]:.0f} mm where the radius drops to "
                      f"{smooth[cut]:.2f} mm (CCA {ref:.2f} mm)")
    return tree


def infer_labels(tree: VesselTree) -> tuple[VesselTree, dict[str, str]]:
    """Label the ``other`` branches of ``tree``; returns the new tree and the rule per branch.

    Without an arch landmark (no branch labelled LCCA or RCCA) nothing can be inferred: the tree
    comes back unchanged and every ``other`` branch's rule says so (:data:`NO_LANDMARKS`).
    """
    rules: dict[str, str] = {}
    if not has_arch_landmarks(tree.labels):
        return tree, {b.name: NO_LANDMARKS for b in tree.branches if b.label == Label.OTHER}
    tree = _split_long_cca(tree, rules)
    labels = {b.name: b.label for b in tree.branches}

    def set_label(b: Branch, lab: str, rule: str) -> None:
        if labels[b.name] == Label.OTHER:
            labels[b.name] = lab
            rules[b.name] = rule

    def subtree_names(name: str) -> set[str]:
        return {x.name for x in tree.subtree(name)}

    def holds(name: str, lab: str) -> bool:
        return any(labels[n] == lab for n in subtree_names(name))

    # rule 2: the aortic path
    first_cca = min((b for b in tree.branches if b.label in (Label.LCCA, Label.RCCA)),
                    key=lambda b: len(tree.path_from_root(b.name)))
    path = tree.path_from_root(first_cca.name)[:-1]
    ins_h = _height(tree, tree.insertion_point)
    top_h = max(_top(tree, b) for b in tree.branches)
    low = ins_h + 0.15 * (top_h - ins_h)
    bif = None  # index in path of the first branch above the aortic bifurcation
    for j in range(len(path) - 1, 0, -1):
        node = path[j].start_node
        sides = [c for c in tree.branches if c.start_node == node and c.name != path[j].name]
        if any(min(_height(tree, x.points[-1]) for x in tree.subtree(c.name)) <= low
               for c in sides):
            bif = j
            break
    if bif is None:
        bif = 0
    for b in path[bif:]:
        set_label(b, Label.AORTA, "rule 2: on the path to the carotids, above the aortic "
                                  "bifurcation")
    # continue the aorta from the last path node through the widest child to the aortic root
    cur = path[-1] if path else None
    while cur is not None:
        kids = [c for c in tree.children(cur.name)
                if not holds(c.name, Label.LCCA) and not holds(c.name, Label.RCCA)
                and c.label == Label.OTHER]
        if not kids:
            break
        nxt = max(kids, key=lambda c: float(np.median(c.radii)))
        if np.median(nxt.radii) < 0.5 * np.median(cur.radii):
            break
        set_label(nxt, Label.AORTA, "rule 2: widest continuation of the arch")
        cur = nxt
    aortic_bif = tree.nodes[path[bif].start_node] if bif > 0 else None
    if bif > 0:
        ins_side = _side(tree, tree.insertion_point, aortic_bif)
        below = path[:bif]
        set_label(below[-1], f"{ins_side}CIA", "rule 2: path branch below the aortic bifurcation")
        for b in below[1:-1]:
            set_label(b, f"{ins_side}EIA", "rule 2: path branch between iliac bifurcation and "
                                           "femoral")
        if len(below) > 1:
            set_label(below[0], f"{ins_side}FA", "rule 2: holds the insertion")
            iliac_node = below[-1].start_node  # the common iliac starts at the iliac fork
            for c in tree.branches:
                if c.start_node == iliac_node and c.name not in {x.name for x in below}:
                    set_label(c, f"{ins_side}IIA", "rule 3: side branch at the iliac bifurcation")
        # rule 3: the other leg
        other = "L" if ins_side == "R" else "R"
        for c in tree.branches:
            if c.start_node == path[bif].start_node and c.name != path[bif].name:
                set_label(c, f"{other}CIA", "rule 3: side branch at the aortic bifurcation")
                kids = tree.children(c.name)
                if kids:
                    lat = np.asarray(tree.frame.left) * (1 if other == "L" else -1)
                    ant = np.asarray(tree.frame.anterior)
                    fem = max(kids, key=lambda k: float((k.points[-1] - k.points[0]) @ (lat + ant)))
                    set_label(fem, f"{other}FA", "rule 3: lateral-anterior child of the common "
                                                 "iliac")
                    for k in kids:
                        set_label(k, f"{other}IIA", "rule 3: other child of the common iliac")
    # rule 4: arch branches
    aortic = {n for n, lab in labels.items() if lab == Label.AORTA}
    aortic_nodes = {tree.branch(n).end_node for n in aortic} | {tree.branch(n).start_node
                                                                for n in aortic}
    arch_mid = np.mean([tree.branch(n).points.mean(axis=0) for n in aortic], axis=0) \
        if aortic else tree.nodes.mean(axis=0)
    for c in tree.branches:
        if c.start_node not in aortic_nodes or c.name in aortic or labels[c.name] != Label.OTHER:
            continue
        if aortic_bif is not None and c.start_node == path[bif].start_node:
            continue
        if holds(c.name, Label.RCCA):
            set_label(c, Label.BCT, "rule 4: aortic branch holding the right carotid")
        elif holds(c.name, Label.LCCA):
            set_label(c, Label.LCCA, "rule 4: aortic branch holding the left carotid")
        else:
            side = _side(tree, c.points[-1], arch_mid)
            set_label(c, f"{side}SA", "rule 4: aortic branch without a carotid")
    # rule 5: vertebrals drawn from the subclavian, subclavian subtrees, basilar
    for va in (Label.RVA, Label.LVA):
        sa = "RSA" if va == Label.RVA else "LSA"
        for b in list(tree.branches):
            if labels[b.name] != va:
                continue
            kids = tree.children(b.name)
            if any(labels[k.name] == va for k in kids) and any(labels[k.name] == Label.OTHER
                                                               for k in kids):
                labels[b.name] = sa
                rules[b.name] = f"rule 5: proximal piece of {va} drawn from the subclavian"
                for k in kids:
                    set_label(k, sa, "rule 5: continuation of the subclavian")
    for root_lab, sa in ((Label.BCT, "RSA"), (Label.LSA, "LSA"), (Label.RSA, "RSA")):
        for b in tree.branches:
            if labels[b.name] != root_lab:
                continue
            for x in tree.subtree(b.name)[1:]:
                path_labels = {labels[p.name] for p in tree.path_from_root(x.name)}
                if path_labels & {Label.RCCA, Label.LCCA, Label.RVA, Label.LVA, Label.BA}:
                    continue
                set_label(x, sa, "rule 5: subclavian subtree")
    for b in tree.branches:
        if labels[b.name] in (Label.RVA, Label.LVA):
            for k in tree.children(b.name):
                if labels[k.name] not in (Label.RVA, Label.LVA):
                    set_label(k, Label.BA, "rule 5: continues from a vertebral's end")
    # rule 6: carotid bifurcations
    for side in ("L", "R"):
        ccas = [b for b in tree.branches if labels[b.name] == f"{side}CCA"]
        if not ccas or any(lab == f"{side}ICA" for lab in labels.values()):
            continue
        last = max(ccas, key=lambda b: len(tree.path_from_root(b.name)))
        kids = [k for k in tree.children(last.name) if labels[k.name] == Label.OTHER]
        if len(kids) >= 2:
            def reach(k: Branch) -> float:
                return max(_top(tree, x) for x in tree.subtree(k.name))
            ica = max(kids, key=reach)
            eca = max((k for k in kids if k is not ica), key=lambda k: float(np.median(k.radii)))
            for k, lab in ((ica, f"{side}ICA"), (eca, f"{side}ECA")):
                set_label(k, lab, "rule 6: carotid bifurcation")
                cur = k
                while kids2 := [c for c in tree.children(cur.name)
                                if labels[c.name] == Label.OTHER]:
                    cur = max(kids2, key=lambda c: float(np.median(c.radii)))
                    set_label(cur, lab, "rule 6: widest continuation")
    for b in tree.branches:
        if labels[b.name] == Label.OTHER and b.name not in rules:
            rules[b.name] = "rule 7: no rule applies"
    return tree.relabelled(labels), rules
