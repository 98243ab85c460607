"""Statistics made for few seeds, by ``rliable`` (Agarwal et al., NeurIPS 2021).

Three to five seeds per cell make a mean +- std say little; these say how sure it is:

- per task and method, the mean of the per-seed means with a 95 % stratified bootstrap interval
  over the seeds (:func:`seed_interval`);
- across the three ViZDoom tasks, on scores normalised by the paper's own numbers,
  ``(score - paper's random) / (paper's VRBFN - paper's random)`` (1 is the paper's VRBFN, 0 its
  random agent): the interquartile mean and the mean, each with a stratified bootstrap interval,
  and the probability that VRBFN improves on each method (:func:`across_tasks`);
- the performance profile of those normalised scores (:func:`performance_profile`).

Every interval is drawn on its own: a cell's from :data:`BOOTSTRAP_SEED`, a method's across tasks
from a seed made of it and the method's name (:func:`method_seed`). The same runs give the same
intervals to the last digit, and an interval depends on its own scores only, not on which other
methods are in the table.
"""

from __future__ import annotations

import contextlib
import zlib

import numpy as np

REPS = 2_000  # resamples per interval: each is a Python call of the statistic (arch)
BOOTSTRAP_SEED = 0
CONFIDENCE = 0.95


def method_seed(name: str) -> int:
    """The bootstrap seed of one method: from :data:`BOOTSTRAP_SEED` and the method's name, so
    that adding or removing another method leaves its draws as they were."""
    key = [BOOTSTRAP_SEED, zlib.crc32(name.encode())]
    return int(np.random.SeedSequence(key).generate_state(1)[0])


def _per_method(scores: dict, estimate) -> tuple[dict, dict]:
    """``estimate({name: x}, seed) -> (points, bands)`` run for each method alone, from its own
    seed (:func:`method_seed`), and the results gathered by method."""
    points, bands = {}, {}
    for name, x in scores.items():
        point, band = estimate({name: x}, method_seed(name))
        points[name], bands[name] = point[name], band[name]
    return points, bands


def _estimates(scores: dict, func) -> tuple[dict, dict]:
    """rliable's stratified bootstrap intervals, each method from its own seed."""
    return _per_method(scores, lambda one, seed: _intervals(one, func, seed))


def _intervals(scores: dict, func, seed: int):
    """rliable's stratified bootstrap intervals of ``scores``, from ``seed``."""
    import warnings

    from rliable import library

    with warnings.catch_warnings(), _global_seed(seed):
        # arch prefers a Generator; rliable hands it a RandomState, which it still honours.
        warnings.filterwarnings("ignore", "random_state is deprecated", FutureWarning)
        return library.get_interval_estimates(
            scores,
            func,
            reps=REPS,
            confidence_interval_size=CONFIDENCE,
            random_state=np.random.RandomState(seed),
        )


@contextlib.contextmanager
def _global_seed(seed: int):
    """rliable's stratified resampling of several tasks draws from numpy's global generator,
    not from the ``random_state`` it is given: that generator is seeded for the call, and put
    back as it was after."""
    before = np.random.get_state()  # noqa: NPY002 - rliable reads the legacy global one
    np.random.seed(seed)  # noqa: NPY002
    try:
        yield
    finally:
        np.random.set_state(before)  # noqa: NPY002


def seed_interval(means: list[float]) -> dict | None:
    """``{"mean", "low", "high"}``: the mean of the per-seed means and its 95 % bootstrap
    interval over seeds; None for fewer than 2 seeds (no interval to draw)."""
    from rliable import metrics

    if len(means) < 2:
        return None
    scores = {"cell": np.asarray(means, np.float64)[:, None]}  # [seeds, 1 task]
    point, ci = _intervals(scores, lambda x: np.array([metrics.aggregate_mean(x)]), BOOTSTRAP_SEED)
    return {
        "mean": float(point["cell"][0]),
        "low": float(ci["cell"][0, 0]),
        "high": float(ci["cell"][1, 0]),
    }


def normalise(score: float, random: float, reference: float) -> float:
    """``(score - random) / (reference - random)``: 0 the random agent, 1 the reference."""
    return (score - random) / (reference - random)


def across_tasks(scores: dict[str, np.ndarray], reference: str) -> dict:
    """``scores[method]``: normalised per-seed scores ``[seeds, tasks]`` (a method's own seed
    count, the same on every task). Returns per method its IQM and mean with 95 % stratified
    bootstrap intervals, and ``P(reference > method)`` with its interval."""
    from rliable import metrics

    def iqm_mean(x):
        return np.array([metrics.aggregate_iqm(x), metrics.aggregate_mean(x)])

    point, ci = _estimates(scores, iqm_mean)
    out = {}
    for m, x in scores.items():
        out[m] = {
            "seeds": int(x.shape[0]),
            "iqm": {
                "value": float(point[m][0]),
                "low": float(ci[m][0, 0]),
                "high": float(ci[m][1, 0]),
            },
            "mean": {
                "value": float(point[m][1]),
                "low": float(ci[m][0, 1]),
                "high": float(ci[m][1, 1]),
            },
        }
    pairs = {m: [scores[reference], x] for m, x in scores.items() if m != reference}
    if pairs:
        p_point, p_ci = _estimates(
            pairs, lambda x, y: np.array([metrics.probability_of_improvement(x, y)])
        )
        for m in pairs:
            out[m]["p_reference_better"] = {
                "value": float(p_point[m][0]),
                "low": float(p_ci[m][0, 0]),
                "high": float(p_ci[m][1, 0]),
            }
    return out


def performance_profile(scores: dict[str, np.ndarray], taus: np.ndarray):
    """rliable's score distributions: ``(profiles, intervals)``, each per method over ``taus``
    (the share of runs whose normalised score exceeds each tau)."""
    from rliable import library

    def profile(one: dict, seed: int):
        with _global_seed(seed):  # its bootstrap takes no seed of its own
            return library.create_performance_profile(one, taus, reps=REPS)

    return _per_method(scores, profile)
