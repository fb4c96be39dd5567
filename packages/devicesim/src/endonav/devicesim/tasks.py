"""Episodes of the five navigation subtasks: which patient, which subtask, where the devices
start, where the target is, and how the patient is stretched.

Everything here is plain NumPy on the host and deterministic:

- **Target sets** (:func:`build_target_set`). For every patient and subtask the finish region
  (``vessel_builder.regions``) is cut into ten equal pieces of arc length and one target is
  drawn in the middle half of each piece (so targets are spread over the branch and at least
  half a piece apart). For a patient that is trained on, five of the ten are the *training*
  targets and the other five the *test* targets (Train10-Test0: "five training targets and five
  different test targets per branch"); for an unseen patient (Train30-Test10's Test10) all ten
  are test targets ("ten test targets per branch"). The draw depends only on the dataset seed,
  the patient id and the subtask, so every method is evaluated on the same targets; the set can
  be written to and read from JSON.
- **Episodes** (:class:`EpisodeSampler`). Sub-environment ``e``'s ``k``-th episode is drawn from
  a counter-based hash of ``(seed, e, k)`` (:func:`episode_bits`, three 32-bit draws): its
  configuration is round robin (``(e + k * num_envs) % n_configurations``), its start point
  uniform by arc length in the start region (draw 0), its target one of the configuration's
  target list (draw 1) and (training only) its augmentation variant (draw 2). The hash is
  integer arithmetic that Python ints, NumPy and torch compute bit for bit alike, so the
  environment draws the same episodes on the device (``env.NavVecEnv``) as
  :meth:`EpisodeSampler.episode` does on the host. The same seed therefore gives the same
  episodes whatever the other sub-environments do.
- **Augmentation** (training only): height and width factors in [0.7, 1.3] (paper, "Dataset").
  The physics compiles each vasculature once, so a patient gets a pool of ``variants``
  stretched copies (drawn from the dataset seed and the patient id; variant 0 is the patient as
  it is, used for evaluation) and each training episode picks one of them.
"""

from __future__ import annotations

import json
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from endonav.vessel_builder.augment import FACTOR_RANGE, Augmentation, augment
from endonav.vessel_builder.regions import TASKS, Interval, TaskRegion, task_regions
from endonav.vessel_builder.tree import TreeError

TARGETS_PER_BRANCH = 10  # targets drawn per patient and subtask
TRAIN_TARGETS = 5  # of those, for a patient that is trained on (the rest are its test targets)
SPLITS = ("train", "eval", "test")


def _key(text: str) -> int:
    """A stable 32-bit number for a name (Python's hash() changes between runs)."""
    return zlib.crc32(text.encode())


_M32 = 0xFFFFFFFF


def _mul32(x, c: int):
    """``(x * c) mod 2**32`` for ``0 <= x < 2**32`` and a 32-bit constant ``c``, never past
    2**49 (``c`` in two 16-bit halves): exact on Python ints, NumPy int64 and torch int64."""
    return (x * (c & 0xFFFF) + (((x * (c >> 16)) & 0xFFFF) << 16)) & _M32


def _mix32(x):
    """A 32-bit integer finaliser (Wellons' "lowbias32") of values in [0, 2**32)."""
    x = x ^ (x >> 16)
    x = _mul32(x, 0x7FEB352D)
    x = x ^ (x >> 15)
    x = _mul32(x, 0x846CA68B)
    return x ^ (x >> 16)


def episode_key(seed, env, counter):
    """32-bit hash of ``(seed, env, counter)``: :func:`_mix32` chained over the key's 32-bit
    words. Elementwise on Python ints, NumPy int64 arrays and torch int64 tensors (any
    device) with identical results."""
    h = 0x9E3779B9
    for word in (counter & _M32, (counter >> 32) & _M32, env & _M32, seed & _M32,
                 (seed >> 32) & _M32):
        h = _mix32(h ^ word)
    return h


def episode_bits(seed, env, counter, draw: int, key=None):
    """32 random bits (an integer in [0, 2**32)) for draw ``draw`` of sub-environment ``env``'s
    ``counter``-th episode under ``seed``: ``_mix32(key ^ _mix32(draw + c))`` with ``key`` =
    :func:`episode_key` (pass it to reuse it over several draws). Same types and guarantee as
    :func:`episode_key`, so host and device draw the same episodes."""
    if key is None:
        key = episode_key(seed, env, counter)
    return _mix32(key ^ _mix32((int(draw) + 0x7F4A7C15) & _M32))


