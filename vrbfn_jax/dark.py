"""Dark receptive fields, found before training and pruned or redrawn (the paper's open question).

Place in the data flow: envs -> **dark** (frames of random actions, each field's peak over them)
-> the VRBFN methods' draw in ``agent`` -> PPO. A field is *dark* at tau when its largest
activation, over every colour channel and every one of :data:`FRAMES` frames, is below tau: the
measure of the paper's Table 5, per field instead of per feature. The frames come from
**training** seeds only (``SeedSequence([seed, 0, 0])``, the envs' first training reset, and
uniform random actions from ``[seed, 0, ACTION_BRANCH]``): no test episode is ever looked at.

- :func:`prune` keeps the fields that are not dark (``extract.select``): fewer fields to extract
  and heads on K x C inputs instead of N x C.
- :func:`regenerate` redraws the dark fields from the same distribution, with the key
  ``fold_in(extractor key, round)``, until every field is active or :data:`ROUNDS` rounds have
  passed: N fields that all see something.

Either gives the fields and a report for the run's ``fields.json``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vrbfn_jax import extract
from vrbfn_jax.envs.vector import VectorEnv

FRAMES = 1000
ROUNDS = 10
# Under the training branch [seed, 0, ...]: the uniform actions that gather the frames.
ACTION_BRANCH = 1
MODES = ("prune", "regenerate")


def random_frames(plan, seed: list[int], n: int, rng: np.random.Generator, act=None) -> np.ndarray:
    """``uint8[n, H, W, C]``: the first ``n`` frames of ``plan``'s ``num_envs`` envs seeded from
    ``seed``, stepped with uniform random actions from ``rng`` (or ``act(obs)``'s)."""
    cfg, out = plan.cfg, []
    with VectorEnv(
        cfg.env, cfg.num_envs, plan.num_workers, seed=seed, env_kwargs=plan.env_kwargs
    ) as v:
        obs = v.reset()
        space = v.single_action_space
        while sum(len(o) for o in out) < n:
            out.append(obs)
            if act is not None:
                actions = act(obs)
            elif hasattr(space, "n"):
                actions = rng.integers(0, space.n, len(obs))
            else:
                actions = rng.uniform(space.low, space.high, (len(obs), *space.shape))
            obs, *_ = v.step(actions)
    return np.concatenate(out)[:n]


def training_frames(plan, n: int = FRAMES) -> np.ndarray:
    """``uint8[n, H, W, C]``: frames of training-seed episodes with uniform random actions."""
    seed = plan.cfg.seed
    rng = np.random.default_rng([seed, 0, ACTION_BRANCH])
    return random_frames(plan, [seed, 0, 0], n, rng)


def peaks(rbf: extract.RBFParams, frames: np.ndarray, batch: int = 250) -> np.ndarray:
    """``float32[N]``: each field's largest activation over ``frames`` (uint8[n, H, W, C]) and
    its channels."""
    h, w = frames.shape[1:3]
    m = extract.masks(rbf, h, w)
    best = np.zeros(rbf.num_fields, np.float32)
    for i in range(0, len(frames), batch):
        x = np.asarray(extract.extract(rbf, m, jnp.asarray(frames[i : i + batch])))
        best = np.maximum(best, x.reshape(len(x), rbf.num_fields, -1).max(axis=(0, 2)))
    return best


class Settled(NamedTuple):
    """The fields a run trains on, and what ``fields.json`` records about them.

    Attributes:
      rbf: the :class:`~vrbfn_jax.extract.RBFParams` kept (prune) or with the dark redrawn.
      report: JSON-able: the mode, tau, frame count, and which fields were kept or redrawn.
    """

    rbf: extract.RBFParams
    report: dict


def prune(rbf: extract.RBFParams, frames: np.ndarray, tau: float) -> Settled:
    """The fields whose peak over ``frames`` reaches ``tau``, in their order. If every field is
    dark, the brightest one is kept (heads need an input)."""
    peak = peaks(rbf, frames)
    kept = np.flatnonzero(peak >= tau)
    if kept.size == 0:
        kept = np.array([int(np.argmax(peak))])
    small = extract.RBFParams(*(jnp.asarray(a)[kept] for a in rbf))
    report = {
        "mode": "prune",
        "tau": tau,
        "frames": len(frames),
        "fields": rbf.num_fields,
        "kept": kept.tolist(),
        "dark": np.flatnonzero(peak < tau).tolist(),
    }
    return Settled(small, report)


def regenerate(
    rbf: extract.RBFParams,
    frames: np.ndarray,
    tau: float,
    draw: Callable[[jax.Array], extract.RBFParams],
    key: jax.Array,
) -> Settled:
    """``rbf`` with its dark fields redrawn: in round r = 1, 2, ... the fields still dark take
    the rows of ``draw(fold_in(key, r))`` (a fresh draw of N fields from the run's
    distribution), until none is dark or :data:`ROUNDS` rounds have passed."""
    arrays = [np.array(a) for a in rbf]
    dark = np.flatnonzero(peaks(rbf, frames) < tau)
    redrawn = {}
    first_dark = dark.tolist()
    r = 0
    while dark.size and r < ROUNDS:
        r += 1
        fresh = draw(jax.random.fold_in(key, r))
        for a, b in zip(arrays, fresh, strict=True):
            a[dark] = np.asarray(b)[dark]
        redrawn[str(r)] = dark.tolist()
        trial = extract.RBFParams(*(jnp.asarray(a) for a in arrays))
        dark = np.flatnonzero(peaks(trial, frames) < tau)
    report = {
        "mode": "regenerate",
        "tau": tau,
        "frames": len(frames),
        "fields": rbf.num_fields,
        "dark": first_dark,
        "rounds": r,
        "redrawn": redrawn,
        "dark_after": dark.tolist(),
    }
    return Settled(extract.RBFParams(*(jnp.asarray(a) for a in arrays)), report)
