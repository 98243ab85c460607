"""The paper's methods by name: what turns frames into the PPO heads' input (section 5).

A :class:`Method` is one clear switch between two kinds:

- **frozen** (vrbfn, auto, cnn_rdm, resnet): ``features(fixed, frames) -> float32[..., F]`` runs
  once per env step; the rollout buffer holds features and the update never touches ``fixed``
  (it sits beside the train state and in the checkpoint, never in the optimiser);
- **trainable** (cnn, cnn_auto): ``features`` is the identity, the buffer holds the uint8
  frames, and ``trunk`` (a Flax module ``frames -> (latent, aux_loss)``) is trained with the
  heads by the PPO loss plus ``aux_coef`` times its auxiliary (reconstruction) loss.

``random`` takes uniform random actions and has no extractor: the host loop handles it alone.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from vrbfn_jax import cnn, extract

# The paper's trainable-parameter counts (section 5), for the log line and the README.
PAPER_PARAMS = {
    "vrbfn": "257k",
    "cnn": "142k",
    "cnn_auto": "209k",
    "auto": "131k",
    "cnn_rdm": "148k",
    "resnet": "131k",
}


class Method(NamedTuple):
    """How one method extracts features.

    Attributes:
      name: the METHOD name.
      init: ``(key, obs_shape) -> fixed``, the frozen extractor's params (``{}`` if none).
      features: ``(fixed, frames uint8[..., H, W, C]) -> inputs``: float32[..., F] features
        (frozen), or the frames themselves (trainable).
      trunk: the trainable encoder, or None for a frozen method.
      aux_coef: weight of the trunk's auxiliary loss in the PPO loss.
    """

    name: str
    init: Callable
    features: Callable
    trunk: nn.Module | None = None
    aux_coef: float = 0.0


def input_spec(method: Method, fixed, obs_shape) -> jax.ShapeDtypeStruct:
    """What the buffer holds per env step: ``features`` of one frame, by shape inference."""
    one = jax.ShapeDtypeStruct((1, *obs_shape), jnp.uint8)
    out = jax.eval_shape(method.features, fixed, one)
    return jax.ShapeDtypeStruct(out.shape[1:], out.dtype)


def _identity(fixed, frames):
    return frames


def vrbfn(cfg) -> Method:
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
        m = extract.masks(rbf, h, w)
        if cfg.tile:
            return {"rbf": rbf, "masks": m, "tiles": extract.tiles(rbf, m, h, w, cfg.tile)}
        return {"rbf": rbf, "masks": m}

    def features(fixed: dict, frames: jax.Array) -> jax.Array:
        if "tiles" in fixed:
            return extract.extract_tiled(fixed["rbf"], fixed["tiles"], frames)
        return extract.extract(fixed["rbf"], fixed["masks"], frames)

    return Method("vrbfn", init, features)


def cnn_rdm(std: float) -> Method:
    """The CNN's layers with every weight drawn from N(0, std) (paper: 0.1), never trained."""
    enc = cnn.Encoder(relu_out=True, kernel_init=nn.initializers.normal(std))

    def init(key, obs_shape):
        return enc.init(key, jnp.zeros((1, *obs_shape), jnp.uint8))

    return Method("cnn_rdm", init, enc.apply)


def cnn_trainable(name: str, recon_coef: float, obs_size: int) -> Method:
    """cnn (the encoder trained end to end) or cnn_auto (plus a decoder and its MSE)."""
    side = cnn.latent_side(obs_size)
    trunk = cnn.ConvAuto(side) if name == "cnn_auto" else cnn.ConvTrunk()
    return Method(name, lambda key, obs_shape: {}, _identity, trunk, recon_coef)


def auto(load: Callable[[], dict], latent: int, obs_size: int) -> Method:
    """The pre-trained autoencoder's ``latent``-d code, frozen. ``load()`` gives its params."""
    ae = cnn.AutoEncoder(latent, cnn.latent_side(obs_size))

    def features(fixed, frames):
        return ae.apply(fixed, frames, method=cnn.AutoEncoder.encode)

    return Method("auto", lambda key, obs_shape: load(), features)


def resnet_method(load: Callable[[], dict]) -> Method:
    """torchvision's ResNet18 with the user's ImageNet weights, frozen: 512 pooled features."""
    from vrbfn_jax import resnet

    return Method("resnet", lambda key, obs_shape: load(), resnet.features)


def make_method(cfg) -> Method:
    """The :class:`Method` of a :class:`~vrbfn_jax.config.TrainConfig` (not ``random``)."""
    name = cfg.method
    if name == "vrbfn":
        return vrbfn(cfg.vrbfn)
    if name == "cnn_rdm":
        return cnn_rdm(cfg.cnn.rdm_std)
    if name in ("cnn", "cnn_auto"):
        return cnn_trainable(name, cfg.cnn.recon_coef, cfg.obs_size)
    if name == "auto":
        from vrbfn_jax import pretrain

        return auto(lambda: pretrain.load(cfg), cfg.auto.latent, cfg.obs_size)
    if name == "resnet":
        from vrbfn_jax import resnet

        return resnet_method(lambda: resnet.load(cfg.resnet.weights_path()))
    raise ValueError(f"no extractor for method {name!r}")