@dataclass(frozen=True)
class Location:
    """A point on the centerlines: arc length ``s`` (mm) along branch ``branch``."""

    branch: str
    s: float

    def point(self, tree) -> np.ndarray:
        return tree.branch(self.branch).point_at(self.s)

    def radius(self, tree) -> float:
        return float(tree.branch(self.branch).radius_at(self.s))

    def on(self, tree, other_tree) -> Location:
        """The same material point on a stretched copy ``other_tree`` of ``tree`` (augmentation
        maps each centerline segment affinely, so the fraction within the segment is kept)."""
        a = tree.branch(self.branch).arc_length
        b = other_tree.branch(self.branch).arc_length
        i = int(np.clip(np.searchsorted(a, self.s, side="right") - 1, 0, len(a) - 2))
        t = (self.s - a[i]) / max(a[i + 1] - a[i], 1e-12)
        return Location(self.branch, float(b[i] + t * (b[i + 1] - b[i])))


def locate_in_region(intervals: Sequence[Interval], u: np.ndarray) -> list[Location]:
    """Map fractions ``u`` in [0, 1] of a region's total arc length to locations."""
    lengths = np.array([iv.length for iv in intervals], dtype=np.float64)
    total = float(lengths.sum())
    if total <= 0:
        raise ValueError("region has zero length")
    edges = np.concatenate([[0.0], np.cumsum(lengths)])
    out = []
    for x in np.atleast_1d(u) * total:
        k = int(np.clip(np.searchsorted(edges, x, side="right") - 1, 0, len(intervals) - 1))
        iv = intervals[k]
        out.append(Location(iv.branch, float(min(iv.s0 + x - edges[k], iv.s1))))
    return out


def draw_targets(region: TaskRegion, rng: np.random.Generator,
                 n: int = TARGETS_PER_BRANCH) -> list[Location]:
    """``n`` targets spread over the finish region: one in the middle half of each of ``n``
    equal pieces of its arc length."""
    u = (np.arange(n) + 0.25 + 0.5 * rng.random(n)) / n
    return locate_in_region(region.finish, u)


@dataclass
class TargetSet:
    """Per patient and subtask, its training and test targets."""

    seed: int
    targets: dict[str, dict[str, dict[str, list[Location]]]] = field(default_factory=dict)

    def get(self, patient: str, task: str, part: str) -> list[Location]:
        """``part`` is "train" or "test"."""
        try:
            out = self.targets[patient][task][part]
        except KeyError:
            raise KeyError(f"target set has no {part!r} targets for patient {patient!r}, task "
                           f"{task!r}") from None
        if not out:
            raise KeyError(f"patient {patient!r} task {task!r} has no {part!r} targets (an "
                           "unseen patient has test targets only)")
        return out

    def to_json(self, path: str | Path | None = None) -> str:
        data = {"format": "endonav-targets/1", "seed": self.seed, "targets": {
            p: {t: {part: [[loc.branch, loc.s] for loc in locs] for part, locs in parts.items()}
                for t, parts in tasks.items()} for p, tasks in self.targets.items()}}
        text = json.dumps(data, indent=1)
        if path is not None:
            Path(path).write_text(text)
        return text

    @classmethod
    def from_json(cls, text_or_path: str | Path) -> TargetSet:
        p = Path(text_or_path) if not str(text_or_path).lstrip().startswith("{") else None
        data = json.loads(p.read_text() if p is not None else str(text_or_path))
        if data.get("format") != "endonav-targets/1":
            raise ValueError(f"{p or 'text'}: not an endonav target set "
                             f"(format {data.get('format')!r})")
        return cls(int(data["seed"]), {
            pid: {t: {part: [Location(str(b), float(s)) for b, s in locs]
                      for part, locs in parts.items()} for t, parts in tasks.items()}
            for pid, tasks in data["targets"].items()})


