"""Report tables: the best value of each row is bold, in Markdown and LaTeX."""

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
