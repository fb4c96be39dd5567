"""Import 3D Slicer markups curves (``*.mrk.json``) with a ``Radius`` measurement.

:func:`read_curve` reads one file; :func:`import_slicer` joins a folder of curves into one
:class:`~endonav.vessel_builder.tree.VesselTree`:

1. **Ends are matched by proximity.** Curve ends closer than ``tolerance_mm`` become one node.
   An end that lies within the tolerance of another curve's *interior* (a T-junction: a branch
   drawn from the side of a vessel) splits that curve there.
2. **One piece must connect everything.** Curves that do not connect to the rest are an error
   naming the files.
3. **The root is the insertion.** By default the right common femoral end when the curves
   carry an arch landmark (LCCA or RCCA), else the widest free end (see
   :func:`_choose_insertion`); ``insertion="name"`` picks the free end of another curve.
4. **Cycles are cut.** Centerlines of a vertebrobasilar confluence (both vertebrals ending at
   the basilar) form a loop; the branch that closes it (the one farther from the insertion
   along the centerlines) keeps its end as a free end, reported in ``ImportReport.cycles_cut``.
5. **Labels** come from the file names where a name is a known label (``... - LCCA.mrk.json``),
   or from a labels file (:func:`read_labels`), and are inferred elsewhere by
   :func:`endonav.vessel_builder.anatomy.infer_labels`. Inference starts from an arch landmark
   (a curve labelled LCCA or RCCA); without one it finds nothing, the other branches stay
   ``other`` and ``ImportReport.warnings`` says so: any connected set of curves imports.

Every problem in a file (malformed JSON, missing Radius, NaN, radius <= 0, units not mm; in a
labels file an unknown curve or label) raises :class:`SlicerError` with the file name and the
problem in one line.
"""

from __future__ import annotations

import json
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, dijkstra

from .anatomy import has_arch_landmarks, infer_labels
from .tree import Branch, CoordinateFrame, Label, TreeError, VesselTree

LABEL_FILE_SUFFIXES = (".json", ".toml")


class SlicerError(TreeError):
    """A Slicer markups file (or a set of them) cannot be turned into a vessel tree."""


@dataclass(frozen=True)
class SlicerCurve:
    """One markups curve in LPS millimetres."""

    name: str
    points: np.ndarray
    radii: np.ndarray
    source: str
    file_system: str  # the coordinate system written in the file (converted to LPS here)


@dataclass
class ImportReport:
    """What :func:`import_slicer` did, for the user to check."""

    files: list[str] = field(default_factory=list)
    free_ends: list[tuple[str, str, tuple[float, float, float]]] = field(default_factory=list)
    splits: list[tuple[str, int, str]] = field(default_factory=list)  # (curve, point, by curve)
    cycles_cut: list[str] = field(default_factory=list)
    insertion: str = ""
    labels: dict[str, str] = field(default_factory=dict)  # branch -> how its label was decided
    largest_snap_mm: float = 0.0
    label_source: str = "file names"  # "file names", "none", "labels file P", "labels mapping"
    warnings: list[str] = field(default_factory=list)  # e.g. label inference found nothing

    def as_dict(self) -> dict:
        """The report as plain JSON-able data (the ``import-slicer`` command prints it)."""
        return {"files": self.files, "free_ends": [list(e) for e in self.free_ends],
                "splits": [list(s) for s in self.splits], "cycles_cut": self.cycles_cut,
                "insertion": self.insertion, "label_source": self.label_source,
                "labels": self.labels, "largest_snap_mm": self.largest_snap_mm,
                "warnings": self.warnings}


