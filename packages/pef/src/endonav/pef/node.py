"""One node of the pyramid: Train(C; B_init) -> (policy, post-training buffer), and the folder
that holds its outputs (paper eqs. pef_base_training and pef_layer_training).

    <root>/nodes/<hash>/            hash = digest(spec): configurations, parents' hashes,
      spec.json                     agent kind and config, training settings, env, seed
      checkpoint/                   the best-SR agent (endonav.agents state directory)
      buffer/                       the post-training replay buffer (endonav.agents format)
      eval_log.json                 every periodic evaluation (SR, PT, PR, per task)
      metadata.json                 summary: steps, best SR, wall time, throughput, device,
                                    code, and `fusion` (size of the parents' union and the
                                    fraction of it kept as the initial replay)
      DONE.json                     completion marker: sha256 of every file above and the
                                    digests of the parents' outputs this node was trained from

A node trains in a temporary sibling folder (".<hash>.tmp-<id>", with a progress.json) that is
renamed into place only after DONE.json has been written (temp file + os.replace), so a crash or
kill -9 never leaves a folder that looks finished. A node whose files fail their checksums, or
whose parents' outputs changed since it was trained (stale), is trained again.

A node with `checkpoint_interval > 0` also writes, at the end of every segment of that many env
steps, a resumable checkpoint into a stable sibling folder that a later run finds:

    <root>/nodes/.<hash>.partial/
      PARTIAL.json                  env steps, segment, the parents' output digests, sha256 of
                                    every file outside buffer/ (written last)
      spec.json                     the node's spec (a resume needs it equal)
      state/                        agent with optimisers, loop counters and RNG, eval log
      buffer/                       the replay buffer with its in-flight fragments
      checkpoint/                   the best-SR agent so far (once an evaluation has run)

It is replaced as a whole at each segment end, kept when training fails or is killed, and
removed once the node is done. A node that finds one resumes from it and ends as the
uninterrupted training does (bit for bit on the CPU)."""

from __future__ import annotations

import json
import os
import shutil
import socket
import sys
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from endonav.agents.buffer import BufferFileError, ReplayBuffer, _atomic_dir, fuse, read_manifest
from endonav.agents.checkpoint import CheckpointError, load_state, save_state
from endonav.agents.train import check_config

from . import agent as agents
from .envs import make_env
from .hashing import canonical_json, digest, seed_from, sha256_file
from .provenance import code_version, device_name
from .training import LoopSettings, make_loop

SPEC_FORMAT = "endonav-pef-node/1"
PARTIAL_FORMAT = "endonav-pef-partial/1"


class NodeFileError(ValueError):
    """A node folder is incomplete or fails its checksums."""


def node_hash(spec: dict) -> str:
    return digest(spec)


def write_json_atomic(path: Path, obj: Any) -> None:
    """Write JSON to a temporary file, fsync it, and os.replace it onto `path`."""
    tmp = path.parent / f".{path.name}.tmp-{uuid.uuid4().hex[:8]}"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1, sort_keys=True)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


@dataclass
class NodeState:
    status: str  # "done", "stale", "corrupt", "running", "pending"
    reason: str = ""
    progress: dict | None = None


