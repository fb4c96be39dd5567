"""Report tables: the best value of each row is bold, in Markdown and LaTeX; the Mean row and
the "all tasks" t-test pool every episode of every task; a report names its environment,
episodes and training runs."""

import json

from endonav.pef.evaluation import Episode, metrics
from endonav.pef.report import best_columns, latex_table, markdown_table, metric_table


def fake_eval(label, successes, times):
    eps = [Episode(0, 0, s, 10, t, 10.0, 0.0 if s else 5.0) for s, t in zip(successes, times,
                                                                            strict=True)]
    return {"label": label, "metrics": {"A1": metrics(eps).to_json()}, "episodes": {"A1": eps}}


def test_best_is_highest_for_sr_lowest_for_pt_and_ties_are_all_bold():
    assert best_columns([40.0, 80.0, 60.0], "max") == {1}
    assert best_columns([40.0, 80.0, 60.0], "min") == {0}
    assert best_columns([80.0, None, 80.0], "max") == {0, 2}
    assert best_columns([None, None], "max") == set()


def test_extra_success_measures_become_sr_rows():
    # e.g. the A2L lower / upper branch measures of the in vitro protocol
    a = Episode(0, 0, False, 10, 1.0, 10.0, 5.0, {"lower_branch": True})
    b = Episode(0, 0, False, 10, 1.0, 10.0, 5.0, {"lower_branch": False})
    evals = {"pef": {"label": "PEF", "metrics": {"A2L": metrics([a, a]).to_json()}},
             "sac": {"label": "SAC", "metrics": {"A2L": metrics([a, b]).to_json()}}}
    header, rows, bold = metric_table(evals, ["A2L"], "sr", "max")
    md = markdown_table(header, rows, bold)
    assert "| A2L (lower branch) | **100.0** | 50.0 |" in md


def test_markdown_and_latex_tables_bold_the_best_method_per_task():
    evals = {"pef": fake_eval("PEF", [True, True, False, True], [10, 12, 60, 14]),
             "sac": fake_eval("SAC", [True, False, False, False], [8, 60, 60, 60])}
    header, rows, bold = metric_table(evals, ["A1"], "sr", "max")
    md = markdown_table(header, rows, bold)
    assert "| A1 | **75.0 ± 50.0** | 25.0 ± 50.0 |" in md
    header, rows, bold = metric_table(evals, ["A1"], "pt", "min")
    md = markdown_table(header, rows, bold)
    assert "| A1 | 12.0 ± 2.0 | **8.0 ± 0.0** |" in md  # SAC's one success was faster
    tex = latex_table(header, rows, bold, "PT")
    assert r"A1 & 12.0 $\pm$ 2.0 & \textbf{8.0 $\pm$ 0.0} \\" in tex


def test_source_digest_names_the_code_not_the_checkout(tmp_path):
    """provenance.source_digest: the same files give the same digest wherever they lie; one
    changed byte or a renamed file gives another; code_version carries it."""
    from endonav.pef.provenance import code_version, source_digest

    a, b = tmp_path / "a", tmp_path / "b"
    for root in (a, b):
        (root / "pkg").mkdir(parents=True)
        (root / "pkg" / "m.py").write_text("x = 1\n")
        (root / "notes.txt").write_text("not python: ignored\n")
    assert source_digest([a]) == source_digest([b])
    assert len(source_digest([a])) == 12
    (b / "notes.txt").write_text("changed, still ignored\n")
    assert source_digest([a]) == source_digest([b])
    (b / "pkg" / "m.py").write_text("x = 2\n")
    assert source_digest([a]) != source_digest([b])
    (b / "pkg" / "m.py").write_text("x = 1\n")
    (b / "pkg" / "m.py").rename(b / "pkg" / "n.py")
    assert source_digest([a]) != source_digest([b])
    assert "(sources " in code_version()


def _two_task_evals():
    def ev(label, a1, a2l):
        eps = {"A1": [Episode(0, 0, s, 10, t, 10.0, 0.0 if s else d) for s, t, d in a1],
               "A2L": [Episode(1, 1, s, 10, t, 10.0, 0.0 if s else d) for s, t, d in a2l]}
        return {"label": label, "episodes": eps, "device": "cpu", "node": "n",
                "code_version": "c", "metrics": {k: metrics(v).to_json() for k, v in eps.items()}}

    return {"pef": ev("PEF", [(True, 10, 0), (True, 14, 0), (False, 60, 4.0), (True, 12, 0)],
                      [(True, 20, 0), (False, 60, 2.0), (False, 60, 6.0), (True, 30, 0)]),
            "sac": ev("SAC", [(False, 60, 5.0), (True, 8, 0), (False, 60, 7.0), (False, 60, 9.0)],
                      [(False, 60, 8.0), (False, 60, 8.0), (False, 60, 5.0), (True, 40, 0)])}


def test_the_mean_row_pools_every_episode_of_every_task():
    import numpy as np

    evals = _two_task_evals()
    _, rows, _ = metric_table(evals, ["A1", "A2L"], "sr", "max")
    sr = np.array([100, 100, 0, 100, 100, 0, 0, 100], float)  # PEF's 8 episodes
    assert rows[-1][0] == "Mean"
    assert rows[-1][1] == f"{sr.mean():.1f} ± {sr.std(ddof=1):.1f}" == "62.5 ± 51.8"
    _, rows, _ = metric_table(evals, ["A1", "A2L"], "pr", "max")
    pr = np.array([60.0, 80.0, 40.0])  # PR of PEF's three failures: 100 (10 - d) / 10
    assert rows[-1][1] == f"{pr.mean():.1f} ± {pr.std(ddof=1):.1f}"


def test_the_all_tasks_t_test_pools_the_episodes_of_every_task():
    from scipy import stats

    from endonav.pef.report import t_test_rows

    evals = _two_task_evals()
    _, rows = t_test_rows(evals, ["A1", "A2L"], [["pef", "sac"]])
    assert [r[1] for r in rows] == ["A1", "A2L", "all tasks"]
    a = [100, 100, 0, 100, 100, 0, 0, 100]
    b = [0, 100, 0, 0, 0, 0, 0, 100]
    p = stats.ttest_ind(a, b, equal_var=True).pvalue
    assert rows[-1][2] == f"{p:.3g}"  # p = 0.149: not significant, no star


def test_a_report_names_its_environment_episodes_and_seeds(tmp_path, tiny_config):
    from endonav.pef.experiment import experiment_from_dict
    from endonav.pef.report import build_report, environment_description

    exp = experiment_from_dict(tiny_config, path="tiny")
    paths = build_report(exp, tmp_path, _two_task_evals())
    md = paths["markdown"].read_text()
    assert "Produced by the stand-in environment" in md and "not the navigation simulator" in md
    assert "4 evaluation episodes per task and method" in md
    assert "1 training run (seed) per method, experiment seed 3" in md
    assert "**One training run per method:** these p-values" in md
    assert "0/100 outcomes" in md
    prov = json.loads(paths["provenance"].read_text())
    assert prov["training_runs"] == {"pef": 1, "sac": 1}
    assert prov["episodes"]["sac"] == {"A1": 4, "A2L": 4}
    assert environment_description("endonav.devicesim.env:make_env",
                                   {"dataset": "out/ds40", "devices": "wire+catheter"}) == (
        "the devicesim navigation simulator (`endonav.devicesim.env:make_env`; dataset "
        "`out/ds40`, devices `wire+catheter`)")
