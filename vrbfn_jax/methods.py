"""Feature extractors by name: what turns frames into the heads' input.

An :class:`Encoder` is a pair of pure functions, ``init(key, obs_shape) -> fixed`` and
``features(fixed, frames[..., H, W, C]) -> float32[..., F]``. ``fixed`` is never trained: it
sits beside the train state (and in the checkpoint), not in the optimiser. The paper's baselines
register here as they land.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax

from vrbfn_jax import extract


class Encoder(NamedTuple):
    name: str
    init: Callable  # (key, obs_shape) -> fixed pytree
    features: Callable  # (fixed, frames) -> float32[..., F]
    feature_dim: Callable  # (fixed) -> F


def vrbfn(cfg) -> Encoder:
    """The VRBFN extractor with the run's :class:`~vrbfn_jax.config.VRBFNConfig`."""

    def init(key: jax.Array, obs_shape: tuple[int, int, int]) -> dict:
        h, w, c = obs_shape
        rbf = extract.init(
            key,
            cfg.num_fields,
            c,
            sigma_xy_range=(cfg.sigma_xy_min, cfg.sigma_xy_max),
            sigma_z=cfg.sigma_z,
        )
        return {"rbf": rbf, "masks": extract.masks(rbf, h, w)}

    def features(fixed: dict, frames: jax.Array) -> jax.Array:
        return extract.extract(fixed["rbf"], fixed["masks"], frames)

    return Encoder("vrbfn", init, features, lambda fixed: extract.num_features(fixed["rbf"]))


def make_encoder(method: str, vrbfn_cfg) -> Encoder:
    if method == "vrbfn":
        return vrbfn(vrbfn_cfg)
    raise ValueError(f"unknown method {method!r}; valid: vrbfn")
