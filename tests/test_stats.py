"""Intervals for few seeds (``experiments.reports.stats``, on rliable) against what they must be."""

import math

import numpy as np
import pytest
import scipy.stats

from experiments.reports import stats, tables
from tests.conftest import fixture_run


def test_the_seed_interval_of_two_seeds_is_their_range():
    # Resampling 2 seeds gives means 2, 4, 6 with chances 1/4, 1/2, 1/4: the 95 % percentile
    # interval is [2, 6] around the mean 4.
    assert stats.seed_interval([2.0, 6.0]) == {"mean": 4.0, "low": 2.0, "high": 6.0}
    assert stats.seed_interval([5.0]) is None  # one seed: no interval


@pytest.mark.slow
def test_across_tasks_matches_the_formulas_and_repeats_itself():
    rng = np.random.default_rng(3)
    scores = {"vrbfn": rng.normal(1.0, 0.3, (5, 3)), "cnn": rng.normal(0.2, 0.3, (3, 3))}
    state = np.random.get_state()  # noqa: NPY002 - the global one rliable draws from
    a = stats.across_tasks(scores, "vrbfn")
    assert stats.across_tasks(scores, "vrbfn") == a  # the bootstrap seed is fixed
    after = np.random.get_state()  # noqa: NPY002
    assert all(np.array_equal(x, y) for x, y in zip(state[1:2], after[1:2], strict=True))
    for m, x in scores.items():
        assert a[m]["iqm"]["value"] == pytest.approx(scipy.stats.trim_mean(x, 0.25, axis=None))
        assert a[m]["mean"]["value"] == pytest.approx(x.mean())
        assert a[m]["iqm"]["low"] <= a[m]["iqm"]["value"] <= a[m]["iqm"]["high"]
    # P(VRBFN > cnn): Mann-Whitney's U / (n x m), per task, averaged.
    want = np.mean(
        [
            scipy.stats.mannwhitneyu(scores["vrbfn"][:, t], scores["cnn"][:, t]).statistic / 15
            for t in range(3)
        ]
    )
    assert a["cnn"]["p_reference_better"]["value"] == pytest.approx(want)
    assert "p_reference_better" not in a["vrbfn"]
    # Each method draws from its own seed: another method beside it, or a different order,
    # leaves its intervals as they were.
    more = {"auto": rng.normal(0.5, 0.3, (3, 3)), **scores}
    assert {m: stats.across_tasks(more, "vrbfn")[m] for m in scores} == a


@pytest.mark.slow
def test_table1_across_normalises_by_the_papers_numbers(tmp_path):
    root = tmp_path / "results"
    paper = tables.PAPER
    for seed, frac in ((0, 1.0), (1, 0.5)):  # the paper's VRBFN, then halfway from random
        for env in tables.ENVS_T1:
            r, v = paper[env]["random"][0], paper[env]["vrbfn"][0]
            fixture_run(root, env, "vrbfn", seed, [r + frac * (v - r)])
            fixture_run(root, env, "random", seed, [r])
    fixture_run(root, "hgs", "cnn", 0, [500.0])  # on one task only: left out, and said so
    t = tables.table1_across(tables.find_runs([root]))
    assert t.rows == ("vrbfn", "random")
    v = t.cells["vrbfn"]
    assert v["mean"]["value"] == pytest.approx(0.75) and v["seeds"] == 2
    assert math.isclose(t.cells["random"]["mean"]["value"], 0.0, abs_tol=1e-12)
    assert t.cells["random"]["p_reference_better"]["value"] == 1.0
    # The mean: each task resamples its 2 seeds alone (stratified), so the mean is 0.5 + K / 12
    # with K ~ Binomial(6, 1/2): its 2.5 % and 97.5 % quantiles are K = 1 and K = 5.
    assert "| VRBFN | 0.75 [0.50, 1.00] | 0.75 [0.58, 0.92] | - | 2 on each task |" in t.markdown()
    assert "CNN (seeds per task: dtc 0, hgs 1, mwh 0" in t.markdown()