def build_target_set(patients: Mapping[str, tuple], seed: int,
                     unseen: Sequence[str] = ()) -> TargetSet:
    """Targets for ``patients`` (id -> (tree, regions)); ids in ``unseen`` get ten test targets
    per subtask, the others five training and five test targets (module docstring)."""
    out = TargetSet(int(seed))
    unseen = set(unseen)
    for pid, (_tree, regions) in patients.items():
        out.targets[pid] = {}
        for task, region in regions.items():
            rng = np.random.default_rng([int(seed), _key(pid), TASKS.index(task)])
            locs = draw_targets(region, rng)
            if pid in unseen:
                parts = {"train": [], "test": locs}
            else:
                pick = np.sort(rng.permutation(len(locs))[:TRAIN_TARGETS])
                parts = {"train": [locs[i] for i in pick],
                         "test": [loc for i, loc in enumerate(locs) if i not in set(pick)]}
            out.targets[pid][task] = parts
    return out


@dataclass(frozen=True)
class NavPatient:
    """One patient as the environment uses it: its id, tree, task regions and the stretched
    copies used for training augmentation (``variants[0]`` is the tree itself)."""

    id: str
    tree: object
    regions: dict[str, TaskRegion]
    augmentations: tuple[Augmentation, ...] = (Augmentation(),)
    variants: tuple = ()

    @classmethod
    def make(cls, pid: str, tree, regions: Mapping[str, TaskRegion] | None = None,
             variants: int = 0, seed: int = 0,
             factor_range: tuple[float, float] = FACTOR_RANGE) -> NavPatient:
        """``variants`` stretched copies drawn from ``(seed, pid)`` besides the tree itself.
        Without ``regions`` they are derived from the labels; a tree whose labels give none (a
        vessel segment imported without the aortic arch) is refused with a TreeError."""
        try:
            regions = dict(regions) if regions else task_regions(tree)
        except TreeError as err:
            raise TreeError(f"patient {pid!r} has none of the task regions the navigation env "
                            f"needs ({', '.join(TASKS)}): {err}") from None
        rng = np.random.default_rng([int(seed), _key(pid), _key("augmentation")])
        augs = (Augmentation(),) + tuple(Augmentation.draw(rng, factor_range)
                                         for _ in range(int(variants)))
        trees = (tree,) + tuple(augment(tree, a) for a in augs[1:])
        return cls(pid, tree, regions, augs, trees)


def load_patients(dataset, ids: Sequence[str], variants: int = 0,
                  factor_range: tuple[float, float] = FACTOR_RANGE) -> list[NavPatient]:
    """Read patients ``ids`` of a :class:`~endonav.vessel_builder.dataset.Dataset`."""
    seed = int(dataset.manifest.get("seed", 0))
    out = []
    for pid in ids:
        pat = dataset.load(pid)
        out.append(NavPatient.make(pid, pat.tree, pat.regions or None, variants, seed,
                                   factor_range))
    return out


@dataclass(frozen=True)
class Episode:
    """Everything that defines one navigation attempt (locations on the *unstretched* tree)."""

    config_index: int
    patient: int  # index into the sampler's patients
    task: str
    task_id: int
    start: Location
    target: Location
    target_index: int  # which of the configuration's targets
    variant: int  # augmentation variant (0: none)
    env: int = -1  # sub-environment and episode counter it was drawn for (-1: scheduled)
    counter: int = -1


