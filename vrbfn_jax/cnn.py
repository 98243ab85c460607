"""The paper's convolutional encoders and decoder (section 5, methods I, II, III and V), in Flax.

Place in the data flow: frames ``uint8[..., 64, 64, 3]`` -> **encoder** -> latent
``float32[..., 576]`` (3 x 3 x 64) -> heads. The encoder is three conv layers {32, 64, 64} with
kernels and strides (8, 4), (3, 2), (3, 2), VALID padding; the decoder mirrors it with transposed
convolutions back to ``float32[..., 64, 64, 3]`` (the frame in [0, 1]).

Why not ``nn.Conv``: on XLA's CPU backend the gradient of these strided convolutions runs at about
3 GFLOP/s (4.5 s for one epoch over a 1024-frame rollout on this project's 2 cores). The same
layers written as im2col (strided slices, then one matmul) train about 12x faster, and their
gradients are slices and pads. :func:`conv_reference` and :func:`conv_transpose_reference` are the
``lax`` formulas they are tested against.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import ClassVar

import flax.linen as nn
import jax
import jax.numpy as jnp

CHANNELS = (32, 64, 64)
KERNELS = (8, 3, 3)
STRIDES = (4, 2, 2)


def out_size(size: int, kernel: int, stride: int) -> int:
    return (size - kernel) // stride + 1


def latent_side(size: int = 64) -> int:
    """Side of the encoder's last feature map for a ``size`` x ``size`` frame (64 -> 3)."""
    for k, s in zip(KERNELS, STRIDES, strict=True):
        size = out_size(size, k, s)
    return size


def patches(x: jax.Array, kernel: int, stride: int) -> jax.Array:
    """im2col: ``[..., H, W, C] -> [..., Ho, Wo, kernel * kernel * C]``, VALID padding.

    The last axis is ordered (row i, column j, channel c), as a flattened HWIO kernel.
    """
    h, w = x.shape[-3], x.shape[-2]
    ho, wo = out_size(h, kernel, stride), out_size(w, kernel, stride)
    cols = [
        x[..., i : i + stride * (ho - 1) + 1 : stride, j : j + stride * (wo - 1) + 1 : stride, :]
        for i in range(kernel)
        for j in range(kernel)
    ]
    return jnp.concatenate(cols, axis=-1)


