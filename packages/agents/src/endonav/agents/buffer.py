"""Replay buffers that can be saved, loaded and fused (Progressive Experience Fusion).

A buffer holds transitions `(o, a, r, o', terminated, truncated)` with the configuration they
came from (`env_id`, `task_id`) and their provenance (`source`, `serial`: which buffer first
recorded the transition, and its serial number there). Transitions of one episode are stored
contiguously: the vector-env steps of each environment are staged per environment and an episode
is committed as a block when it ends. This makes sequence sampling a range lookup that can never
cross an episode end.

On-disk format (a directory; see the package README for the full description):

    manifest.json              format name and version, sizes, field dtypes/shapes, the chunk
                               list with a sha256 per file, provenance sources, staging
    <field>-<k:06d>.npy        transitions [start, start+count) of one field, plain .npy
                               (memory-mappable with numpy.load(mmap_mode="r"))
    staging-<field>.npy        in-flight (uncommitted) episode fragments, [num_envs, length, ...]

A directory is written under a temporary name and renamed into place, so a crash never leaves a
half-written buffer that looks whole; loading checks every checksum and shape and names the file
at fault. Nothing is pickled.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import uuid as uuidlib
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

FORMAT = "endonav-replay-buffer"
VERSION = 1
DEFAULT_CHUNK = 1 << 18  # transitions per chunk file


class BufferFileError(ValueError):
    """A buffer directory on disk is missing, malformed, corrupted or incompatible."""


def _fields(obs_dim: int, action_dim: int) -> dict[str, tuple[str, tuple[int, ...]]]:
    return {
        "obs": ("float32", (obs_dim,)),
        "action": ("float32", (action_dim,)),
        "reward": ("float32", ()),
        "next_obs": ("float32", (obs_dim,)),
        "terminated": ("bool", ()),
        "truncated": ("bool", ()),
        "env_id": ("int32", ()),
        "task_id": ("int32", ()),
        "episode": ("int64", ()),  # episode number, unique within the buffer
        "step": ("int32", ()),  # position of the transition within its episode
        "source": ("int32", ()),  # index into the manifest's `sources` (buffer uuids)
        "serial": ("int64", ()),  # serial number of the transition in its source buffer
    }


_TORCH = {"float32": torch.float32, "bool": torch.bool, "int32": torch.int32, "int64": torch.int64}


@dataclass
class SequenceBatch:
    """A batch of sequences of `horizon` transitions (horizon + 1 observations), time-major.

    obs_seq [B, T, D] holds, per row, up to `history` observations before the first one, then the
    horizon + 1 observations of the sequence, then padding; pos [B, horizon + 1] is where
    observation t of the sequence sits in obs_seq (pos[:, 0] = number of history steps)."""

    obs_seq: torch.Tensor
    pos: torch.Tensor
    action: torch.Tensor  # [H, B, A]
    reward: torch.Tensor  # [H, B]
    terminated: torch.Tensor  # [H, B]
    task: torch.Tensor  # [B]
    index: torch.Tensor  # [B] storage index of the first transition

    @property
    def obs(self) -> torch.Tensor:
        """The horizon + 1 observations of each sequence, [H + 1, B, D]."""
        return torch.take_along_dim(self.obs_seq, self.pos.unsqueeze(-1), 1).transpose(0, 1)


def choose_storage_device(nbytes: int) -> torch.device:
    """The GPU when the buffer fits comfortably (half of free memory), else the host."""
    if torch.cuda.is_available():
        free, _ = torch.cuda.mem_get_info()
        if nbytes < free // 2:
            return torch.device("cuda")
    return torch.device("cpu")


class ReplayBuffer:
    """Ring storage of transitions on one device (GPU or host), written and sampled there.

    `add` takes one vector-env step as tensors or arrays with a leading [num_envs] axis and
    stages it per environment on the storage device; every episode that ends in that step is
    committed as a block (in environment order) by one masked scatter, without a host sync.
    `sample` draws sequence starts on the device as well (rejection sampling over candidates:
    a start is valid when its episode holds at least `horizon - 1` later transitions), so a
    training loop on the GPU never waits for the host. `size`, `head` and `len()` read the
    device counters (a sync): call them outside the step loop."""

    CANDIDATES = 16  # start candidates drawn per sampled sequence

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        capacity: int,
        device: str | torch.device = "cpu",
        seed: int = 0,
        uuid: str | None = None,
    ):
        if capacity <= 0:
            raise ValueError("capacity must be positive")
        self.obs_dim, self.action_dim, self.capacity = obs_dim, action_dim, int(capacity)
        self.spec = _fields(obs_dim, action_dim)
        if device == "auto":
            device = choose_storage_device(self.nbytes_per_transition * self.capacity)
        self.device = torch.device(device)
        pin = self.device.type == "cpu" and torch.cuda.is_available()
        # one scratch row past the end: masked-out writes of a commit land there
        self._store = {
            k: torch.zeros(
                (self.capacity + 1, *shape), dtype=_TORCH[dt], device=self.device, pin_memory=pin
            )
            for k, (dt, shape) in self.spec.items()
        }
        self.data = {k: v[: self.capacity] for k, v in self._store.items()}
        # later transitions of the same episode still stored after each row (not saved: derived)
        self._remaining = torch.full((self.capacity + 1,), -1, dtype=torch.int64,
                                     device=self.device)
        dev = self.device
        self._size = torch.zeros((), dtype=torch.int64, device=dev)  # committed transitions
        self._head = torch.zeros((), dtype=torch.int64, device=dev)  # next storage row
        self._next_episode = torch.zeros((), dtype=torch.int64, device=dev)
        self._next_serial = torch.zeros((), dtype=torch.int64, device=dev)
        self.uuid = uuid or uuidlib.uuid4().hex
        self.sources = [self.uuid]
        self.rng = torch.Generator(device=dev)
        self.rng.manual_seed(int(seed))
        self._stage: dict[str, torch.Tensor] = {}
        self._stage_len = torch.zeros(0, dtype=torch.int64, device=dev)
        self._stage_bound = 0  # host upper bound of the longest staged fragment
        self._checked: set[int] = set()  # horizons for which a valid start was seen

    @property
    def nbytes_per_transition(self) -> int:
        return sum(
            int(np.dtype(dt).itemsize * np.prod(s, dtype=np.int64)) for dt, s in self.spec.values()
        )

    @property
    def size(self) -> int:
        return int(self._size)

    @property
    def head(self) -> int:
        return int(self._head)

    @property
    def next_episode(self) -> int:
        return int(self._next_episode)

    @property
    def next_serial(self) -> int:
        return int(self._next_serial)

    def __len__(self) -> int:
        return self.size

    # --- writing ---------------------------------------------------------------------------
    _STAGED = ("obs", "action", "reward", "next_obs", "terminated", "truncated", "task_id")

    def _ensure_stage(self, num_envs: int, length: int) -> None:
        cur_e, cur_l = self._stage["obs"].shape[:2] if self._stage else (0, 0)
        if num_envs <= cur_e and length <= cur_l:
            return
        new_e, new_l = max(num_envs, cur_e), max(length, 2 * cur_l, 16)
        stage = {}
        for k in self._STAGED:
            dt, shape = self.spec[k]
            stage[k] = torch.zeros((new_e, new_l, *shape), dtype=_TORCH[dt], device=self.device)
            if self._stage:
                stage[k][:cur_e, :cur_l] = self._stage[k]
        self._stage = stage
        self._stage_len = torch.cat(
            [self._stage_len, torch.zeros(new_e - cur_e, dtype=torch.int64, device=self.device)]
        )

    def _tensor(self, v, key: str, n: int) -> torch.Tensor:
        dt, shape = self.spec[key]
        t = torch.as_tensor(v) if torch.is_tensor(v) else torch.as_tensor(np.asarray(v))
        return t.to(self.device, _TORCH[dt], non_blocking=True).reshape(n, *shape)

    def add(self, obs, action, reward, next_obs, terminated, truncated, task_id=None) -> None:
        """Add one vector-env step: tensors (any device) or arrays with a leading [num_envs]
        axis. `next_obs` must be the true successor observation (the final observation where an
        episode ended). Episodes are committed when they terminate or are truncated."""
        n = int(obs.shape[0])
        if self._stage_bound + 1 > (self._stage["obs"].shape[1] if self._stage else 0):
            if len(self._stage_len):  # the bound is loose: read the longest fragment (rare sync)
                self._stage_bound = int(self._stage_len.max())
            self._ensure_stage(n, self._stage_bound + 1)
        if n > self._stage["obs"].shape[0]:
            self._ensure_stage(n, self._stage["obs"].shape[1])
        values = {
            "obs": obs, "action": action, "reward": reward, "next_obs": next_obs,
            "terminated": terminated, "truncated": truncated,
            "task_id": np.zeros(n, np.int32) if task_id is None else task_id,
        }
        rows = torch.arange(n, device=self.device)
        cols = self._stage_len[:n].clone()
        for k, v in values.items():
            self._stage[k][rows, cols] = self._tensor(v, k, n)
        self._stage_len[:n] += 1
        self._stage_bound += 1
        ended = self._stage["terminated"][rows, cols] | self._stage["truncated"][rows, cols]
        if self.device.type == "cpu" and not bool(ended.any()):
            return  # (on the host the check is free; on a GPU the masked commit is cheaper)
        self._commit(ended)

    def flush(self) -> None:
        """Commit every in-flight episode fragment, marking its last transition truncated."""
        if not self._stage:
            return
        n = len(self._stage_len)
        live = self._stage_len > 0
        rows = torch.arange(n, device=self.device)
        last = (self._stage_len - 1).clamp_min(0)
        tr = self._stage["truncated"]
        tr[rows, last] = tr[rows, last] | live
        self._commit(live)

    def _commit(self, ended: torch.Tensor) -> None:
        """Write the staged fragments of the environments in `ended` [n] (bool, on the device)
        to the ring as blocks, in environment order; all on the device."""
        n = ended.shape[0]
        C, dev = self.capacity, self.device
        L = self._stage["obs"].shape[1]
        lens = torch.where(ended, self._stage_len[:n], 0)
        if dev.type == "cpu" and bool((lens > C).any()):  # (a GPU keeps the last C rows)
            raise ValueError(
                f"episode of {int(lens.max())} transitions does not fit capacity {self.capacity}"
            )
        offs = torch.cumsum(lens, 0) - lens  # each block's first row, relative to the head
        total = lens.sum()
        t = torch.arange(L, device=dev)
        rel = offs[:, None] + t[None]  # [n, L]
        # inside a fragment, and not overwritten by a later block of the same commit
        keep = (t[None] < lens[:, None]) & (rel >= total - C)
        dest = torch.where(keep, (self._head + rel) % C, C).reshape(-1)
        rank = torch.cumsum(ended.long(), 0) - ended.long()
        meta = {
            "env_id": torch.arange(n, device=dev, dtype=torch.int32)[:, None].expand(n, L),
            "episode": (self._next_episode + rank)[:, None].expand(n, L),
            "step": t.to(torch.int32)[None].expand(n, L),
            "source": torch.full((n, L), self.sources.index(self.uuid), dtype=torch.int32,
                                 device=dev),
            "serial": self._next_serial + rel,
        }
        for k in self._STAGED:
            v = self._stage[k][:n, :L]
            self._store[k].index_put_((dest,), v.reshape(n * L, *v.shape[2:]))
        for k, v in meta.items():
            self._store[k].index_put_((dest,), v.reshape(-1).to(self._store[k].dtype))
        self._remaining.index_put_((dest,), (lens[:, None] - 1 - t[None]).reshape(-1))
        self._remaining[C] = -1
        self._next_episode += ended.long().sum()
        self._next_serial += total
        self._head.copy_((self._head + total) % C)
        self._size.copy_(torch.clamp(self._size + total, max=C))
        self._stage_len[:n] = torch.where(ended, 0, self._stage_len[:n])

    def _recompute_remaining(self) -> None:
        """`_remaining` of every stored row from the episode and step columns (after load)."""
        rows = torch.from_numpy(self.ordered_rows()).to(self.device)
        self._remaining.fill_(-1)
        if len(rows) == 0:
            return
        ep = self.data["episode"][rows]
        _, counts = torch.unique_consecutive(ep, return_counts=True)
        ends = torch.cumsum(counts, 0) - 1  # last position of each run
        run_end = torch.repeat_interleave(ends, counts)
        self._remaining[rows] = run_end - torch.arange(len(rows), device=self.device)

    # --- sampling --------------------------------------------------------------------------
    def sample(self, batch_size: int, horizon: int = 1, history: int = 0) -> SequenceBatch:
        """Uniformly sample `batch_size` sequences of `horizon` consecutive transitions of one
        episode (never crossing an episode end), each preceded by up to `history` earlier
        observations of the same episode (the LSTM burn-in). On the storage device, no sync
        (after the first call per horizon, which checks that a valid start exists)."""
        C, dev = self.capacity, self.device
        if horizon not in self._checked:
            if self.size == 0:
                raise ValueError("cannot sample from an empty replay buffer")
            if not bool((self._remaining[:C] >= horizon - 1).any()):
                raise ValueError(f"no sequence of {horizon} transitions within one episode found")
            self._checked.add(horizon)
        u = torch.rand(batch_size, self.CANDIDATES, generator=self.rng, device=dev)
        cand = (u * self._size).long().clamp_max(C - 1)
        ok = self._remaining[cand] >= horizon - 1
        first_ok = torch.argmax(ok.to(torch.int8), dim=1, keepdim=True)
        i = cand.gather(1, first_ok).squeeze(1)
        row_ok = ok.any(1)  # (a row whose candidates all failed takes another row's start)
        i = torch.where(row_ok, i, i[torch.argmax(row_ok.to(torch.int8))])
        d = self.data
        hl = torch.zeros(batch_size, dtype=torch.long, device=dev)
        if history > 0:  # count preceding observations of the same episode still stored
            k = torch.arange(1, history + 1, device=dev)
            prev = (i[:, None] - k) % C
            same = (d["episode"][prev] == d["episode"][i][:, None]) & (
                d["step"][prev] == d["step"][i][:, None] - k
            ) & (self._remaining[prev] >= 0)
            hl = torch.cumprod(same.long(), dim=1).sum(1)
        T = history + horizon + 1
        j = torch.arange(T, device=dev)
        src = torch.minimum(i[:, None] - hl[:, None] + j, i[:, None] + horizon - 1) % C
        obs_seq = d["obs"][src]
        tail = j[None, :] >= (hl[:, None] + horizon)  # positions of o_H and the padding
        last = (i + horizon - 1) % C
        obs_seq = torch.where(tail[..., None], d["next_obs"][last][:, None], obs_seq)
        steps = (i[None, :] + torch.arange(horizon, device=dev)[:, None]) % C  # [H, B]
        return SequenceBatch(
            obs_seq=obs_seq,
            pos=hl[:, None] + torch.arange(horizon + 1, device=dev),
            action=d["action"][steps],
            reward=d["reward"][steps],
            terminated=d["terminated"][steps],
            task=d["task_id"][i].long(),
            index=i,
        )

    # --- state -----------------------------------------------------------------------------
    def ordered_rows(self) -> np.ndarray:
        """Storage rows of the committed transitions, oldest first."""
        start = self.head if self.size == self.capacity else 0
        return (start + np.arange(self.size)) % self.capacity

    def column(self, name: str) -> np.ndarray:
        """One field of every committed transition, oldest first (a host copy)."""
        return self.data[name][torch.from_numpy(self.ordered_rows()).to(self.device)].cpu().numpy()

    def save(self, path: str | os.PathLike, chunk_size: int = DEFAULT_CHUNK) -> Path:
        """Write the buffer (committed transitions and in-flight fragments) atomically."""
        path = Path(path)
        rows = self.ordered_rows()
        with _atomic_dir(path) as tmp:
            writer = _ChunkWriter(tmp, self.spec, chunk_size)
            for a in range(0, len(rows), chunk_size):
                r = torch.from_numpy(rows[a : a + chunk_size]).to(self.device)
                writer.write({k: v[r].cpu().numpy() for k, v in self.data.items()})
            manifest = self._manifest_base(writer.finish())
            stage = {}
            if self._stage and bool(self._stage_len.any()):
                L = int(self._stage_len.max())
                for k, v in {
                    **{k: v[:, :L] for k, v in self._stage.items()},
                    "length": self._stage_len,
                }.items():
                    arr = np.ascontiguousarray(v.cpu().numpy())
                    stage[k] = _write_npy(tmp / f"staging-{k}.npy", arr)
            manifest["staging"] = stage
            manifest["rng"] = {"device": self.device.type,
                               "torch_state": self.rng.get_state().tolist()}
            _write_json(tmp / "manifest.json", manifest)
        return path

    def _manifest_base(self, chunks: list[dict]) -> dict:
        return {
            "format": FORMAT,
            "version": VERSION,
            "uuid": self.uuid,
            "num_transitions": self.size,
            "obs_dim": self.obs_dim,
            "action_dim": self.action_dim,
            "capacity": self.capacity,
            "head": self.head,
            "next_episode": self.next_episode,
            "next_serial": self.next_serial,
            "sources": self.sources,
            "fields": {k: {"dtype": dt, "shape": list(s)} for k, (dt, s) in self.spec.items()},
            "chunks": chunks,
        }

    @classmethod
    def load(
        cls,
        path: str | os.PathLike,
        capacity: int | None = None,
        device: str | torch.device = "cpu",
        seed: int | None = None,
        verify: bool = True,
    ) -> ReplayBuffer:
        """Read a saved (or fused) buffer, streaming one chunk at a time into storage.

        capacity defaults to the saved one (or the number of transitions, if larger). With the
        saved capacity the storage layout is restored exactly, so a resumed agent samples the
        same batches. A fused buffer becomes the initial replay of a new agent this way."""
        path = Path(path)
        m = read_manifest(path)
        n = m["num_transitions"]
        capacity = capacity or max(m.get("capacity", n), n)
        if capacity < n:
            raise BufferFileError(
                f"{path}: holds {n} transitions, more than capacity {capacity} (to start from "
                f"a subsample, fuse with capacity={capacity})"
            )
        buf = cls(m["obs_dim"], m["action_dim"], capacity, device, seed or 0, uuid=m["uuid"])
        buf.sources = list(m["sources"])
        if buf.uuid not in buf.sources:  # a fused buffer records new transitions as itself
            buf.sources.append(buf.uuid)
        buf._next_episode.fill_(int(m["next_episode"]))
        buf._next_serial.fill_(int(m["next_serial"]))
        same_layout = capacity == m.get("capacity") and n == capacity
        offset = m["head"] if same_layout else 0
        for field, start, arr in iter_chunks(path, m, verify=verify):
            rows = (offset + start + np.arange(len(arr))) % capacity
            buf.data[field][torch.from_numpy(rows).to(buf.device)] = torch.from_numpy(
                np.array(arr)
            ).to(buf.device)
        buf._size.fill_(n)
        buf._head.fill_((offset + n) % capacity)
        buf._recompute_remaining()
        if m.get("staging"):
            st = {
                k: _read_npy(path, path / f"staging-{k}.npy", info, verify)
                for k, info in m["staging"].items()
            }
            length = torch.from_numpy(st.pop("length").astype(np.int64))
            E = len(length)
            buf._ensure_stage(E, max(16, max(a.shape[1] for a in st.values())))
            buf._stage_len = length.to(buf.device)
            buf._stage_bound = int(length.max()) if E else 0
            for k, a in st.items():
                buf._stage[k][:, : a.shape[1]] = torch.from_numpy(np.array(a)).to(buf.device)
        rng = m.get("rng")
        if seed is None and isinstance(rng, dict) and rng.get("device") == buf.device.type:
            buf.rng.set_state(torch.tensor(rng["torch_state"], dtype=torch.uint8))
        return buf


# --- fusion ---------------------------------------------------------------------------------
def fuse(
    parents: Sequence[str | os.PathLike],
    out: str | os.PathLike,
    chunk_size: int = DEFAULT_CHUNK,
    verify: bool = True,
    capacity: int | None = None,
    seed: int = 0,
) -> Path:
    """Multiset union of saved buffers (PEF), streamed from disk one chunk at a time.

    Every committed transition of every parent appears exactly once in `out`, in parent order;
    episode numbers are renumbered to stay unique, and provenance (source buffer uuid, serial
    number there) is carried through, so a fused buffer can be fused again. In-flight staging
    fragments of the parents are not part of the union (call `flush()` before saving a
    post-training buffer). Returns the path of the new buffer.

    With `capacity` set and a union larger than it, `out` holds a uniform random subsample of
    whole episodes instead (see `select_episodes`): sequences are sampled within one episode, so
    dropping single transitions would cut episodes apart, while a kept episode stays intact.
    The kept episodes keep their parent order and every field as stored (provenance included);
    the manifest's `subsample` records the union's and the kept sizes and the seed. The
    selection reads only the parents' `episode` columns (chunk by chunk); the union is never
    held in memory."""
    parents = [Path(p) for p in parents]
    if not parents:
        raise ValueError("fuse needs at least one buffer")
    if capacity is not None and int(capacity) <= 0:
        raise ValueError(f"fuse capacity must be positive, got {capacity}")
    manifests = [read_manifest(p) for p in parents]
    m0 = manifests[0]
    for p, m in zip(parents, manifests, strict=True):
        if m["fields"] != m0["fields"]:
            raise BufferFileError(
                f"{p}: fields {m['fields']} differ from {parents[0]}'s "
                f"{m0['fields']}; buffers of different spaces cannot be fused"
            )
    sources: list[str] = []
    for m in manifests:
        sources += [s for s in m["sources"] if s not in sources]
    spec = {k: (v["dtype"], tuple(v["shape"])) for k, v in m0["fields"].items()}
    out = Path(out)
    fused_uuid = uuidlib.uuid4().hex
    union = sum(m["num_transitions"] for m in manifests)
    keep: list[np.ndarray] | None = None  # per parent: a keep mask over its transitions
    subsample = None
    if capacity is not None and union > int(capacity):
        runs = [episode_runs(p, m, verify) for p, m in zip(parents, manifests, strict=True)]
        lengths = np.concatenate(runs) if runs else np.zeros(0, np.int64)
        chosen = select_episodes(lengths, int(capacity), seed)
        keep, at = [], 0
        for r in runs:
            keep.append(np.repeat(chosen[at : at + len(r)], r))
            at += len(r)
        kept = int(lengths[chosen].sum())
        subsample = {
            "unit": "episode", "seed": int(seed), "capacity": int(capacity),
            "union_transitions": int(union), "union_episodes": int(len(lengths)),
            "kept_transitions": kept, "kept_episodes": int(chosen.sum()),
            "kept_fraction": kept / union,
        }
    with _atomic_dir(out) as tmp:
        writer = _ChunkWriter(tmp, spec, chunk_size)
        episode_offset = 0
        for i, (p, m) in enumerate(zip(parents, manifests, strict=True)):
            remap = np.array([sources.index(s) for s in m["sources"]], np.int32)
            # stream field by field: each parent chunk is read, adjusted, and appended
            for field in spec:
                for _, start, arr in iter_chunks(p, m, verify=verify, only=field):
                    if keep is not None:
                        arr = arr[keep[i][start : start + len(arr)]]
                    if field == "episode":
                        arr = arr + episode_offset
                    elif field == "source":
                        arr = remap[arr]
                    writer.write_field(field, arr)
            episode_offset += m["next_episode"]
        chunks = writer.finish()
        total = union if subsample is None else subsample["kept_transitions"]
        manifest = {
            "format": FORMAT,
            "version": VERSION,
            "uuid": fused_uuid,
            "num_transitions": total,
            "obs_dim": m0["obs_dim"],
            "action_dim": m0["action_dim"],
            "capacity": max(total, 1),
            "head": 0,
            "next_episode": episode_offset,
            "next_serial": 0,
            "sources": sources,
            "fields": m0["fields"],
            "chunks": chunks,
            "staging": {},
            "fused_from": [m["uuid"] for m in manifests],
        }
        if subsample is not None:
            manifest["subsample"] = subsample
        _write_json(tmp / "manifest.json", manifest)
    return out


def episode_runs(path: Path, manifest: dict, verify: bool = True) -> np.ndarray:
    """Lengths of the episodes of a saved buffer in storage order (maximal runs of one episode
    number: an episode cut by the ring counts as the fragment that is stored), streamed from the
    `episode` column chunk by chunk. They sum to the buffer's number of transitions."""
    lengths: list[int] = []
    last = None
    for _, _, arr in iter_chunks(path, manifest, verify=verify, only="episode"):
        if len(arr) == 0:
            continue
        ep = np.asarray(arr)
        cut = np.flatnonzero(ep[1:] != ep[:-1]) + 1
        bounds = np.concatenate([[0], cut, [len(ep)]])
        counts = np.diff(bounds).tolist()
        if last is not None and ep[0] == last:
            lengths[-1] += counts.pop(0)  # the run goes on from the previous chunk
        lengths += counts
        last = ep[-1]
    return np.asarray(lengths, dtype=np.int64)