# ---------------------------------------------------------------------------- one file
def read_curve(path: str | Path) -> SlicerCurve:
    """Read a Slicer markups curve file; positions are returned in LPS, mm."""
    path = Path(path)
    where = f"{path}"
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SlicerError(f"{where}: file not found") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise SlicerError(f"{where}: not valid JSON ({e})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("markups"), list) or not doc["markups"]:
        raise SlicerError(f"{where}: no 'markups' list (not a Slicer markups file)")
    m = doc["markups"][0]
    if not isinstance(m, dict):
        raise SlicerError(f"{where}: markups[0] is not an object")
    if m.get("type") not in ("Curve", "OpenCurve"):
        raise SlicerError(f"{where}: markup type is {m.get('type')!r}, expected an open 'Curve'")
    system = m.get("coordinateSystem", "LPS")
    if system not in ("LPS", "RAS"):
        raise SlicerError(f"{where}: coordinateSystem {system!r} is neither LPS nor RAS")
    units = m.get("coordinateUnits", "mm")
    if units != "mm":
        raise SlicerError(f"{where}: coordinateUnits is {units!r}; only millimetres ('mm') are "
                          "supported")
    cps = m.get("controlPoints")
    if not isinstance(cps, list) or len(cps) < 2:
        raise SlicerError(f"{where}: needs at least 2 control points")
    pts = np.empty((len(cps), 3))
    for i, cp in enumerate(cps):
        pos = cp.get("position") if isinstance(cp, dict) else None
        if (not isinstance(pos, list) or len(pos) != 3
                or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in pos)):
            raise SlicerError(f"{where}: control point {i} has no valid 3D 'position'")
        pts[i] = pos
    bad = np.flatnonzero(~np.all(np.isfinite(pts), axis=1))
    if bad.size:
        raise SlicerError(f"{where}: control point {bad[0]} has a non-finite position")
    meas = [x for x in m.get("measurements", [])
            if isinstance(x, dict) and x.get("name") == "Radius"]
    if not meas:
        raise SlicerError(f"{where}: no 'Radius' measurement (export the curve from VMTK "
                          "centerline extraction with radii)")
    vals = meas[0].get("controlPointValues")
    if not isinstance(vals, list) or len(vals) != len(pts):
        n = len(vals) if isinstance(vals, list) else 0
        raise SlicerError(f"{where}: Radius has {n} values for {len(pts)} control points")
    if not all(isinstance(v, int | float) and not isinstance(v, bool) for v in vals):
        raise SlicerError(f"{where}: Radius values must be numbers")
    rad = np.asarray(vals, dtype=float)
    r_units = meas[0].get("units", "mm")
    if r_units != "mm":
        raise SlicerError(f"{where}: Radius units are {r_units!r}; expected 'mm'")
    bad = np.flatnonzero(~np.isfinite(rad) | (rad <= 0))
    if bad.size:
        raise SlicerError(f"{where}: control point {bad[0]} has radius {rad[bad[0]]} (must be > 0)")
    if system == "RAS":  # RAS -> LPS: negate x and y
        pts = pts * np.array([-1.0, -1.0, 1.0])
    # consecutive duplicate points carry no geometry and break tangents
    keep = np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-9])
    pts, rad = pts[keep], rad[keep]
    if len(pts) < 2:
        raise SlicerError(f"{where}: all control points coincide")
    stem = path.name[: -len(".mrk.json")] if path.name.endswith(".mrk.json") else path.stem
    return SlicerCurve(stem, pts, rad, str(path), system)


# ---------------------------------------------------------------------------- names
def _label_from_name(stem: str) -> str | None:
    """A known label appearing as a whole word in a file name (``'Centerline - LCCA'``)."""
    words = re.findall(r"[A-Za-z]+", stem)
    by_upper = {lab.value.upper(): lab.value for lab in Label if lab is not Label.OTHER}
    for w in words:
        if w.upper() in by_upper:
            return by_upper[w.upper()]
    return None


def _check_label_map(doc: object, where: str) -> dict[str, str]:
    """``doc`` as curve name -> label, labels spelled as :class:`Label` spells them."""
    if not isinstance(doc, Mapping):
        raise SlicerError(f"{where}: must map curve names to labels (a JSON object or TOML "
                          f"table), not a {type(doc).__name__}")
    if not doc:
        raise SlicerError(f"{where}: maps no curve to a label (for no labels at all use 'none')")
    known = {lab.value.lower(): lab.value for lab in Label}
    out: dict[str, str] = {}
    for key, value in doc.items():
        if not isinstance(value, str):
            raise SlicerError(f"{where}: key {key!r}: the label must be a string, got {value!r}")
        lab = known.get(value.strip().lower())
        if lab is None:
            raise SlicerError(f"{where}: key {key!r}: unknown label {value!r} (known labels: "
                              f"{', '.join(known.values())})")
        out[str(key)] = lab
    return out


