"""Intervals for few seeds (``experiments.reports.stats``, on rliable) against what they must be."""

import json
import math

import numpy as np
import pytest
import scipy.stats

from experiments.reports import figures, stats, tables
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


def _outcome(root, env, method, seed, value):
    path = fixture_run(root, env, method, seed, [value])
    ev = json.loads((path / "eval.json").read_text())
    ev["outcome"] = ev["native_return"]  # reach's column is the +-1 outcome
    (path / "eval.json").write_text(json.dumps(ev))


def test_table2_across_normalises_between_our_random_cell_and_the_papers_vrbfn(tmp_path):
    root = tmp_path / "results"
    ours = {"loc": -0.4, "reach": -1.0}  # the paper has no random row for its PyBullet tasks
    for seed, frac in ((0, 1.0), (1, 0.5)):
        for env in tables.ENVS_T2:
            v = tables.PAPER[env]["vrbfn"][0]
            _outcome(root, env, "vrbfn", seed, ours[env] + frac * (v - ours[env]))
            _outcome(root, env, "random", seed, ours[env])
    t = tables.table2_across(tables.find_runs([root]))
    assert t.rows == ("vrbfn", "random")
    assert t.cells["vrbfn"]["mean"]["value"] == pytest.approx(0.75)
    assert t.cells["random"]["mean"]["value"] == pytest.approx(0.0, abs=1e-12)
    assert "0 is our random-action cell's seeds' mean" in t.markdown()
    # Without a random-action cell on a task there is nothing to normalise by: no row.
    assert tables.table2_across(tables.find_runs([root / "loc"])).rows == ()


def test_a_cell_resting_on_a_record_filled_in_afterwards_is_marked(tmp_path):
    root = tmp_path / "results"
    for seed in (0, 1):
        path = fixture_run(root, "hgs", "vrbfn", seed, [500.0 + seed])
    ev = json.loads((path / "eval.json").read_text())
    ev["record"] = {"filled_in_afterwards": ["wall_s"]}  # seed 1's, as backfill_records writes
    (path / "eval.json").write_text(json.dumps(ev))
    fixture_run(root, "dtc", "vrbfn", 0, [10.0])
    t = tables.table1(tables.find_runs([root]), steps=None)
    assert t.text["vrbfn"]["hgs"].endswith(tables.BACKFILLED)
    assert t.cells["vrbfn"]["hgs"]["backfilled"] == 1
    assert not t.text["vrbfn"]["dtc"].endswith(tables.BACKFILLED)
    assert any(n.startswith(f"{tables.BACKFILLED}: 1 of the runs") for n in t.notes)


def test_every_row_has_its_own_look_and_variants_a_panel_of_their_own():
    rows = [*tables.METHODS, "vrbfn_learned", "vrbfn-prune0.01", "vrbfn-regenerate0.01"]
    rows += ["vrbfn-trainable_ppo", "cnn-frozen_ppo", "vrbfn-new", "cnn_rdm-new"]
    taken = {}
    looks = [tuple(figures.style(r, taken).values()) for r in rows]
    assert len(set(looks)) == len(looks)  # no two rows drawn alike, named or not
    assert figures.style("vrbfn-new", taken) == figures.style("vrbfn-new", taken)
    (paper, a), (ours, b) = figures.panels(rows)
    assert "vrbfn" in a and "cnn-frozen_ppo" in a and "vrbfn-new" not in a
    assert b[0] == "vrbfn" and set(b[1:]) == {r for r in rows if figures.variant_of_vrbfn(r)}
    assert figures.panels(["cnn", "vrbfn"]) == [("the paper's methods", ["cnn", "vrbfn"])]


def _resize_study(path, clean, moved, image=0.01, feature=0.002):
    ev = lambda m: {"native_return": {"mean": m, "std": 1.0}, "episodes": 10}  # noqa: E731
    body = {"evals": {"160x120": ev(clean), "320x240": ev(moved)}}
    body |= {"image_mse": image, "feature_mse": feature, "record": {}}
    (path / "study_resize.json").write_text(json.dumps(body))