class NodeStore:
    """The node folders under one experiment root."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        self.nodes = self.root / "nodes"

    def path(self, h: str) -> Path:
        return self.nodes / h

    def done_marker(self, h: str) -> dict | None:
        return _marker(self.path(h) / "DONE.json")

    def output_digest(self, h: str) -> str | None:
        """Digest of a finished node's outputs (changes whenever it is retrained)."""
        done = self.done_marker(h)
        return None if done is None else digest(done["files"])

    def verify(self, h: str) -> str | None:
        """None if node `h` is finished and every file matches its checksum, else the reason."""
        done = self.done_marker(h)
        if done is None:
            return "no completion marker"
        base = self.path(h)
        for rel, sha in done["files"].items():
            f = base / rel
            if not f.is_file():
                return f"{rel} missing"
            if sha256_file(f) != sha:
                return f"{rel} fails its sha256 checksum"
        return None

    def running(self, h: str) -> dict | None:
        """progress.json of an in-flight training of `h` (None if there is none)."""
        best = None
        for tmp in self.nodes.glob(f".{h}.tmp-*"):
            f = tmp / "progress.json"
            if f.is_file():
                try:
                    p = json.loads(f.read_text())
                except json.JSONDecodeError:
                    continue
                if best is None or p.get("updated", 0) > best.get("updated", 0):
                    best = p
        return best

    def partial_path(self, h: str) -> Path:
        """The resumable checkpoint of an unfinished training of `h`."""
        return self.nodes / f".{h}.partial"

    def partial_marker(self, h: str) -> dict | None:
        """PARTIAL.json of `h`'s resumable checkpoint (None if there is none or it is
        unreadable)."""
        return _marker(self.partial_path(h) / "PARTIAL.json")

    def state(self, h: str, parents: list[str], verify: bool = True) -> NodeState:
        done = self.done_marker(h)
        if done is not None:
            if verify:
                bad = self.verify(h)
                if bad:
                    return NodeState("corrupt", bad)
            want = {p: self.output_digest(p) for p in parents}
            if done.get("parents", {}) != want:
                return NodeState("stale", "parents were retrained since")
            return NodeState("done")
        prog = self.running(h)
        if prog is not None and _alive(prog):
            return NodeState("running", progress=prog)
        mark = self.partial_marker(h)
        if mark is not None:
            return NodeState("pending", f"resumes at {mark.get('env_steps')} of "
                             f"{mark.get('budget')} env steps", progress=mark)
        return NodeState("pending")

    def clean_partials(self, h: str) -> None:
        """Remove the temporary folders of interrupted trainings of `h` and of an interrupted
        checkpoint write. The resumable checkpoint (`partial_path`) is kept; if a kill came
        while it was being replaced (the old one moved aside, the new one not yet in place),
        the old one is put back."""
        part = self.partial_path(h)
        olds = sorted(self.nodes.glob(f".{part.name}.old-*"))
        if olds and not part.exists():
            os.replace(olds.pop(), part)
        for tmp in [*self.nodes.glob(f".{h}.tmp-*"), *self.nodes.glob(f".{part.name}.tmp-*"),
                    *olds]:
            shutil.rmtree(tmp, ignore_errors=True)


def _marker(f: Path) -> dict | None:
    """A marker file's JSON (None if there is none or it is unreadable)."""
    if not f.is_file():
        return None
    try:
        return json.loads(f.read_text())
    except json.JSONDecodeError:
        return None


def _alive(progress: dict) -> bool:
    """A training is alive if its progress file is fresh, or its local process still runs."""
    if progress.get("host") == socket.gethostname():
        try:
            os.kill(int(progress["pid"]), 0)
            return True
        except (OSError, KeyError, ValueError):
            return False
    return time.time() - float(progress.get("updated", 0)) < 600


# --- training a node ------------------------------------------------------------------------
def train_node(job: dict) -> dict:
    """Train one node (a JSON job: spec, hash, root, label, device, torch_threads) and move its
    outputs into place, resuming from its resumable checkpoint if it has one. Safe to call
    again for a finished node: it returns its summary."""
    spec, h, root = job["spec"], job["hash"], Path(job["root"])
    store = NodeStore(root)
    state = store.state(h, spec["parents"])
    if state.status == "done":
        shutil.rmtree(store.partial_path(h), ignore_errors=True)  # a finished node never resumes
        return {**_read_json(store.path(h) / "metadata.json"), "trained": False}
    for p in spec["parents"]:  # never train from a parent that is missing or fails its checks
        bad = store.verify(p)
        if bad:
            raise NodeFileError(f"node {h}: parent {p} is not usable ({bad})")
    store.nodes.mkdir(parents=True, exist_ok=True)
    store.clean_partials(h)
    resume = check_partial(store, h, spec)
    tmp = store.nodes / f".{h}.tmp-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        summary = _train(spec, h, tmp, store, job, resume)
        final = store.path(h)
        if final.exists():  # stale or corrupt outputs: move aside, then replace
            old = store.nodes / f".{h}.old-{uuid.uuid4().hex[:8]}"
            os.replace(final, old)
            os.replace(tmp, final)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)  # the resumable checkpoint, if any, stays
        raise
    shutil.rmtree(store.partial_path(h), ignore_errors=True)
    return {**summary, "trained": True}


