"""torchvision's ResNet18 in JAX, inference mode, as a frozen feature extractor (paper, method VI).

Place in the data flow: frames ``uint8[..., H, W, 3]`` (or float in [0, 1]) -> ImageNet mean/std
normalisation -> ResNet18 without its last layer -> global average pooling -> ``float32[..., 512]``.

    from vrbfn_jax import resnet
    params = resnet.load("resnet18.safetensors")   # a torchvision resnet18 state dict
    feats = resnet.features(params, frames)         # float32[..., 512]

The weights are the user's:
``python -m experiments.tools.convert_resnet resnet18.pth out.safetensors`` turns a torchvision
state dict into the ``.safetensors`` file read here (nothing downloads).
``params`` keep torchvision's names, nested at the dots (``params["layer1"]["0"]["conv1"]``), with
conv kernels in HWIO and batch norm as its frozen running statistics.
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from vrbfn_jax import cnn

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
BN_EPS = 1e-5  # torch.nn.BatchNorm2d's default
LAYERS = ("layer1", "layer2", "layer3", "layer4")
BLOCKS = 2  # BasicBlocks per layer in ResNet18
FEATURES = 512


def from_state_dict(state: dict[str, np.ndarray]) -> dict:
    """A torchvision state dict (name -> array) -> nested params. ``fc.*`` (the removed last
    layer) and ``num_batches_tracked`` are dropped; conv weights OIHW become HWIO."""
    out: dict = {}
    for name, value in state.items():
        if name.startswith("fc.") or name.endswith("num_batches_tracked"):
            continue
        value = np.asarray(value, np.float32)
        if value.ndim == 4:
            value = value.transpose(2, 3, 1, 0)
        node = out
        *parents, leaf = name.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = jnp.asarray(value)
    missing = [k for k in ("conv1", "bn1", *LAYERS) if k not in out]
    if missing:
        raise ValueError(f"not a torchvision resnet18 state dict: missing {', '.join(missing)}")
    return out


def load(path) -> dict:
    """Params from a ``.safetensors`` file of a torchvision resnet18 state dict."""
    from safetensors.numpy import load_file

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"{path}: no such weights file; make one with "
            "python -m experiments.tools.convert_resnet resnet18.pth resnet18.safetensors"
        )
    return from_state_dict(load_file(str(path)))


def _conv(x, w, stride: int, pad: int):
    """A zero-padded strided convolution, ``w`` HWIO, as im2col + one matmul: XLA's CPU
    convolution takes about 0.4 s for layer4's 3x3 on a 2 x 2 x 512 map of 8 frames, the
    matmul 0.01 s."""
    x = jnp.pad(x, ((0, 0), (pad, pad), (pad, pad), (0, 0)))
    return cnn.patches(x, w.shape[0], stride) @ w.reshape(-1, w.shape[-1])


def _bn(x, p):
    scale = p["weight"] * jax.lax.rsqrt(p["running_var"] + BN_EPS)
    return (x - p["running_mean"]) * scale + p["bias"]


def _block(x, p, stride: int):
    y = jax.nn.relu(_bn(_conv(x, p["conv1"]["weight"], stride, 1), p["bn1"]))
    y = _bn(_conv(y, p["conv2"]["weight"], 1, 1), p["bn2"])
    if "downsample" in p:
        x = _bn(_conv(x, p["downsample"]["0"]["weight"], stride, 0), p["downsample"]["1"])
    return jax.nn.relu(x + y)


def _maxpool(x):
    """3x3, stride 2, padding 1 (torch pads with -inf)."""
    return jax.lax.reduce_window(
        x, -jnp.inf, jax.lax.max, (1, 3, 3, 1), (1, 2, 2, 1), ((0, 0), (1, 1), (1, 1), (0, 0))
    )


def normalise(frames: jax.Array) -> jax.Array:
    """uint8 (divided by 255) or [0, 1] float frames -> ImageNet-normalised float32."""
    x = frames.astype(jnp.float32)
    if jnp.issubdtype(frames.dtype, jnp.integer):
        x = x / 255.0
    return (x - jnp.asarray(IMAGENET_MEAN)) / jnp.asarray(IMAGENET_STD)


@jax.jit
def features(params: dict, frames: jax.Array) -> jax.Array:
    """``[..., H, W, 3]`` frames -> float32[..., 512], ResNet18's globally pooled features."""
    frames = jnp.asarray(frames)
    lead = frames.shape[:-3]
    x = normalise(frames.reshape(-1, *frames.shape[-3:]))
    x = jax.nn.relu(_bn(_conv(x, params["conv1"]["weight"], 2, 3), params["bn1"]))
    x = _maxpool(x)
    for i, layer in enumerate(LAYERS):
        for b in range(BLOCKS):
            x = _block(x, params[layer][str(b)], 2 if (i > 0 and b == 0) else 1)
    return x.mean(axis=(1, 2)).reshape(*lead, FEATURES)