def read_labels(path: str | Path) -> dict[str, str]:
    """Read a labels file: a JSON object or a TOML table mapping curve names to labels.

    ``{"curve_17": "LCCA", "Centerline curve (5).mrk.json": "RCIA"}`` in JSON, or
    ``curve_17 = "LCCA"`` in TOML (the suffix, ``.json`` or ``.toml``, picks the format). Labels
    are :class:`~endonav.vessel_builder.tree.Label` values, case ignored (``"lcca"`` is
    ``LCCA``). Which curve a key names is checked by :func:`import_slicer`. Any problem raises
    :class:`SlicerError` naming the file (and the key).
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in LABEL_FILE_SUFFIXES:
        raise SlicerError(f"{path}: a labels file must end in {' or '.join(LABEL_FILE_SUFFIXES)} "
                          "(or give 'infer' or 'none')")
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise SlicerError(f"{path}: labels file not found") from None
    except UnicodeDecodeError as e:
        raise SlicerError(f"{path}: labels file is not UTF-8 text ({e})") from None
    except OSError as e:
        raise SlicerError(f"{path}: labels file cannot be read ({e.strerror or e})") from None
    try:
        doc = json.loads(text) if suffix == ".json" else tomllib.loads(text)
    except json.JSONDecodeError as e:
        raise SlicerError(f"{path}: not valid JSON ({e})") from None
    except tomllib.TOMLDecodeError as e:
        raise SlicerError(f"{path}: not valid TOML ({e})") from None
    return _check_label_map(doc, str(path))


def _labels_from_map(label_map: Mapping[str, str], where: str, curves: Sequence[SlicerCurve],
                     names: Sequence[str]) -> list[str | None]:
    """The label of each curve from a checked map whose keys are curve names (the short branch
    name, the file name, or the file name without ``.mrk.json``)."""
    ids: dict[str, set[int]] = {}
    for i, (c, nm) in enumerate(zip(curves, names, strict=True)):
        for key in (nm, c.name, Path(c.source).name):
            ids.setdefault(key, set()).add(i)
    out: list[str | None] = [None] * len(curves)
    given_by: list[str | None] = [None] * len(curves)
    for key, lab in label_map.items():
        hit = ids.get(key, set())
        if not hit:
            raise SlicerError(f"{where}: key {key!r} is not one of the curves (their names: "
                              f"{', '.join(names)}; file names work too)")
        if len(hit) > 1:
            raise SlicerError(f"{where}: key {key!r} names several curves "
                              f"({', '.join(names[i] for i in sorted(hit))}); use their names")
        i = hit.pop()
        if out[i] is not None and out[i] != lab:
            raise SlicerError(f"{where}: keys {given_by[i]!r} and {key!r} both name curve "
                              f"{names[i]!r}, with different labels ({out[i]}, {lab})")
        out[i], given_by[i] = lab, key
    return out


def _branch_names(stems: Sequence[str]) -> list[str]:
    """Short unique names: the common prefix dropped, punctuation to underscores."""
    prefix = stems[0]
    for s in stems[1:]:
        while not s.startswith(prefix):
            prefix = prefix[:-1]
    prefix = re.sub(r"[\s\-_(]*$", "", prefix) if len(stems) > 1 else ""
    out, used = [], set()
    for s in stems:
        core = s[len(prefix):] if prefix and s.startswith(prefix) else s
        nm = re.sub(r"[^A-Za-z0-9]+", "_", core).strip("_") or "curve"
        if nm[0].isdigit():
            nm = f"curve_{nm}"
        base, k = nm, 2
        while nm in used:
            nm, k = f"{base}_{k}", k + 1
        used.add(nm)
        out.append(nm)
    return out


# ---------------------------------------------------------------------------- joining
class _UnionFind:
    def __init__(self, n: int) -> None:
        self.parent = list(range(n))

    def find(self, i: int) -> int:
        while self.parent[i] != i:
            self.parent[i] = self.parent[self.parent[i]]
            i = self.parent[i]
        return i

    def union(self, a: int, b: int) -> None:
        self.parent[self.find(a)] = self.find(b)


def _cluster(points: np.ndarray, tol: float) -> np.ndarray:
    """Cluster ids for points: any two closer than ``tol`` share a cluster (transitively)."""
    uf = _UnionFind(len(points))
    d = np.linalg.norm(points[:, None] - points[None], axis=-1)
    for i, j in zip(*np.nonzero(np.triu(d <= tol, 1)), strict=True):
        uf.union(int(i), int(j))
    roots = [uf.find(i) for i in range(len(points))]
    _, ids = np.unique(roots, return_inverse=True)
    return ids


@dataclass
class _Piece:
    name: str
    label: str | None
    points: np.ndarray
    radii: np.ndarray
    source: str


def _split_t_junctions(pieces: list[_Piece], tol: float, report: ImportReport) -> list[_Piece]:
    """Split a curve wherever another curve's end touches its interior."""
    ends = np.array([p.points[k] for p in pieces for k in (0, -1)])
    owners = [i for i in range(len(pieces)) for _ in (0, 1)]
    cuts: dict[int, list[tuple[int, str]]] = {}
    for e, (q, owner) in enumerate(zip(ends, owners, strict=True)):
        for i, p in enumerate(pieces):
            if i == owner:
                continue
            d = np.linalg.norm(p.points - q, axis=1)
            j = int(d.argmin())
            if d[j] > tol:
                continue
            if np.linalg.norm(p.points[0] - q) <= tol or np.linalg.norm(p.points[-1] - q) <= tol:
                continue  # end meets end: a plain junction, handled by clustering
            if 0 < j < len(p.points) - 1:
                cuts.setdefault(i, []).append((j, pieces[owners[e]].name))
    out: list[_Piece] = []
    for i, p in enumerate(pieces):
        idx = sorted({j for j, _ in cuts.get(i, [])})
        if not idx:
            out.append(p)
            continue
        for j, by in sorted(set(cuts[i])):
            report.splits.append((p.name, j, by))
        bounds = [0, *idx, len(p.points) - 1]
        for k in range(len(bounds) - 1):
            a, b = bounds[k], bounds[k + 1]
            out.append(_Piece(f"{p.name}_{k + 1}", p.label, p.points[a:b + 1], p.radii[a:b + 1],
                              p.source))
    return out


