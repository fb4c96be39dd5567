"""Metrics and statistics of the paper's evaluation protocol."""

import math

import numpy as np
from scipy import stats

from endonav.pef.evaluation import Episode, metrics, run_episodes, t_test
from endonav.pef.stand_in import make_env


def ep(success, time_s=1.0, d0=10.0, dT=0.0, task=0):
    return Episode(0, task, success, int(time_s * 7.5), time_s, d0, dT)


def test_student_t_test_matches_scipy_and_the_textbook_formula():
    a = [12.0, 15.0, 11.0, 14.0, 13.0]
    b = [16.0, 18.0, 15.0, 17.0, 19.0, 16.0]
    res = t_test(a, b)
    ref = stats.ttest_ind(a, b, equal_var=True)
    assert math.isclose(res["p"], float(ref.pvalue), rel_tol=1e-12)
    # pooled-variance Student t by hand
    na, nb = len(a), len(b)
    sp2 = ((na - 1) * np.var(a, ddof=1) + (nb - 1) * np.var(b, ddof=1)) / (na + nb - 2)
    t = (np.mean(a) - np.mean(b)) / math.sqrt(sp2 * (1 / na + 1 / nb))
    assert math.isclose(res["t"], t, rel_tol=1e-12)
    p = 2 * stats.t.sf(abs(t), na + nb - 2)  # two-sided
    assert math.isclose(res["p"], p, rel_tol=1e-9)
    assert res["significant"] is True


def test_t_test_of_too_few_values_is_nan_not_an_error():
    assert math.isnan(t_test([1.0], [2.0, 3.0])["p"])


def test_path_ratio_is_100_times_the_fraction_of_the_distance_covered():
    assert ep(False, d0=40.0, dT=10.0).path_ratio == 75.0
    assert ep(False, d0=40.0, dT=50.0).path_ratio == -25.0


def test_sr_pt_pr_use_the_right_episodes():
    eps = [ep(True, 10.0), ep(True, 20.0), ep(False, 60.0, 10.0, 5.0),
           ep(False, 60.0, 10.0, 8.0)]
    m = metrics(eps)
    assert m.sr == 50.0
    assert m.pt == 15.0 and math.isclose(m.pt_std, np.std([10, 20], ddof=1))  # successes only
    assert m.pr == 35.0  # failures only: (50 + 20) / 2


def test_an_evaluation_runs_exactly_the_episodes_asked_for_spread_over_configurations():
    class Random:  # the agents' acting interface, acting at random
        def new_acting_state(self, n):
            return None

        def act(self, obs, first, state, task=None, eval_mode=False):
            return np.random.default_rng(0).uniform(-1, 1, (len(obs), 2))

    confs = [{"vasculature": v, "task": "A1", "task_id": 0} for v in ("v0", "v1", "v2")]
    env = make_env(confs, "test", 0, 4, eval_steps=7)
    eps = run_episodes(Random(), env, 10, seed=1)
    assert len(eps) == 10
    assert sorted({e.config_index for e in eps}) == [0, 1, 2]
    assert all(e.steps <= 7 for e in eps)
    assert all(e.initial_distance > 0 for e in eps)
