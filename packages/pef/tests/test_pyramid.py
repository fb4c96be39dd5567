"""The pyramid's shape follows from its declaration (paper, "PEF: Implementation")."""

import pytest

from endonav.pef.pyramid import Dimension, Pyramid, PyramidError

TASKS = ["A1", "A2L", "A2R", "A3L", "A3R"]


def paper_pyramid(n_vasculatures: int) -> Pyramid:
    vas = [f"patient_{i:03d}" for i in range(n_vasculatures)]
    return Pyramid.declare([("vasculature", vas), ("task", TASKS)], task_dimension="task")


def test_train10_has_layer_sizes_50_5_1_and_56_nodes():
    p = paper_pyramid(10)
    assert p.layer_sizes() == (50, 5, 1)
    assert p.num_nodes() == 56


def test_train30_has_layer_sizes_150_5_1_and_156_nodes():
    p = paper_pyramid(30)
    assert p.layer_sizes() == (150, 5, 1)
    assert p.num_nodes() == 156


def test_layer_one_holds_one_task_specialist_per_subtask_over_all_vasculatures():
    # eq. MT_B1: B_j^(1) fuses B_{i,j}^(0) over the N_env environments of subtask j
    p = paper_pyramid(10)
    base, layer1, layer2 = p.layers()
    assert [n.label for n in layer1] == [f"vasculature=*, task={t}" for t in TASKS]
    for node in layer1:
        tasks = {c[1] for c in node.configurations}
        vas = {c[0] for c in node.configurations}
        assert len(tasks) == 1 and len(vas) == 10
        assert len(node.parents) == 10
        assert {base[i].configurations[0] for i in node.parents} == set(node.configurations)
    # eq. MT_B2: the generalist fuses the five specialists and covers all 50 configurations
    (top,) = layer2
    assert top.parents == (0, 1, 2, 3, 4)
    assert sorted(top.configurations) == sorted(p.base_configurations())


def test_each_base_configuration_is_in_exactly_one_node_per_layer():
    p = Pyramid.declare([("a", ["1", "2", "3"]), ("b", ["x", "y"]), ("c", ["u", "v"])])
    assert p.layer_sizes() == (12, 4, 2, 1)  # any D: one fusion layer per dimension
    for layer in p.layers():
        seen = [c for n in layer for c in n.configurations]
        assert sorted(seen) == sorted(p.base_configurations())


def test_task_ids_are_global_indices_of_the_task_dimension():
    p = paper_pyramid(3)
    assert p.num_tasks() == 5
    assert p.task_id(("patient_002", "A3L")) == 3
    assert p.env_configuration(("patient_001", "A2R")) == {
        "vasculature": "patient_001", "task": "A2R", "task_id": 2}
    # a pyramid without a task dimension is single-task
    assert Pyramid.declare([("v", ["a", "b"])]).task_id(("b",)) == 0


def test_bad_declarations_are_named():
    with pytest.raises(PyramidError, match="repeats values"):
        Dimension("vasculature", ("p1", "p1"))
    with pytest.raises(PyramidError, match="no values"):
        Dimension("task", ())
    with pytest.raises(PyramidError, match="not one of"):
        Pyramid.declare([("v", ["a"])], task_dimension="task")
    with pytest.raises(PyramidError, match="reserved"):
        Dimension("task_id", ("0",))
