"""The fusion pyramid, declared as dimensions of variation (paper section "Progressive
Experience Fusion", eqs. pef_base_training, pef_layer_inputs, pef_layer_training).

A pyramid is an ordered list of D dimensions, each with its values. The base layer (l = 0) has
one node per configuration, the product of all dimensions' values. Layer l (1 <= l <= D) fuses
along dimension l: the nodes of layer l - 1 that agree on dimensions l + 1 .. D form one group
S_k^(l); the new node trains on the union of their configuration sets, starting from the multiset
union of their post-training buffers. Layer l therefore has prod_{d > l} |values_d| nodes, and
layer D has one, the generalist.

Paper implementation (D = 2, vasculature then subtask): Train10 gives layer sizes
(10 x 5, 5, 1) = (50, 5, 1), 56 nodes: first one task specialist per subtask fusing that subtask's
ten vasculatures (eq. MT_B1), then one generalist fusing the five specialists (eq. MT_B2).
Train30 gives (150, 5, 1), 156 nodes."""

from __future__ import annotations

import itertools
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass


class PyramidError(ValueError):
    """A pyramid declaration is malformed."""


@dataclass(frozen=True)
class Dimension:
    """One factor of variation, e.g. Dimension("vasculature", ("patient_000", ...))."""

    name: str
    values: tuple[str, ...]

    def __post_init__(self) -> None:
        if not self.name or not isinstance(self.name, str):
            raise PyramidError(f"dimension name must be a non-empty string, got {self.name!r}")
        if self.name == "task_id":
            raise PyramidError("'task_id' is reserved (it is added to each configuration)")
        values = tuple(str(v) for v in self.values)
        if not values:
            raise PyramidError(f"dimension {self.name!r} has no values")
        dup = sorted({v for v in values if values.count(v) > 1})
        if dup:
            raise PyramidError(f"dimension {self.name!r} repeats values {dup}")
        object.__setattr__(self, "values", values)


# A configuration: one value per dimension, in the pyramid's dimension order.
Configuration = tuple[str, ...]


@dataclass(frozen=True)
class PyramidNode:
    """One agent-buffer node: layer l, its index in the layer, its configuration set C and the
    indices (in layer l - 1) of the nodes it fuses."""

    layer: int
    index: int
    configurations: tuple[Configuration, ...]
    parents: tuple[int, ...]
    label: str  # e.g. "vasculature=*, task=A2L"


@dataclass(frozen=True)
class Pyramid:
    dimensions: tuple[Dimension, ...]
    task_dimension: str | None = None  # whose values index the multi-task embedding

    def __post_init__(self) -> None:
        dims = tuple(self.dimensions)
        if not dims:
            raise PyramidError("a pyramid needs at least one dimension of variation")
        names = [d.name for d in dims]
        if len(set(names)) != len(names):
            raise PyramidError(f"dimension names repeat: {names}")
        if self.task_dimension is not None and self.task_dimension not in names:
            raise PyramidError(f"task_dimension {self.task_dimension!r} is not one of {names}")
        object.__setattr__(self, "dimensions", dims)

    @classmethod
    def declare(cls, dimensions: Iterable[tuple[str, Sequence[str]] | Dimension],
                task_dimension: str | None = None) -> Pyramid:
        dims = tuple(d if isinstance(d, Dimension) else Dimension(d[0], tuple(d[1]))
                     for d in dimensions)
        return cls(dims, task_dimension)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(d.name for d in self.dimensions)

    @property
    def depth(self) -> int:
        """Number of fusion layers L = D; the pyramid has L + 1 layers in all."""
        return len(self.dimensions)

    def base_configurations(self) -> list[Configuration]:
        """The product of all dimensions' values (the last dimension varies fastest)."""
        return list(itertools.product(*(d.values for d in self.dimensions)))

    def num_tasks(self) -> int:
        if self.task_dimension is None:
            return 1
        return len(self.dimensions[self.names.index(self.task_dimension)].values)

    def task_id(self, config: Configuration) -> int:
        """Index of the configuration's task-dimension value (0 without a task dimension).
        Ids are global to the pyramid so that fused buffers agree on them."""
        if self.task_dimension is None:
            return 0
        i = self.names.index(self.task_dimension)
        return self.dimensions[i].values.index(config[i])

    def as_dict(self, config: Configuration) -> dict[str, str]:
        return dict(zip(self.names, config, strict=True))

    def env_configuration(self, config: Configuration) -> dict:
        """What an environment factory receives for one configuration: the dimension values
        plus the global task id of its multi-task embedding."""
        return {**self.as_dict(config), "task_id": self.task_id(config)}

    def layers(self) -> list[list[PyramidNode]]:
        """All L + 1 layers, base first. Layer l fuses along dimension l (1-based)."""
        D = self.depth
        base = self.base_configurations()
        layers: list[list[PyramidNode]] = [[
            PyramidNode(0, i, (c,), (), _label(self.names, c, fused=0))
            for i, c in enumerate(base)]]
        for layer in range(1, D + 1):
            groups: dict[Configuration, list[int]] = {}
            for node in layers[-1]:
                key = node.configurations[0][layer:]  # values of dimensions l+1..D
                groups.setdefault(key, []).append(node.index)
            nodes = []
            for k, members in enumerate(groups.values()):
                configs = tuple(c for m in members for c in layers[-1][m].configurations)
                nodes.append(PyramidNode(layer, k, configs, tuple(members),
                                         _label(self.names, configs[0], fused=layer)))
            layers.append(nodes)
        return layers

    def layer_sizes(self) -> tuple[int, ...]:
        return tuple(len(layer) for layer in self.layers())

    def num_nodes(self) -> int:
        return sum(self.layer_sizes())

    def replace_values(self, values: Mapping[str, Sequence[str]]) -> Pyramid:
        """The same pyramid with some dimensions' values replaced (e.g. the test vasculatures)."""
        unknown = set(values) - set(self.names)
        if unknown:
            raise PyramidError(f"unknown dimensions {sorted(unknown)}; have {list(self.names)}")
        dims = tuple(Dimension(d.name, tuple(values.get(d.name, d.values)))
                     for d in self.dimensions)
        return Pyramid(dims, self.task_dimension)


def _label(names: Sequence[str], config: Configuration, fused: int) -> str:
    return ", ".join(f"{n}={'*' if i < fused else v}" for i, (n, v) in enumerate(zip(
        names, config, strict=True)))