def _end_radius(p: _Piece, at_end: bool) -> float:
    r = p.radii[-5:] if at_end else p.radii[:5]
    return float(np.median(r))


def import_slicer(source: str | Path | Sequence[str | Path], tolerance_mm: float = 1.0,
                  insertion: str | None = None, infer: bool = True,
                  name: str | None = None,
                  labels: str | Path | Mapping[str, str] = "infer",
                  ) -> tuple[VesselTree, ImportReport]:
    """Join Slicer curves (a folder of ``*.mrk.json`` or a list of files) into one tree.

    ``insertion`` names the curve (file stem or short branch name) whose free end is the
    access; by default it is found as described in :func:`_choose_insertion`.

    ``labels``: ``"infer"`` takes labels from the file names and infers the rest
    (:func:`~endonav.vessel_builder.anatomy.infer_labels`); ``"none"`` labels every branch
    ``other`` (file names are not read for labels); a path to a labels file (:func:`read_labels`)
    or a mapping of curve names to labels replaces the file names, the rest is then inferred as
    with ``"infer"``. Keys of a labels file must name curves of this import. ``infer=False``
    skips the inference (labels only from the file names or the file). Inference needs an arch
    landmark (a curve labelled LCCA or RCCA); without one the other branches stay ``other``
    and ``ImportReport.warnings`` holds one line saying so.
    """
    # label_map: curve name -> label, named in errors as `where`; label_source for the report
    label_map, where, label_source = None, "", "file names"
    if isinstance(labels, Mapping):
        where = label_source = "labels mapping"
        label_map = _check_label_map(labels, where)
    elif isinstance(labels, str) and labels in ("infer", "none"):
        label_source = "none" if labels == "none" else label_source
    elif isinstance(labels, str | Path):
        where, label_source = str(labels), f"labels file {labels}"
        label_map = read_labels(labels)
    else:
        raise SlicerError(f"labels must be 'infer', 'none', a labels file or a mapping, not "
                          f"{labels!r}")
    if tolerance_mm <= 0 or not np.isfinite(tolerance_mm):
        raise SlicerError(f"tolerance must be a positive distance in mm, got {tolerance_mm}")
    if isinstance(source, str | Path):
        folder = Path(source)
        if not folder.exists():
            raise SlicerError(f"{folder}: no such file or folder")
        files = sorted(folder.glob("*.mrk.json")) if folder.is_dir() else [folder]
        if not files:
            raise SlicerError(f"{folder}: contains no *.mrk.json curves")
        tree_name = name or (folder.name if folder.is_dir() else folder.stem)
    else:
        files = [Path(f) for f in source]
        if not files:
            raise SlicerError("no curve files given")
        tree_name = name or files[0].parent.name
    curves = [read_curve(f) for f in files]
    report = ImportReport(files=[str(f) for f in files], label_source=label_source)
    systems = {c.file_system for c in curves}
    names = _branch_names([c.name for c in curves])
    if label_map is not None:
        given = _labels_from_map(label_map, where, curves, names)
    elif label_source == "none":
        given = [None] * len(curves)
    else:
        given = [_label_from_name(c.name) for c in curves]
    arch = has_arch_landmarks(given)
    pieces = [_Piece(nm, lab, c.points, c.radii, c.source)
              for nm, lab, c in zip(names, given, curves, strict=True)]
    pieces = _split_t_junctions(pieces, tolerance_mm, report)

    # nodes: clusters of piece ends
    ends = np.array([p.points[k] for p in pieces for k in (0, -1)])
    cid = _cluster(ends, tolerance_mm)
    n_nodes = int(cid.max()) + 1
    node_pos = np.array([ends[cid == k].mean(axis=0) for k in range(n_nodes)])
    report.largest_snap_mm = float(np.max(np.linalg.norm(ends - node_pos[cid], axis=1)))
    edge_nodes = cid.reshape(-1, 2)  # piece i joins nodes edge_nodes[i]
    for i, (a, b) in enumerate(edge_nodes):
        if a == b:
            raise SlicerError(f"{pieces[i].source}: curve {pieces[i].name!r} starts and ends "
                              f"within {tolerance_mm} mm of the same point (a loop); lower the "
                              "tolerance")

    # connectivity
    lengths = np.array([np.linalg.norm(np.diff(p.points, axis=0), axis=1).sum() for p in pieces])
    shortest: dict[tuple[int, int], float] = {}  # parallel curves: keep the shorter
    for (a, b), length in zip(edge_nodes, lengths, strict=True):
        for key in ((int(a), int(b)), (int(b), int(a))):
            shortest[key] = min(shortest.get(key, np.inf), float(length))
    rows, cols = (np.array(x, dtype=int) for x in zip(*shortest, strict=True))
    w = coo_matrix((np.array(list(shortest.values())), (rows, cols)),
                   shape=(n_nodes, n_nodes)).tocsr()
    n_comp, comp = connected_components(w, directed=False)
    if n_comp > 1:
        sizes = np.bincount(comp)
        main = int(sizes.argmax())
        lost = sorted({Path(pieces[i].source).name for i in range(len(pieces))
                       if comp[edge_nodes[i, 0]] != main})
        raise SlicerError(f"curves {lost} do not connect to the rest within {tolerance_mm} mm "
                          f"({n_comp} separate pieces); raise the tolerance or fix the curves")

    degree = np.bincount(edge_nodes.ravel(), minlength=n_nodes)
    root_piece, root_at_end = _choose_insertion(pieces, edge_nodes, degree, node_pos, w, insertion,
                                                arch)
    root = int(edge_nodes[root_piece, 1 if root_at_end else 0])
    report.insertion = pieces[root_piece].name
    dist = dijkstra(w, indices=root)

    # orient along the shortest-path tree; the edge closing a cycle keeps a free far end
    # a piece reaches its far node at (near distance + length): the shorter arrival claims it
    order = np.argsort([min(dist[a], dist[b]) + lengths[i] for i, (a, b) in enumerate(edge_nodes)],
                       kind="stable")
    has_parent = np.zeros(n_nodes, dtype=bool)
    has_parent[root] = True
    nodes = [p for p in node_pos]
    branches: list[Branch] = []
    # process pieces in order of their near end's distance, so parents precede children
    pending = list(order)
    while pending:
        progressed = False
        for i in list(pending):
            a, b = (int(x) for x in edge_nodes[i])
            if has_parent[a] and (not has_parent[b] or dist[a] <= dist[b]):
                near, far, flip = a, b, False
            elif has_parent[b]:
                near, far, flip = b, a, True
            else:
                continue
            p = pieces[i]
            pts = p.points[::-1] if flip else p.points
            rad = p.radii[::-1] if flip else p.radii
            if has_parent[far]:  # closes a cycle: give it its own end node
                nodes.append(node_pos[far].copy())
                far_id = len(nodes) - 1
                near_pt = np.round(node_pos[far], 1).tolist()
                report.cycles_cut.append(f"{p.name}: its end near {near_pt} was left free to "
                                         "break a loop")
            else:
                far_id = far
                has_parent[far] = True
            pts = pts.copy()
            pts[0], pts[-1] = nodes[near], nodes[far_id]
            branches.append(Branch(p.name, p.label or Label.OTHER, pts, rad.copy(), near, far_id))
            pending.remove(i)
            progressed = True
        if not progressed:  # pragma: no cover - connectivity was checked above
            raise SlicerError("internal error: could not orient the curves")
    starts = {b.start_node for b in branches}
    for b in branches:
        if b.end_node not in starts:
            report.free_ends.append((b.name, "end", tuple(np.round(b.points[-1], 2).tolist())))
    root_b = next(b for b in branches if b.start_node == root)
    k = min(len(root_b.points) - 1, int(np.searchsorted(root_b.arc_length, 5.0)) or 1)
    frame = _infer_frame(branches, root_b.points[0], "LPS")
    tree = VesselTree(branches=tuple(branches), nodes=np.array(nodes),
                      insertion_point=root_b.points[0],
                      insertion_direction=root_b.points[k] - root_b.points[0], frame=frame,
                      name=tree_name,
                      metadata={"kind": "patient", "source": "slicer",
                                "file_systems": sorted(systems), "tolerance_mm": tolerance_mm})
    for b in tree.branches:
        if b.label != Label.OTHER:
            report.labels[b.name] = "file name" if label_map is None else label_source
    if label_source == "none":
        report.labels.update({b.name: "labels 'none': not taken from the file names, not inferred"
                              for b in tree.branches})
    elif infer:
        tree, rules = infer_labels(tree)
        report.labels.update(rules)
        if not arch:
            n_other = sum(b.label == Label.OTHER for b in tree.branches)
            src = "the file names" if label_map is None else label_source
            report.warnings.append(
                f"{tree_name}: no curve labelled LCCA or RCCA in {src}, so no anatomical labels "
                f"were inferred (the branches keep their curve names and {n_other} of "
                f"{len(tree.branches)} are labelled 'other': a labels file can name them)")
    return tree, report


