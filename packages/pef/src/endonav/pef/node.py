"""One node of the pyramid: Train(C; B_init) -> (policy, post-training buffer), and the folder
that holds its outputs (paper eqs. pef_base_training and pef_layer_training).

    <root>/nodes/<hash>/            hash = digest(spec): configurations, parents' hashes,
      spec.json                     agent kind and config, training settings, env, seed
      checkpoint/                   the best-SR agent (endonav.agents state directory)
      buffer/                       the post-training replay buffer (endonav.agents format)
      eval_log.json                 every periodic evaluation (SR, PT, PR, per task)
      metadata.json                 summary: steps, best SR, wall time, throughput, device, code
      DONE.json                     completion marker: sha256 of every file above and the
                                    digests of the parents' outputs this node was trained from

A node trains in a temporary sibling folder (".<hash>.tmp-<id>", with a progress.json) that is
renamed into place only after DONE.json has been written (temp file + os.replace), so a crash or
kill -9 never leaves a folder that looks finished. A node whose files fail their checksums, or
whose parents' outputs changed since it was trained (stale), is trained again."""

from __future__ import annotations

import json
import os
import shutil
import socket
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from endonav.agents.buffer import fuse

from . import agent as agents
from .envs import make_env
from .hashing import canonical_json, digest, sha256_file
from .provenance import code_version, device_name
from .training import LoopSettings, train_loop

SPEC_FORMAT = "endonav-pef-node/1"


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
        f = self.path(h) / "DONE.json"
        if not f.is_file():
            return None
        try:
            return json.loads(f.read_text())
        except json.JSONDecodeError:
            return None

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
        return NodeState("pending")

    def clean_partials(self, h: str) -> None:
        """Remove leftovers of interrupted trainings of `h`."""
        for tmp in self.nodes.glob(f".{h}.tmp-*"):
            shutil.rmtree(tmp, ignore_errors=True)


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
    outputs into place. Safe to call again for a finished node: it returns its summary."""
    spec, h, root = job["spec"], job["hash"], Path(job["root"])
    store = NodeStore(root)
    state = store.state(h, spec["parents"])
    if state.status == "done":
        return {**_read_json(store.path(h) / "metadata.json"), "trained": False}
    for p in spec["parents"]:  # never train from a parent that is missing or fails its checks
        bad = store.verify(p)
        if bad:
            raise NodeFileError(f"node {h}: parent {p} is not usable ({bad})")
    store.clean_partials(h)
    store.nodes.mkdir(parents=True, exist_ok=True)
    tmp = store.nodes / f".{h}.tmp-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        summary = _train(spec, h, tmp, store, job)
        final = store.path(h)
        if final.exists():  # stale or corrupt outputs: move aside, then replace
            old = store.nodes / f".{h}.old-{uuid.uuid4().hex[:8]}"
            os.replace(final, old)
            os.replace(tmp, final)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return {**summary, "trained": True}


def _train(spec: dict, h: str, out: Path, store: NodeStore, job: dict) -> dict:
    t_start = time.time()
    device = _device(job.get("device", "auto"))
    threads = int(job.get("torch_threads") or 0)
    if threads == 0 and device.type == "cpu":
        threads = 1  # small models: one thread is fastest, and oversubscribed cores crawl
    if threads > 0:
        torch.set_num_threads(threads)
    seed = int(spec["seed"])
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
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

    # B_init: the multiset union of the parents' post-training buffers (eq. pef_layer_inputs)
    parents = spec["parents"]
    n_init = 0
    if parents:
        fused = fuse([store.path(p) / "buffer" for p in parents], out / "init_buffer")
        n_init = agents.buffer_size_on_disk(fused)
    capacity = n_init + budget
    if not tr["keep_whole_fusion"]:
        capacity = min(capacity, agents.buffer_capacity(agent))
    if parents:
        buffer = agents.load_buffer(out / "init_buffer", capacity, seed)
        shutil.rmtree(out / "init_buffer")
    else:
        buffer = agents.new_buffer(agent, capacity, seed)

    progress = {"hash": h, "label": job.get("label", ""), "budget": budget, "env_steps": 0,
                "best_sr": None, "pid": os.getpid(), "host": socket.gethostname(),
                "started": t_start, "updated": time.time(), "initial_transitions": n_init}
    write_json_atomic(out / "progress.json", progress)
    settings = LoopSettings(
        steps=budget, eval_interval=int(tr["eval_interval"]),
        eval_episodes=int(tr["eval_episodes"]), stop_success_rate=float(tr["stop_success_rate"]),
        seed_steps=agent.seed_steps if n_init == 0 else 0,  # random exploration from scratch
        pretrain_updates=int(tr["pretrain_updates"] if tr["pretrain_updates"] is not None
                             else agent.seed_steps * agent.cfg.utd))

    def save_best(env_steps: int, sr: float) -> None:
        agents.save_checkpoint(out / "checkpoint", kind, agent, cfg, obs_dim, act_dim,
                               tr["episode_length"], {"env_steps": env_steps, "sr": sr})

    result = train_loop(agent, env, eval_env, buffer, settings, rng, seed, seed + 7919,
                        save_best, out / "progress.json", progress)
    log, env_steps, updates = result.log, result.env_steps, result.updates
    env.close()
    eval_env.close()
    buffer.flush()
    buffer.save(out / "buffer")
    wall = time.time() - t_start
    best = max(log, key=lambda r: r["sr"])
    meta = {"hash": h, "label": job.get("label", ""), "env_steps": env_steps, "updates": updates,
            "budget": budget, "best_sr": best["sr"], "best_at": best["env_steps"],
            "best_pt": best["pt"], "best_pr": best["pr"], "initial_transitions": n_init,
            "final_transitions": len(buffer), "wall_s": wall, "env_steps_per_s": env_steps / wall,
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


def _device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def _read_json(path: Path) -> dict:
    return json.loads(path.read_text())


def spec_json(spec: dict) -> str:
    return canonical_json(spec)
