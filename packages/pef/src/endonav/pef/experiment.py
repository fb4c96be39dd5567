"""An experiment, declared in TOML: the pyramid, the methods (PEF pyramids and the baselines
trained directly on the whole configuration set), training settings, evaluation and report.

Shipped configs live in `endonav/pef/configs/` (`demo`, `train10_test0`, `train30_test10`);
`load_experiment("demo")` finds them by name, any other argument is read as a path. Every
setting and its default is documented in the package README ("Experiment configs")."""

from __future__ import annotations

import copy
import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from .agent import AGENT_KINDS, agent_config, config_dict
from .hashing import seed_from
from .node import SPEC_FORMAT, node_hash
from .pyramid import Dimension, Pyramid

# Training settings of a node and their defaults (paper section "Training" / "Evaluation").
TRAINING_DEFAULTS: dict[str, Any] = {
    "steps": 1_000_000,  # environment steps per node (paper)
    "eval_interval": 250_000,  # env steps between evaluations (paper)
    "eval_episodes": 50,  # episodes per evaluation (paper)
    "stop_success_rate": 100.0,  # stop once an evaluation reaches this SR (paper: 100%)
    "episode_length": 200,  # training timeout in steps; sets TD-MPC2's discount (paper: 200)
    "num_envs": 1,  # parallel training environments of a node (endonav choice)
    "eval_num_envs": 1,  # parallel evaluation environments (endonav choice)
    "keep_whole_fusion": True,  # replay capacity >= fused size + budget: nothing is dropped
    "pretrain_updates": None,  # updates on the initial data; None: seed_steps * utd (ref)
    "utd": None,  # updates per env step summed over envs; None: the agent config's `utd`
    "checkpoint_interval": 0,  # env steps per resumable segment of a node; 0: none (endonav)
}
# Settings whose default leaves training as it is without them: a node's spec holds them only
# when set to something else, so nodes that do not set them keep their hashes.
NEUTRAL_TRAINING: dict[str, Any] = {"utd": None, "checkpoint_interval": 0}
METHOD_KINDS = ("pyramid", "direct")


class ExperimentError(ValueError):
    """An experiment config is malformed; the message names the file and the key."""


@dataclass
class Method:
    name: str
    kind: str  # "pyramid": PEF over the declared pyramid; "direct": one agent on everything
    agent: str  # "tdmpc2" or "sac"
    agent_overrides: dict = field(default_factory=dict)
    training: dict = field(default_factory=dict)  # overrides of [training] for this method
    layers: dict[int, dict] = field(default_factory=dict)  # per-layer training overrides
    label: str = ""