def test_table3_robustness_is_the_margin_kept_over_random_and_the_mse_ratio(tmp_path):
    root = tmp_path / "results"
    zero = {e: tables.PAPER[e]["random"][0] for e in tables.ENVS_T1}
    # hgs keeps half its margin, dtc all of it; on mwh the clean score sits below random: n/a.
    for env, clean, moved in (("hgs", 700.0, 504.0), ("dtc", 10.0, 10.0), ("mwh", -0.5, 0.3)):
        path = fixture_run(root, env, "cnn", 0, [clean])
        _resize_study(path, clean, moved)
    t = tables.table3_robustness(tables.find_runs([root]), steps=None)
    kept = t.cells["cnn"]["margin kept at 320x240"]
    want = sorted([(504.0 - zero["hgs"]) / (700.0 - zero["hgs"]), 1.0])
    assert sorted(kept["values"]) == pytest.approx(want) and kept["n_a"] == 1
    assert t.cells["cnn"]["feature MSE / image MSE"]["values"] == pytest.approx([0.2] * 3)
    assert "(2 studies; 1 n/a)" in t.text["cnn"]["margin kept at 320x240"]
    assert t.paper["cnn"]["margin kept at 320x240"] == tables.paper_robustness("cnn")[0]


def test_the_papers_robustness_is_its_table3_against_its_table1_over_random():
    # CNN, from the paper's Tables 1 and 3 (random agent 0.14, 308, -0.07): dtc (1.01 - 0.14) /
    # (10.5 - 0.14), hgs (348 - 308) / (351 - 308); on mwh its clean margin is 0, so no share.
    kept, ratio = tables.paper_robustness("cnn")
    assert kept[0] == pytest.approx(((1.01 - 0.14) / (10.5 - 0.14) + 40 / 43) / 2)
    assert ratio is None  # the paper gives CNN no feature MSE
    assert tables.paper_robustness("vrbfn")[1][0] == pytest.approx(0.003 / 0.01)
    assert tables.paper_robustness("vrbfn_learned") == (None, None)  # not in the paper


def test_half_margin_level_is_the_first_level_below_half_the_clean_margin():
    curve = lambda *m: [  # noqa: E731
        {"level": lv, "eval": {"native_return": {"mean": x}}}
        for lv, x in zip((0.0, 0.02, 0.05, 0.1), m, strict=True)
    ]
    assert tables.half_margin_level(curve(10, 8, 5.9, 1), zero=2.0) == 0.05  # 3.9 < 4
    assert tables.half_margin_level(curve(10, 9, 8, 7), zero=2.0) is None  # holds
    assert tables.half_margin_level(curve(1, 1, 1, 1), zero=2.0) == "n/a"


def test_noise_summary_reads_reach_on_the_outcome_scale_of_its_random_floor(tmp_path):
    """reach's floor is the random cell's outcome (-1): the margin is the outcome's, not the
    native return's (about -2.7 here, which against -1 would read as "not above random")."""
    root = tmp_path / "results"
    for seed in range(2):
        rnd = fixture_run(root, "reach", "random", seed, [-4.0, -4.0])
        ev = json.loads((rnd / "eval.json").read_text())
        (rnd / "eval.json").write_text(json.dumps({**ev, "outcome": {"mean": -1.0, "std": 0.0}}))
    cnn = fixture_run(root, "reach", "cnn", 0, [-2.7])

    def point(lv, outcome):
        return {
            "level": lv,
            "eval": {"native_return": {"mean": -2.7}, "outcome": {"mean": outcome}},
        }

    curve = [point(0.0, -0.2), point(0.05, -0.5), point(0.1, -0.7)]  # margins 0.8, 0.5, 0.3
    study = {"curves": {"gaussian": curve, "salt_pepper": curve}}
    (cnn / "study_noise.json").write_text(json.dumps(study))
    t = tables.noise_summary(tables.find_runs([root]), steps=None)
    assert t.cells["cnn"]["reach"]["gaussian"] == [0.1]