class EpisodeSampler:
    """Deterministic episodes for ``num_envs`` sub-environments (module docstring).

    ``configurations``: dicts with ``vasculature`` (a patient id) and ``task`` (and optionally
    ``task_id``, else the task's index in ``TASKS``); by default every patient x every subtask
    it has. ``split``: "train" (training targets, augmentation), "eval" (training targets, no
    augmentation) or "test" (test targets, no augmentation). ``start_bins`` > 0: start points
    only at the centres of that many equal parts of each start region (the environment keeps
    one settled device shape per part, :class:`endonav.devicesim.env.NavConfig`); 0: anywhere.
    """

    def __init__(self, patients: Sequence[NavPatient], targets: TargetSet, split: str,
                 seed: int, num_envs: int, configurations: Sequence[Mapping] | None = None,
                 augment: bool = True, start_bins: int = 0) -> None:
        if split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, not {split!r}")
        if not (isinstance(start_bins, (int, np.integer)) and start_bins >= 0):
            raise ValueError(f"EpisodeSampler: start_bins = {start_bins!r} must be an int >= 0")
        self.start_bins = int(start_bins)
        self.patients = list(patients)
        self.targets = targets
        self.split = split
        self.seed = int(seed)
        self.num_envs = int(num_envs)
        index = {p.id: i for i, p in enumerate(self.patients)}
        if configurations is None:
            configurations = [{"vasculature": p.id, "task": t} for p in self.patients
                              for t in TASKS if t in p.regions]
        self.configurations = []
        for c in configurations:
            pid, task = str(c["vasculature"]), str(c["task"])
            if pid not in index:
                raise ValueError(f"configuration {dict(c)}: unknown patient {pid!r}; the "
                                 f"environment holds {sorted(index)}")
            if task not in self.patients[index[pid]].regions:
                raise ValueError(f"configuration {dict(c)}: patient {pid!r} has no task "
                                 f"{task!r} (its tasks: {list(self.patients[index[pid]].regions)})")
            self.configurations.append({"vasculature": pid, "task": task,
                                        "task_id": int(c.get("task_id", TASKS.index(task))),
                                        "patient": index[pid]})
        if not self.configurations:
            raise ValueError("EpisodeSampler: no configurations")
        part = "test" if split == "test" else "train"
        self.target_lists = [targets.get(c["vasculature"], c["task"], part)
                             for c in self.configurations]
        self.augment = bool(augment) and split == "train"

    def episode(self, env: int, counter: int, seed: int | None = None) -> Episode:
        """Sub-environment ``env``'s ``counter``-th episode (``seed``: this sampler's if None)."""
        seed = self.seed if seed is None else int(seed)
        env, counter = int(env), int(counter)
        ci = (env + counter * self.num_envs) % len(self.configurations)
        key = episode_key(seed, env, counter)
        u, ti, var = (episode_bits(seed, env, counter, j, key) for j in range(3))
        n_var = len(self.patients[self.configurations[ci]["patient"]].variants)
        variant = 1 + ((var * (n_var - 1)) >> 32) if (self.augment and n_var > 1) else 0
        return self._make(ci, self.start_fraction(u), (ti * len(self.target_lists[ci])) >> 32,
                          variant, env, counter)

    def start_bin(self, bits: int) -> int:
        """The start part (of ``start_bins``) that 32 random bits choose: ``bits * K >> 32``."""
        return (int(bits) * self.start_bins) >> 32

    def start_fraction(self, bits: int) -> float:
        """The fraction of the start region (in [0, 1)) that 32 random bits choose: the centre
        of their part with ``start_bins``, else ``bits / 2**32``."""
        if self.start_bins:
            return (self.start_bin(bits) + 0.5) / self.start_bins
        return int(bits) / 2.0**32

    def _make(self, ci: int, u: float, ti: int, variant: int, env: int = -1,
              counter: int = -1) -> Episode:
        c = self.configurations[ci]
        start = locate_in_region(self.patients[c["patient"]].regions[c["task"]].start, [u])[0]
        return Episode(ci, c["patient"], c["task"], c["task_id"], start,
                       self.target_lists[ci][int(ti)], int(ti), int(variant), env, counter)

    def _draw(self, ci: int, rng: np.random.Generator, env: int = -1,
              counter: int = -1, target_index: int | None = None) -> Episode:
        c = self.configurations[ci]
        pat = self.patients[c["patient"]]
        region = pat.regions[c["task"]]
        u = rng.random(1)
        if self.start_bins:
            u = (np.floor(u * self.start_bins) + 0.5) / self.start_bins
        start = locate_in_region(region.start, u)[0]
        targets = self.target_lists[ci]
        ti = int(rng.integers(len(targets))) if target_index is None else int(target_index)
        n_var = len(pat.variants)
        variant = int(rng.integers(1, n_var)) if (self.augment and n_var > 1) else 0
        return Episode(ci, c["patient"], c["task"], c["task_id"], start, targets[ti], ti,
                       variant, env, counter)

    def schedule(self, per_task: int, seed: int | None = None) -> list[Episode]:
        """A fixed evaluation plan: ``per_task`` episodes of every subtask, cycling over that
        subtask's configurations and their targets in order; start points from ``seed``."""
        seed = self.seed if seed is None else int(seed)
        out = []
        for task in TASKS:
            cis = [i for i, c in enumerate(self.configurations) if c["task"] == task]
            if not cis:
                continue
            for j in range(int(per_task)):
                ci = cis[j % len(cis)]
                ti = (j // len(cis)) % len(self.target_lists[ci])
                rng = np.random.default_rng([seed, _key("schedule"), TASKS.index(task), j])
                out.append(self._draw(ci, rng, target_index=ti))
        return out