@dataclass
class Experiment:
    name: str
    source: str  # the TOML text, recorded in reports
    path: str
    seed: int
    pyramid: Pyramid
    env_factory: str
    env_kwargs: dict
    training: dict
    agents: dict[str, dict]
    methods: list[Method]
    evaluation: dict
    report: dict
    executor: dict
    raw: dict

    # --- nodes ---------------------------------------------------------------------------------
    def training_for(self, method: Method, layer: int) -> dict:
        t = {**TRAINING_DEFAULTS, **self.training, **method.training,
             **method.layers.get(layer, {})}
        unknown = set(t) - set(TRAINING_DEFAULTS)
        if unknown:
            raise ExperimentError(f"{self.path}: unknown training settings {sorted(unknown)}")
        where = f"{self.path}: training setting of method {method.name!r}, layer {layer}"
        t = check_training(t, where)
        return {k: v for k, v in t.items()
                if not (k in NEUTRAL_TRAINING and v == NEUTRAL_TRAINING[k])}

    def agent_for(self, method: Method) -> dict:
        table = {**self.agents.get(method.agent, {}), **method.agent_overrides}
        cfg = agent_config(method.agent, table, self.pyramid.num_tasks())
        return {"kind": method.agent, "config": config_dict(cfg)}

    def node_spec(self, method: Method, layer: int, configurations, parents: list[str]) -> dict:
        envconfs = [self.pyramid.env_configuration(c) for c in configurations]
        return {
            "format": SPEC_FORMAT,
            "configurations": envconfs,
            "parents": list(parents),
            "agent": self.agent_for(method),
            "training": self.training_for(method, layer),
            "env": {"factory": self.env_factory, "kwargs": self.env_kwargs},
            # the seed follows the configuration set, so adding a vasculature elsewhere in the
            # pyramid leaves this node's seed (and hash) unchanged
            "seed": seed_from(self.seed, method.agent, envconfs),
        }

    def plan(self) -> list[PlannedNode]:
        """Every node of every method, parents before children."""
        out: list[PlannedNode] = []
        for m in self.methods:
            if m.kind == "direct":
                configs = self.pyramid.base_configurations()
                spec = self.node_spec(m, 0, configs, [])
                out.append(PlannedNode(m.name, 0, 0, "all configurations", node_hash(spec), spec,
                                       final=True))
                continue
            layers = self.pyramid.layers()
            hashes: list[list[str]] = []
            for li, layer in enumerate(layers):
                row = []
                for node in layer:
                    parents = [hashes[li - 1][p] for p in node.parents] if li else []
                    spec = self.node_spec(m, li, node.configurations, parents)
                    h = node_hash(spec)
                    row.append(h)
                    out.append(PlannedNode(m.name, li, node.index, node.label, h, spec,
                                           final=li == len(layers) - 1))
                hashes.append(row)
        return out

    @property
    def has_placeholders(self) -> bool:
        """True while a dimension's dataset is not built (placeholder values "<...>")."""
        values = [v for d in self.pyramid.dimensions for v in d.values]
        values += [v for vs in self.evaluation.get("values", {}).values() for v in vs]
        return any(v.startswith("<") for v in values)

    def test_pyramid(self) -> Pyramid:
        """The pyramid's dimensions with the evaluation's values (e.g. unseen vasculatures)."""
        return self.pyramid.replace_values(self.evaluation.get("values", {}))


