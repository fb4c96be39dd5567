"""Where nodes run: in this process (LocalExecutor, the default, no services) or as Ray tasks
(RayExecutor: one task per node with the GPU and CPU resources asked for, on a local Ray or a
cluster given by address). A job is a plain JSON-able dict, so a node trains the same way
everywhere; with the same seeds (and torch thread count) the results are the same. On a
cluster every worker must see the experiment root on a shared filesystem.

The local executor runs a batch of independent jobs (one wave of the pyramid: nodes whose
parents are all in earlier waves); the Ray executor takes the whole graph at once, each node a
task that starts as soon as its own parents are done. Both return, per job, the node's summary
or the error it raised; nodes that succeed are kept even when others fail."""

from __future__ import annotations

import os
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from .node import train_node


@dataclass
class JobResult:
    hash: str
    summary: dict | None = None
    error: str | None = None
    blocked: bool = False  # not run: a parent failed

    @property
    def ok(self) -> bool:
        return self.error is None


class LocalExecutor:
    name = "local"

    def __init__(self, on_result: Callable[[JobResult], None] | None = None):
        self.on_result = on_result

    def run(self, jobs: Sequence[dict]) -> list[JobResult]:
        out = []
        for job in jobs:
            try:
                res = JobResult(job["hash"], summary=train_node(job))
            except Exception:  # a failed node does not stop its siblings
                res = JobResult(job["hash"], error=traceback.format_exc(limit=8))
            if self.on_result:
                self.on_result(res)
            out.append(res)
        return out

    def close(self) -> None:
        pass


def _ray_train(job: dict, *parents_done: dict) -> dict:
    # the parents' summaries are passed only so that Ray starts this task after them
    return train_node(job)


class RayExecutor:
    """Nodes as Ray tasks. `address=None` starts a local Ray (with `num_cpus`/`num_gpus` if
    given), "auto" or "ray://host:port" joins a cluster. Each node asks for `gpus_per_node`
    GPUs (fractions allowed, 0 on a CPU) and `cpus_per_node` CPUs."""

    name = "ray"
    runs_graphs = True

    def __init__(self, address: str | None = None, gpus_per_node: float = 1.0,
                 cpus_per_node: float = 1.0, num_cpus: int | None = None,
                 num_gpus: int | None = None, on_result: Callable[[JobResult], None] | None = None,
                 init_kwargs: dict | None = None):
        try:
            import ray
        except ImportError:
            raise RuntimeError("the Ray executor needs ray: "
                               "pip install 'endonav-pef[ray]'") from None
        self.ray = ray
        self.on_result = on_result
        self._owns = False
        if not ray.is_initialized():
            kw = dict(init_kwargs or {})
            if address is None:  # always a fresh local cluster, never one found lying around
                address = "local"
                kw.setdefault("num_cpus", num_cpus)
                kw.setdefault("num_gpus", num_gpus)
                kw.setdefault("include_dashboard", False)
            # workers must import this package from the same environment
            env = {"env_vars": {"PYTHONHASHSEED": os.environ.get("PYTHONHASHSEED", "0")}}
            ray.init(address=address, runtime_env=env, log_to_driver=False, **kw)
            self._owns = True
        self.remote = ray.remote(num_gpus=gpus_per_node, num_cpus=cpus_per_node,
                                 max_retries=0)(_ray_train)

    def run(self, jobs: Sequence[dict]) -> list[JobResult]:
        return self.run_graph(jobs, {})

    def run_graph(self, jobs: Sequence[dict], deps: dict[str, list[str]]) -> list[JobResult]:
        """Submit every job at once (parents before children); a job waits for the jobs whose
        hashes `deps` lists, and is reported blocked if one of them fails."""
        ray = self.ray
        by_hash: dict[str, object] = {}
        refs = {}
        for job in jobs:
            parents = [by_hash[p] for p in deps.get(job["hash"], []) if p in by_hash]
            ref = self.remote.remote(job, *parents)
            by_hash[job["hash"]] = ref
            refs[ref] = job["hash"]
        failed: set[str] = set()
        results: dict[str, JobResult] = {}
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            ref = done[0]
            h = refs[ref]
            try:
                res = JobResult(h, summary=ray.get(ref))
            except Exception as err:  # RayTaskError carries the remote traceback
                up = [p for p in deps.get(h, []) if p in failed or p not in results]
                res = JobResult(h, error=str(err), blocked=bool(up))
                failed.add(h)
            results[h] = res
            if self.on_result:
                self.on_result(res)
        return [results[job["hash"]] for job in jobs]

    def close(self) -> None:
        if self._owns:
            self.ray.shutdown()
            self._owns = False


def make_executor(name: str, **kwargs):
    if name == "local":
        return LocalExecutor(on_result=kwargs.get("on_result"))
    if name == "ray":
        return RayExecutor(**kwargs)
    raise ValueError(f"executor {name!r} is not 'local' or 'ray'")