def _choose_insertion(pieces, edge_nodes, degree, node_pos, w, insertion, arch=True):
    """Which free end is the access: ``(piece index, whether it is the piece's last point)``.

    Without an arch landmark among the labels (``arch=False``: a vessel segment, not a femoral
    to carotid tree) it is the widest free end (median radius of its last five points), the
    proximal end of a tree that narrows as it branches; ends within 1% of the widest count as
    equal and the first of them in file order (a curve's start before its end) wins.

    With one, by default: find the two ends of the longest centerline path in the tree; the
    femoral one is the one with the wider vessel (femoral ~4 mm radius against ~1-2 mm
    intracranially). The superior axis runs from it to the other end. Candidates are free ends
    in the lowest 15% of the tree's extent along that axis whose radius is at least half the
    femoral end's; of them the one furthest to the patient's right (from the named L/R curves;
    otherwise the widest) is the insertion, as the right common femoral is the usual access.
    """
    free = [(i, k) for i in range(len(pieces)) for k in (0, 1) if degree[edge_nodes[i, k]] == 1]
    if insertion is not None:
        def names(i):
            f = Path(pieces[i].source).name
            return (pieces[i].name, f, f.split(".")[0])

        hits = [(i, k) for i, k in free if insertion in names(i)]
        if not hits:
            raise SlicerError(f"insertion {insertion!r} is not a curve with a free end; free ends: "
                              f"{sorted({pieces[i].name for i, _ in free})}")
        return min(hits, key=lambda h: node_pos[edge_nodes[h[0], h[1]]][0])  # deterministic
    if not free:
        raise SlicerError("the curves have no free end to insert from")
    if not arch:
        radii = [_end_radius(pieces[i], bool(k)) for i, k in free]
        return free[next(j for j, r in enumerate(radii) if r >= 0.99 * max(radii))]
    free_nodes = [int(edge_nodes[i, k]) for i, k in free]
    d0 = dijkstra(w, indices=free_nodes[0])
    a = int(np.argmax(np.where(np.isfinite(d0), d0, -1)))
    da = dijkstra(w, indices=a)
    b = int(np.argmax(np.where(np.isfinite(da), da, -1)))

    def radius_at(node):
        i, k = free[free_nodes.index(node)] if node in free_nodes else (None, None)
        return -1.0 if i is None else _end_radius(pieces[i], bool(k))

    fem, head = (a, b) if radius_at(a) >= radius_at(b) else (b, a)
    sup = node_pos[head] - node_pos[fem]
    sup /= np.linalg.norm(sup)
    left = _left_axis(pieces, sup)
    heights = np.array([node_pos[n] @ sup for n in free_nodes])
    lo, hi = heights.min(), heights.max()
    r_fem = radius_at(fem)
    cand = [j for j, (i, k) in enumerate(free)
            if heights[j] <= lo + 0.15 * (hi - lo)
            and _end_radius(pieces[i], bool(k)) >= 0.5 * r_fem]
    if left is not None:
        j = min(cand, key=lambda j: float(node_pos[free_nodes[j]] @ left))
    else:
        j = max(cand, key=lambda j: _end_radius(pieces[free[j][0]], bool(free[j][1])))
    return free[j]