def check_training(t: dict, where: str) -> dict:
    """Training settings with their types checked (a bad one raises naming `where` and the
    key); integer settings come back as int."""

    def fail(key: str, what: str):
        raise ExperimentError(f"{where} {key!r} = {t[key]!r}: {what}")

    def integer(key: str, least: int) -> int:
        v = t[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or v != int(v):
            fail(key, "must be an integer")
        if v < least:
            fail(key, f"must be >= {least}")
        return int(v)

    def number(key: str) -> float:
        v = t[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            fail(key, "must be a number")
        return v

    out = dict(t)
    for key, least in (("steps", 1), ("eval_interval", 1), ("eval_episodes", 1),
                       ("episode_length", 1), ("num_envs", 1), ("eval_num_envs", 1),
                       ("checkpoint_interval", 0)):
        out[key] = integer(key, least)
    if out["pretrain_updates"] is not None:
        integer("pretrain_updates", 0)  # kept as written: it is part of the hash
    number("stop_success_rate")
    if out["utd"] is not None and number("utd") <= 0:
        fail("utd", "must be > 0 (or left out: the agent config's utd)")
    if not isinstance(out["keep_whole_fusion"], bool):
        fail("keep_whole_fusion", "must be true or false")
    return out


@dataclass
class PlannedNode:
    method: str
    layer: int
    index: int
    label: str
    hash: str
    spec: dict
    final: bool = False

    @property
    def parents(self) -> list[str]:
        return self.spec["parents"]

    @property
    def steps(self) -> int:
        return int(self.spec["training"]["steps"])


# --- loading ------------------------------------------------------------------------------------
def shipped_configs() -> list[str]:
    folder = resources.files("endonav.pef") / "configs"
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def config_path(name_or_path: str) -> Path:
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.is_file():  # a folder called "demo" is not a config
        if not p.is_file():
            raise ExperimentError(f"{p}: no such config file")
        return p
    shipped = resources.files("endonav.pef") / "configs" / f"{name_or_path}.toml"
    if not shipped.is_file():
        raise ExperimentError(f"{name_or_path!r} is neither a file nor a shipped config "
                              f"({', '.join(shipped_configs())})")
    return Path(str(shipped))


def load_experiment(name_or_path: str, overrides: dict | None = None) -> Experiment:
    path = config_path(name_or_path)
    text = path.read_text()
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ExperimentError(f"{path}: not valid TOML ({err})") from None
    if overrides:
        raw = _merge(raw, overrides)
    return experiment_from_dict(raw, source=text, path=str(path))


def _merge(a: dict, b: dict) -> dict:
    out = copy.deepcopy(a)
    for k, v in b.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def experiment_from_dict(raw: dict, source: str = "", path: str = "<dict>") -> Experiment:
    def need(table: dict, key: str, where: str):
        if key not in table:
            raise ExperimentError(f"{path}: [{where}] needs {key!r}")
        return table[key]

    exp = need(raw, "experiment", "top level")
    pyr = need(raw, "pyramid", "top level")
    dims = []
    for i, d in enumerate(need(pyr, "dimensions", "pyramid")):
        name = need(d, "name", f"pyramid.dimensions[{i}]")
        dims.append(Dimension(name, tuple(_values(d, name, path))))
    pyramid = Pyramid(tuple(dims), pyr.get("task_dimension"))
    env = need(raw, "env", "top level")
    methods = []
    for name, m in need(raw, "methods", "top level").items():
        kind, agent = m.get("kind", "pyramid"), m.get("agent", "tdmpc2")
        if kind not in METHOD_KINDS:
            raise ExperimentError(f"{path}: [methods.{name}] kind {kind!r} not in {METHOD_KINDS}")
        if agent not in AGENT_KINDS:
            raise ExperimentError(f"{path}: [methods.{name}] agent {agent!r} not in {AGENT_KINDS}")
        layers = {int(k): dict(v) for k, v in m.get("layers", {}).items()}
        methods.append(Method(name, kind, agent, dict(m.get("agent_overrides", {})),
                              dict(m.get("training", {})), layers, m.get("label", name)))
    if not methods:
        raise ExperimentError(f"{path}: [methods] declares no method")
    evaluation = {"episodes": 50, "split": "test", "num_envs": 1, **raw.get("evaluation", {})}
    evaluation["values"] = {k: (_values(v, k, path) if isinstance(v, dict) else list(v))
                            for k, v in evaluation.get("values", {}).items()}
    e = Experiment(
        name=need(exp, "name", "experiment"), source=source, path=path,
        seed=int(exp.get("seed", 0)), pyramid=pyramid, env_factory=need(env, "factory", "env"),
        env_kwargs=dict(env.get("kwargs", {})), training=dict(raw.get("training", {})),
        agents={k: dict(v) for k, v in raw.get("agents", {}).items()}, methods=methods,
        evaluation=evaluation,
        report=dict(raw.get("report", {})), executor=dict(raw.get("executor", {})), raw=raw)
    for m in methods:  # fail early on unknown settings
        e.agent_for(m)
        e.training_for(m, 0)
    return e


def _values(d: dict, name: str, path: str) -> list[str]:
    """A dimension's values: a list, or `from_dataset = {root, split, part}` read from an
    endonav.vessel_builder dataset manifest (then `count` says how many to expect)."""
    if "values" in d:
        return [str(v) for v in d["values"]]
    src = d.get("from_dataset")
    if src is None:
        raise ExperimentError(f"{path}: dimension {name!r} needs `values` or `from_dataset`")
    from endonav.vessel_builder.dataset import Dataset, DatasetError

    try:
        ids = Dataset.open(src["root"]).split(src["split"], src.get("part", "train"))
    except (DatasetError, OSError) as err:
        if "count" in d:  # placeholders, so that a dry run works before the dataset is built
            return [f"<{src.get('part', 'train')}_{i:03d}>" for i in range(int(d["count"]))]
        raise ExperimentError(f"{path}: dimension {name!r}: {err}") from None
    if "count" in d and len(ids) != int(d["count"]):
        raise ExperimentError(f"{path}: dimension {name!r}: dataset split has {len(ids)} "
                              f"patients, config expects {d['count']}")
    return ids