def check_partial(store: NodeStore, h: str, spec: dict) -> dict | None:
    """The PARTIAL.json of node `h`'s resumable checkpoint if the node can resume from it, None
    if it has none. One written from parents that were retrained since is moved aside (with a
    message) and None returned; one that is unreadable, fails its checksums or holds another
    spec raises NodeFileError naming the folder: it is never overwritten."""
    part = store.partial_path(h)
    if not part.exists():
        return None
    refuse = f"; delete {part} to train node {h} from its start"
    try:
        mark = json.loads((part / "PARTIAL.json").read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise NodeFileError(f"{part}: not a resumable node checkpoint (PARTIAL.json: "
                            f"{err}){refuse}") from None
    if mark.get("format") != PARTIAL_FORMAT or mark.get("hash") != h:
        raise NodeFileError(f"{part}: PARTIAL.json is not a {PARTIAL_FORMAT} marker of node "
                            f"{h}{refuse}")
    want = {p: store.output_digest(p) for p in spec["parents"]}
    if mark.get("parents") != want:
        aside = store.nodes / f".{h}.partial.stale-{uuid.uuid4().hex[:8]}"
        os.replace(part, aside)
        print(f"[pef] node {h}: its parents were retrained since its resumable checkpoint was "
              f"written; moved it to {aside} and training the node from its start",
              file=sys.stderr, flush=True)
        return None
    try:
        saved = json.loads((part / "spec.json").read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise NodeFileError(f"{part}: spec.json unreadable ({err}){refuse}") from None
    if canonical_json(saved) != canonical_json(spec):
        diff = sorted(k for k in {**saved, **spec} if saved.get(k) != spec.get(k))
        raise NodeFileError(f"{part}: holds a training of another spec (differs in "
                            f"{', '.join(diff)}){refuse}")
    for rel, sha in mark.get("files", {}).items():
        f = part / rel
        if not f.is_file() or sha256_file(f) != sha:
            what = "fails its sha256 checksum" if f.is_file() else "missing"
            raise NodeFileError(f"{part}: {rel} {what}{refuse}")
    return mark


def _train(spec: dict, h: str, out: Path, store: NodeStore, job: dict,
           resume: dict | None = None) -> dict:
    t_start = time.time()
    device = _device(job.get("device", "auto"))
    threads = int(job.get("torch_threads") or 0)
    if threads == 0 and device.type == "cpu":
        threads = 1  # small models: one thread is fastest, and oversubscribed cores crawl
    if threads > 0:
        torch.set_num_threads(threads)
    seed = int(spec["seed"])
    torch.manual_seed(seed)
    write_json_atomic(out / "spec.json", spec)
    tr, env_spec = spec["training"], spec["env"]
    configs = spec["configurations"]
    env = make_env(env_spec["factory"], configs, "train", seed, tr["num_envs"], env_spec["kwargs"])
    eval_env = make_env(env_spec["factory"], configs, "eval", seed + 1, tr["eval_num_envs"],
                        env_spec["kwargs"])
    obs_dim = int(env.single_observation_space.shape[0])
    act_dim = int(env.single_action_space.shape[0])
    kind = spec["agent"]["kind"]
    cfg = agents.agent_config(kind, spec["agent"]["config"])
    agent = agents.build_agent(kind, cfg, obs_dim, act_dim, tr["episode_length"], device)
    budget = int(tr["steps"])
    parents = spec["parents"]
    part = store.partial_path(h)
    log: list[dict] = []
    past = {"wall_s": 0.0, "resumed_at": []}  # of the trainings this one continues

    if resume is None:
        # B_init: the multiset union of the parents' post-training buffers (eq. pef_layer_inputs)
        n_init, fusion = 0, None
        if parents:
            fusion, n_init = _fuse_parents(parents, store, out / "init_buffer", h,
                                           None if tr["keep_whole_fusion"]
                                           else agents.buffer_capacity(agent))
        capacity = n_init + budget
        if not tr["keep_whole_fusion"]:
            capacity = min(capacity, agents.buffer_capacity(agent))
        if parents:
            buffer = agents.load_buffer(out / "init_buffer", capacity, seed)
            shutil.rmtree(out / "init_buffer")
        else:
            buffer = agents.new_buffer(agent, capacity, seed)
    else:
        tree, buffer = _load_partial(part, h, agent, cfg, device)
        n_init = int(tree["initial_transitions"])
        fusion = tree.get("fusion")
        log = list(tree["log"])
        past = {"wall_s": float(tree["wall_s"]),
                "resumed_at": [*tree["resumed_at"], int(tree["loop"]["env_steps"])]}
        if (part / "checkpoint").is_dir():
            shutil.copytree(part / "checkpoint", out / "checkpoint", copy_function=_link_or_copy)

    progress = {"hash": h, "label": job.get("label", ""), "budget": budget,
                "env_steps": int(tree["loop"]["env_steps"]) if resume is not None else 0,
                "best_sr": max((r["sr"] for r in log), default=None), "pid": os.getpid(),
                "host": socket.gethostname(), "started": t_start, "updated": time.time(),
                "initial_transitions": n_init, "resumed_at": past["resumed_at"]}
    write_json_atomic(out / "progress.json", progress)
    utd = float(tr.get("utd") or agent.cfg.utd)
    settings = LoopSettings(
        steps=budget, eval_interval=int(tr["eval_interval"]),
        eval_episodes=int(tr["eval_episodes"]), stop_success_rate=float(tr["stop_success_rate"]),
        seed_steps=agent.seed_steps if n_init == 0 else 0,  # random exploration from scratch
        pretrain_updates=int(tr["pretrain_updates"] if tr["pretrain_updates"] is not None
                             else agent.seed_steps * utd),
        utd=utd, checkpoint_interval=int(tr.get("checkpoint_interval", 0)))

    def save_best(env_steps: int, sr: float) -> None:
        agents.save_checkpoint(out / "checkpoint", kind, agent, cfg, obs_dim, act_dim,
                               tr["episode_length"], {"env_steps": env_steps, "sr": sr})

    def segment_end(loop) -> None:
        _save_partial(part, spec, h, store, loop, buffer, out / "checkpoint", {
            "kind": kind, "config": agents.config_dict(cfg), "agent": agent.state_dict(),
            "loop": loop.state_dict(), "log": log,
            "initial_transitions": n_init, "fusion": fusion,
            "capacity": int(buffer.capacity), "wall_s": past["wall_s"] + time.time() - t_start,
            "resumed_at": past["resumed_at"]})

    loop = make_loop(agent, env, eval_env, buffer, settings, seed, seed + 7919, save_best, log,
                     out / "progress.json", progress,
                     on_segment_end=segment_end if settings.checkpoint_interval > 0 else None)
    if resume is not None:
        loop.load_state_dict(tree["loop"])
    loop.run()
    st = loop.state
    env_steps, updates = st.env_steps, st.updates
    env.close()
    eval_env.close()
    buffer.flush()
    buffer.save(out / "buffer")
    wall = past["wall_s"] + time.time() - t_start
    best = max(log, key=lambda r: r["sr"])
    meta = {"hash": h, "label": job.get("label", ""), "env_steps": env_steps, "updates": updates,
            "budget": budget, "best_sr": best["sr"], "best_at": best["env_steps"],
            "best_pt": best["pt"], "best_pr": best["pr"], "initial_transitions": n_init,
            "final_transitions": len(buffer), "fusion": fusion, "wall_s": wall,
            "env_steps_per_s": env_steps / wall,
            "resumed_at": past["resumed_at"],
            "device": device_name(device), "code_version": code_version(),
            "torch_threads": torch.get_num_threads()}
    write_json_atomic(out / "eval_log.json", log)
    write_json_atomic(out / "metadata.json", meta)
    (out / "progress.json").unlink()
    files = {str(f.relative_to(out)): sha256_file(f) for f in sorted(out.rglob("*"))
             if f.is_file()}
    write_json_atomic(out / "DONE.json", {
        "hash": h, "files": files, "completed": time.time(),
        "parents": {p: store.output_digest(p) for p in parents}})
    return meta


def _fuse_parents(parents: list[str], store: NodeStore, dest: Path, h: str,
                  capacity: int | None) -> tuple[dict, int]:
    """Fuse the parents' post-training buffers into `dest`: the whole multiset union, or, with
    `capacity` set and the union larger, a uniform random subsample of whole episodes of at most
    `capacity` transitions (`endonav.agents.buffer.fuse`), drawn with a seed derived from the
    node's hash, so the node's spec determines the subset. Returns the record kept in the
    node's metadata (`fusion`) and the number of transitions in `dest`."""
    seed = seed_from(h, "fusion")
    fuse([store.path(p) / "buffer" for p in parents], dest, capacity=capacity, seed=seed)
    m = read_manifest(dest)
    n = int(m["num_transitions"])
    sub = m.get("subsample")
    union = int(sub["union_transitions"]) if sub else n
    return {"union_transitions": union, "kept_transitions": n,
            "kept_fraction": n / union if union else 1.0, "capped": sub is not None,
            "capacity": capacity, "seed": seed if sub else None}, n


def _save_partial(part: Path, spec: dict, h: str, store: NodeStore, loop, buffer, best: Path,
                  tree: dict) -> None:
    """Replace node `h`'s resumable checkpoint as a whole (temporary folder + os.replace)."""
    with _atomic_dir(part) as tmp:
        write_json_atomic(tmp / "spec.json", spec)
        save_state(tmp / "state", tree)
        buffer.save(tmp / "buffer")  # chunks carry their own sha256 (checked when loaded)
        if best.is_dir():
            shutil.copytree(best, tmp / "checkpoint", copy_function=_link_or_copy)
        files = {str(f.relative_to(tmp)): sha256_file(f) for f in sorted(tmp.rglob("*"))
                 if f.is_file() and f.relative_to(tmp).parts[0] != "buffer"}
        write_json_atomic(tmp / "PARTIAL.json", {
            "format": PARTIAL_FORMAT, "hash": h, "env_steps": loop.state.env_steps,
            "segment": loop.state.segment, "budget": int(spec["training"]["steps"]),
            "files": files, "written": time.time(),
            "parents": {p: store.output_digest(p) for p in spec["parents"]}})


PARTIAL_STATE_KEYS = ("kind", "config", "agent", "loop", "log",
                      "initial_transitions", "capacity", "wall_s", "resumed_at")


def _load_partial(part: Path, h: str, agent, cfg, device) -> tuple[dict, ReplayBuffer]:
    """The state tree and replay buffer of a checked resumable checkpoint, the agent loaded."""
    refuse = f"; delete {part} to train node {h} from its start"
    try:
        tree = load_state(part / "state")
        missing = [k for k in PARTIAL_STATE_KEYS if k not in tree]
        if missing:
            raise CheckpointError(f"state lacks {missing}")
        check_config(part, tree["config"], agents.config_dict(cfg))
        agent.load_state_dict(agents._to_device(tree["agent"], device))
        buffer = ReplayBuffer.load(part / "buffer", capacity=int(tree["capacity"]),
                                   device="auto", seed=None, verify=True)
    except (CheckpointError, BufferFileError, KeyError, ValueError, RuntimeError) as err:
        raise NodeFileError(f"{part}: cannot resume from it ({err}){refuse}") from None
    return tree, buffer


def _link_or_copy(src: str, dst: str) -> None:
    """Hard-link a file (state files are replaced, never edited, so sharing one is safe), or
    copy it where links are not possible."""
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def _device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def _read_json(path: Path) -> dict:
    return json.loads(path.read_text())


def spec_json(spec: dict) -> str:
    return canonical_json(spec)