def select_episodes(lengths: np.ndarray, capacity: int, seed: int) -> np.ndarray:
    """Which episodes a capped fusion keeps (a bool mask over `lengths`): the episodes in a
    random order drawn from `seed` (NumPy PCG64), taken while the next one still fits in
    `capacity` transitions. The order is a uniformly random permutation (with episodes of one
    length, every set of that many episodes is equally likely to be kept; a long episode is
    somewhat more often the one that no longer fits); the kept total is at most `capacity`,
    short of it by less than the length of the first episode that does not fit. An episode
    longer than `capacity` is never kept."""
    lengths = np.asarray(lengths, dtype=np.int64)
    order = np.random.default_rng(int(seed)).permutation(len(lengths))
    fits = np.cumsum(lengths[order]) <= capacity
    n = int(np.argmin(fits)) if not fits.all() else len(order)
    chosen = np.zeros(len(lengths), dtype=bool)
    chosen[order[:n]] = True
    return chosen


# --- file helpers ---------------------------------------------------------------------------
@contextmanager
def _atomic_dir(path: Path) -> Iterator[Path]:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.tmp-{uuidlib.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        yield tmp
        _fsync_dir(tmp)
        if path.exists():  # replace an old buffer: move it aside, move the new one in
            old = path.parent / f".{path.name}.old-{uuidlib.uuid4().hex[:8]}"
            os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old)
        else:
            os.replace(tmp, path)
        _fsync_dir(path.parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _sha256(path: Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def _write_npy(path: Path, arr: np.ndarray) -> dict:
    with open(path, "wb") as f:
        np.lib.format.write_array(f, arr, allow_pickle=False)
        f.flush()
        os.fsync(f.fileno())
    return {
        "file": path.name,
        "sha256": _sha256(path),
        "shape": list(arr.shape),
        "dtype": str(arr.dtype),
    }


def _write_json(path: Path, obj: dict) -> None:
    with open(path, "w") as f:
        json.dump(obj, f, indent=1)
        f.flush()
        os.fsync(f.fileno())


def _read_npy(root: Path, file: Path, info: dict, verify: bool, mmap: bool = False):
    if not file.is_file():
        raise BufferFileError(f"{root}: chunk file {file.name} listed in manifest.json is missing")
    if verify and _sha256(file) != info["sha256"]:
        raise BufferFileError(f"{file}: sha256 checksum mismatch (file corrupted or modified)")
    try:
        arr = np.load(file, mmap_mode="r" if mmap else None, allow_pickle=False)
    except Exception as err:  # numpy's message names no file
        raise BufferFileError(f"{file}: not a readable .npy array ({err})") from None
    if list(arr.shape) != list(info["shape"]) or str(arr.dtype) != info["dtype"]:
        raise BufferFileError(
            f"{file}: holds {arr.dtype}{list(arr.shape)}, manifest says "
            f"{info['dtype']}{info['shape']}"
        )
    return arr


def read_manifest(path: str | os.PathLike) -> dict:
    """Read and check a buffer's manifest.json; raises BufferFileError naming the problem."""
    path = Path(path)
    mf = path / "manifest.json"
    if not mf.is_file():
        raise BufferFileError(f"{path}: not a replay buffer (no manifest.json)")
    try:
        m = json.loads(mf.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise BufferFileError(f"{mf}: not valid JSON ({err})") from None
    if m.get("format") != FORMAT:
        raise BufferFileError(f"{mf}: format {m.get('format')!r} is not {FORMAT!r}")
    if m.get("version") != VERSION:
        raise BufferFileError(f"{mf}: version {m.get('version')} unsupported (expected {VERSION})")
    for key in ("num_transitions", "obs_dim", "action_dim", "fields", "chunks", "sources"):
        if key not in m:
            raise BufferFileError(f"{mf}: missing key {key!r}")
    n = m["num_transitions"]
    for field in m["fields"]:
        spans = sorted((c["start"], c["count"]) for c in m["chunks"] if c["field"] == field)
        covered = 0
        for start, count in spans:
            if start != covered:
                raise BufferFileError(
                    f"{mf}: chunks of field {field!r} do not cover "
                    f"transitions {covered}..{start} contiguously"
                )
            covered += count
        if covered != n:
            raise BufferFileError(
                f"{mf}: field {field!r} has {covered} transitions, manifest says {n}"
            )
    return m


def iter_chunks(path: Path, manifest: dict, verify: bool = True, only: str | None = None):
    """Yield (field, start, memory-mapped array) for every chunk, checked against the manifest."""
    fields = manifest["fields"]
    for c in manifest["chunks"]:
        if only is not None and c["field"] != only:
            continue
        f = fields[c["field"]]
        info = {"sha256": c["sha256"], "shape": [c["count"], *f["shape"]], "dtype": f["dtype"]}
        yield c["field"], c["start"], _read_npy(path, path / c["file"], info, verify, mmap=True)


class _ChunkWriter:
    """Appends rows field by field into fixed-size .npy chunk files."""

    def __init__(self, root: Path, spec: dict, chunk_size: int):
        self.root, self.spec, self.chunk_size = root, spec, int(chunk_size)
        self.pending: dict[str, list[np.ndarray]] = {k: [] for k in spec}
        self.pending_rows = dict.fromkeys(spec, 0)
        self.written = dict.fromkeys(spec, 0)
        self.chunks: list[dict] = []

    def write(self, cols: dict[str, np.ndarray]) -> None:
        for k, v in cols.items():
            self.write_field(k, v)

    def write_field(self, field: str, arr: np.ndarray) -> None:
        arr = np.asarray(arr, dtype=self.spec[field][0])
        while len(arr):
            take = min(len(arr), self.chunk_size - self.pending_rows[field])
            self.pending[field].append(np.array(arr[:take]))
            self.pending_rows[field] += take
            arr = arr[take:]
            if self.pending_rows[field] == self.chunk_size:
                self._flush(field)

    def _flush(self, field: str) -> None:
        if not self.pending_rows[field]:
            return
        data = np.concatenate(self.pending[field])
        k = sum(1 for c in self.chunks if c["field"] == field)
        info = _write_npy(self.root / f"{field}-{k:06d}.npy", data)
        self.chunks.append(
            {
                "field": field,
                "file": info["file"],
                "start": self.written[field],
                "count": len(data),
                "sha256": info["sha256"],
            }
        )
        self.written[field] += len(data)
        self.pending[field], self.pending_rows[field] = [], 0

    def finish(self) -> list[dict]:
        for k in self.spec:
            self._flush(k)
        return self.chunks