def _left_axis(items, sup: np.ndarray) -> np.ndarray | None:
    """Unit vector to the patient's left from curves named for a side (e.g. LCCA vs RCCA)."""
    left_pts, right_pts = [], []
    for it in items:
        lab = it.label or ""
        # every sided label starts with R or L (RCCA, LSA, ...); aorta, BCT, BA, other do not
        if lab[:1] == "L" and lab in Label.__members__.values():
            left_pts.append(it.points.mean(axis=0))
        elif lab[:1] == "R" and lab in Label.__members__.values():
            right_pts.append(it.points.mean(axis=0))
    if not left_pts or not right_pts:
        return None
    v = np.mean(left_pts, axis=0) - np.mean(right_pts, axis=0)
    v = v - (v @ sup) * sup
    n = np.linalg.norm(v)
    return v / n if n > 1e-6 else None


def _infer_frame(branches: Sequence[Branch], insertion_point: np.ndarray,
                 system: str) -> CoordinateFrame:
    """Patient axes from the data: superior along the principal axis of all centerline points,
    pointing away from the insertion; left from the named sides, else the convention's left
    made perpendicular to it, or, where that is within 30 degrees of the superior axis (a piece
    lying along the file's x axis), the second principal axis turned towards the convention's
    left."""
    pts = np.vstack([b.points for b in branches])
    # principal axis of all centerline points, pointing away from the insertion
    c = pts.mean(axis=0)
    _, _, vt = np.linalg.svd(pts - c, full_matrices=False)
    sup = vt[0] if (c - insertion_point) @ vt[0] > 0 else -vt[0]
    left = _left_axis(branches, sup)
    if left is None:
        std_left = np.array(CoordinateFrame.standard(system).left)
        left = std_left - (std_left @ sup) * sup
        if np.linalg.norm(left) < 0.5:
            left = vt[1] if vt[1] @ std_left >= 0 else -vt[1]
        left = left / np.linalg.norm(left)
    anterior = np.cross(left, sup)
    return CoordinateFrame(system, tuple(float(x) for x in sup), tuple(float(x) for x in left),
                           tuple(float(x) for x in anterior))