def _overlap_add(cols: jax.Array, kernel: int, stride: int, channels: int) -> jax.Array:
    s, q = stride, -(-kernel // stride)  # taps per block side: kernel = q * s after padding
    lead, nl = cols.shape[:-3], cols.ndim - 3
    h, w = cols.shape[-3], cols.shape[-2]
    c = cols.reshape(*cols.shape[:-1], kernel, kernel, channels)
    extra = q * s - kernel
    c = jnp.pad(c, [(0, 0)] * (nl + 2) + [(0, extra), (0, extra), (0, 0)])
    c = c.reshape(*lead, h, w, q, s, q, s, channels)
    # Tap (a*s + r) of input cell y lands on output row s*(y + a) + r: block y + a, offset r.
    # So the output, as blocks of s x s, is a sum of q*q shifted copies.
    out = sum(
        jnp.pad(
            c[..., a, :, b, :, :], [(0, 0)] * nl + [(a, q - 1 - a), (b, q - 1 - b)] + [(0, 0)] * 3
        )
        for a in range(q)
        for b in range(q)
    )
    hb, wb = h + q - 1, w + q - 1
    out = jnp.moveaxis(out, -3, -4).reshape(*lead, hb * s, wb * s, channels)
    return out[..., : (h - 1) * s + kernel, : (w - 1) * s + kernel, :]


@functools.partial(jax.custom_vjp, nondiff_argnums=(1, 2, 3))
def overlap_add(cols: jax.Array, kernel: int, stride: int, channels: int) -> jax.Array:
    """col2im, the transpose of :func:`patches`: ``[..., h, w, k*k*C] -> [..., H, W, C]`` with
    ``H = (h - 1) * stride + kernel``.

    Written as q*q shifted adds of s x s blocks (q = ceil(kernel / stride)), not k*k strided
    pads, and differentiated by hand: its transpose is :func:`patches`. Left to autodiff, XLA's
    CPU backend fused the pads into the loss gradient and redid them per tap: one step of auto's
    pretraining (batch 256) took 22 s, against 0.4 s now.
    """
    return _overlap_add(cols, kernel, stride, channels)


def _overlap_add_fwd(cols, kernel, stride, channels):
    return _overlap_add(cols, kernel, stride, channels), None


def _overlap_add_bwd(kernel, stride, channels, _, g):
    return (patches(g, kernel, stride),)


overlap_add.defvjp(_overlap_add_fwd, _overlap_add_bwd)


class Conv(nn.Module):
    """A VALID strided convolution as im2col + matmul. ``kernel`` is HWIO, as ``nn.Conv``'s."""

    features: int
    kernel: int
    stride: int
    kernel_init: nn.initializers.Initializer = nn.initializers.lecun_normal()

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        c = x.shape[-1]
        k = self.param(
            "kernel", self.kernel_init, (self.kernel, self.kernel, c, self.features), jnp.float32
        )
        b = self.param("bias", nn.initializers.zeros, (self.features,), jnp.float32)
        p = patches(x, self.kernel, self.stride)
        return p @ k.reshape(-1, self.features) + b


class ConvTranspose(nn.Module):
    """A VALID strided transposed convolution as matmul + col2im: ``[..., h, w, Cin] ->
    [..., (h-1)*stride + kernel, ..., features]``. ``kernel`` is HWIO over the output."""

    features: int
    kernel: int
    stride: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        c = x.shape[-1]
        k = self.param(
            "kernel",
            nn.initializers.lecun_normal(in_axis=-1, out_axis=(0, 1, 2)),
            (self.kernel, self.kernel, self.features, c),
            jnp.float32,
        )
        b = self.param("bias", nn.initializers.zeros, (self.features,), jnp.float32)
        cols = x @ k.reshape(-1, c).T  # [..., h, w, k*k*features]
        return overlap_add(cols, self.kernel, self.stride, self.features) + b


def conv_reference(x, kernel, bias, stride):
    """``lax.conv_general_dilated`` with the same HWIO kernel, for the tests."""
    y = jax.lax.conv_general_dilated(
        x, kernel, (stride, stride), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC")
    )
    return y + bias


def conv_transpose_reference(x, kernel, bias, stride):
    """The transposed convolution as the gradient of :func:`conv_reference`, for the tests."""
    k = kernel.shape[0]
    h, w = x.shape[1], x.shape[2]
    shape = (x.shape[0], (h - 1) * stride + k, (w - 1) * stride + k, kernel.shape[2])
    _, vjp = jax.vjp(lambda z: conv_reference(z, kernel, 0.0, stride), jnp.zeros(shape, x.dtype))
    return vjp(x)[0] + bias


def to_unit(frames: jax.Array) -> jax.Array:
    """uint8 frames -> float32 in [0, 1]; float frames are taken as already in [0, 1]."""
    if jnp.issubdtype(frames.dtype, jnp.integer):
        return frames.astype(jnp.float32) / 255.0
    return frames.astype(jnp.float32)


class Encoder(nn.Module):
    """``[..., H, W, 3] -> float32[..., side * side * 64]``: the paper's CNN, ReLU between layers.

    ``relu_out`` applies ReLU to the last layer too (cnn, cnn_rdm); CNNauto's latent is linear
    (paper). ``kernel_init`` lets cnn_rdm draw every weight from N(0, 0.1).
    """

    relu_out: bool = True
    channels: Sequence[int] = CHANNELS
    kernel_init: nn.initializers.Initializer = nn.initializers.lecun_normal()

    @nn.compact
    def __call__(self, frames: jax.Array) -> jax.Array:
        x = to_unit(frames)
        last = len(self.channels) - 1
        for i, (c, k, s) in enumerate(zip(self.channels, KERNELS, STRIDES, strict=True)):
            x = Conv(c, k, s, kernel_init=self.kernel_init)(x)
            if i < last or self.relu_out:
                x = nn.relu(x)
        return x.reshape(*x.shape[:-3], -1)


class Decoder(nn.Module):
    """``float32[..., side*side*64] -> float32[..., H, W, 3]``, mirroring :class:`Encoder`.

    ReLU between layers, none on the output (paper): the frame is regressed in [0, 1] by MSE.
    """

    side: int = 3
    channels: Sequence[int] = CHANNELS

    @nn.compact
    def __call__(self, latent: jax.Array) -> jax.Array:
        x = latent.reshape(*latent.shape[:-1], self.side, self.side, self.channels[-1])
        outs = (*self.channels[::-1][1:], 3)  # 64 -> 32 -> 3
        for i, (c, k, s) in enumerate(zip(outs, KERNELS[::-1], STRIDES[::-1], strict=True)):
            x = ConvTranspose(c, k, s)(x)
            if i < len(outs) - 1:
                x = nn.relu(x)
        return x


def reconstruction_loss(recon: jax.Array, frames: jax.Array) -> jax.Array:
    """Mean squared error between a reconstruction and the frame in [0, 1]: a scalar."""
    return jnp.mean((recon - to_unit(frames)) ** 2)


class ConvAuto(nn.Module):
    """CNNauto's trainable trunk: ``frames -> (latent [..., 576], reconstruction loss [])``."""

    side: int = 3
    reconstructs: ClassVar[bool] = True  # the learner logs its aux loss as recon_loss

    def setup(self):
        self.encoder = Encoder(relu_out=False)
        self.decoder = Decoder(self.side)

    def encode(self, frames: jax.Array) -> jax.Array:
        """``frames -> latent [..., 576]``: what acting reads, from the encoder's params alone."""
        return self.encoder(frames)

    def __call__(self, frames: jax.Array) -> tuple[jax.Array, jax.Array]:
        latent = self.encoder(frames)
        return latent, reconstruction_loss(self.decoder(latent), frames)


class ConvTrunk(nn.Module):
    """The CNN's trainable trunk: ``frames -> (latent [..., 576], 0)`` (no auxiliary loss)."""

    @nn.compact
    def __call__(self, frames: jax.Array) -> tuple[jax.Array, jax.Array]:
        return Encoder(relu_out=True)(frames), jnp.zeros((), jnp.float32)


class AutoEncoder(nn.Module):
    """Auto's pre-trained autoencoder: the CNN's convs, a linear ``latent``-d bottleneck (512:
    the paper's 131k trainable parameters are two 512 -> 128 heads), and the mirror decoder.

    ``encode(frames) -> float32[..., latent]``; ``__call__(frames) -> reconstruction``.
    """

    latent: int = 512
    side: int = 3

    def setup(self):
        self.convs = Encoder(relu_out=True)
        self.bottleneck = nn.Dense(self.latent)
        self.expand = nn.Dense(self.side * self.side * CHANNELS[-1])
        self.decoder = Decoder(self.side)

    def encode(self, frames: jax.Array) -> jax.Array:
        return self.bottleneck(self.convs(frames))

    def decode(self, latent: jax.Array) -> jax.Array:
        return self.decoder(nn.relu(self.expand(latent)))

    def __call__(self, frames: jax.Array) -> jax.Array:
        return self.decode(self.encode(frames))
