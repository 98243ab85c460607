"""The Visual Radial Basis Function Network extractor (paper, section 3.1, Eq. 1 and 2).

Place in the data flow: env frames (``uint8[..., H, W, C]``) -> **extract** -> features
(``float32[..., N*C]``) -> actor and critic MLPs. The extractor is fixed: it is drawn once from a
key and never trained. It is data (:class:`RBFParams`, and the normalised masks computed from it
for one image size) plus pure functions::

    params = init(key, num_fields=334, channels=3)   # RBFParams
    m      = masks(params, height, width)            # float32[N, H*W], each row sums to 1
    feats  = extract(params, m, images)              # float32[..., N*C], values in [0, 1]
    ref    = extract_reference(params, m, images)    # direct Eq. 2, the slow reference
    tl     = tiles(params, m, height, width, tile=8) # Tiles: each field on its own tiles only
    fast   = extract_tiled(params, tl, images)       # = feats to float32 rounding, fewer FLOPs

Pixel (row r, column c) of an H x W image sits at x = (c + 0.5)/W, y = (r + 0.5)/H, so a field
covers the same part of the scene at every resolution (the paper's Table 4 relies on this).
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "RBFParams",
    "init",
    "masks",
    "extract",
    "extract_reference",
    "Tiles",
    "TileGroup",
    "tiles",
    "extract_tiled",
    "VRBFN",
    "LearnedVRBFN",
    "to_free",
    "from_free",
    "num_features",
    "field_geometry",
    "field_map",
    "activation_map",
    "select",
    "feature_indices",
]

_FLOAT_DTYPES = (jnp.float32, jnp.float16, jnp.bfloat16)


class RBFParams(NamedTuple):
    """The fixed parameters of a VRBFN with N receptive fields over C colour channels.

    Attributes:
      mu_xy: float32[N, 2], field centres (x then y) in [0, 1] image coordinates.
      sigma_xy: float32[N, 2], spatial standard deviations, in units of image width and height.
      mu_z: float32[N, C], intensity centres of the per-channel RBFs, in [0, 1].
      sigma_z: float32[N, C], intensity widths of the per-channel RBFs.
    """

    mu_xy: jax.Array
    sigma_xy: jax.Array
    mu_z: jax.Array
    sigma_z: jax.Array

    @property
    def num_fields(self) -> int:
        return int(self.mu_xy.shape[0])

    @property
    def channels(self) -> int:
        return int(self.mu_z.shape[1])


def num_features(params: RBFParams) -> int:
    """Length of the feature vector, N * C."""
    return params.num_fields * params.channels


def _check_range(name: str, lo_hi, lo_bound: float, hi_bound: float) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in lo_hi)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a pair (low, high) of floats, got {lo_hi!r}") from None
    if not (lo_bound <= lo <= hi <= hi_bound):
        raise ValueError(
            f"{name} must satisfy {lo_bound} <= low <= high <= {hi_bound}, got ({lo}, {hi})"
        )
    return lo, hi


def init(
    key: jax.Array,
    num_fields: int = 334,
    channels: int = 3,
    *,
    sigma_xy_range: tuple[float, float] = (0.005, 0.1),
    mu_xy_range: tuple[float, float] = (0.0, 1.0),
    mu_z_range: tuple[float, float] = (0.0, 1.0),
    sigma_z: float | tuple[float, float] = 0.1,
) -> RBFParams:
    """Draws the random receptive fields and colour RBFs.

    Paper defaults, and how we read them: the paper has "1002 Gaussian neurons" and a VRBFN agent of
    257k trainable parameters. Separate 128-unit actor and critic hidden layers on 1002 inputs give
    1002 * 128 * 2 = 256.5k, so 1002 is the number of *features*: 334 receptive fields x 3 colour
    RBFs. Hence ``num_fields=334, channels=3``. Readers who take 1002 to be the number of fields use
    ``num_fields=1002`` (3006 features).

    Args:
      key: a ``jax.random.key``.
      num_fields: N, the number of 2-D Gaussian receptive fields.
      channels: C, the number of colour channels (one intensity RBF per channel and field).
      sigma_xy_range: uniform range of the spatial standard deviations (paper: [0.005, 0.1]).
      mu_xy_range: uniform range of the field centres.
      mu_z_range: uniform range of the intensity centres.
      sigma_z: intensity width: a float (paper: 0.1), or a (low, high) range to draw from.

    Returns:
      RBFParams with mu_xy, sigma_xy: float32[N, 2] and mu_z, sigma_z: float32[N, C].
    """
    if isinstance(num_fields, bool) or not isinstance(num_fields, int | np.integer):
        raise ValueError(f"num_fields must be a positive int, got {num_fields!r}")
    if isinstance(channels, bool) or not isinstance(channels, int | np.integer):
        raise ValueError(f"channels must be a positive int, got {channels!r}")
    if num_fields < 1 or channels < 1:
        raise ValueError(
            f"num_fields and channels must be >= 1, got num_fields={num_fields}, "
            f"channels={channels}"
        )
    s_lo, s_hi = _check_range("sigma_xy_range", sigma_xy_range, 1e-6, 10.0)
    m_lo, m_hi = _check_range("mu_xy_range", mu_xy_range, 0.0, 1.0)
    z_lo, z_hi = _check_range("mu_z_range", mu_z_range, 0.0, 1.0)
    if isinstance(sigma_z, tuple | list):
        sz_lo, sz_hi = _check_range("sigma_z", sigma_z, 1e-6, 10.0)
    else:
        sz_lo = sz_hi = float(sigma_z)
        if not 1e-6 <= sz_lo <= 10.0:
            raise ValueError(f"sigma_z must be in [1e-6, 10], got {sigma_z!r}")

    k_mu, k_sigma, k_z, k_sz = jax.random.split(key, 4)
    n, c = int(num_fields), int(channels)
    uniform = lambda k, shape, lo, hi: jax.random.uniform(
        k, shape, jnp.float32, minval=lo, maxval=hi
    )
    return RBFParams(
        mu_xy=uniform(k_mu, (n, 2), m_lo, m_hi),
        sigma_xy=uniform(k_sigma, (n, 2), s_lo, s_hi),
        mu_z=uniform(k_z, (n, c), z_lo, z_hi),
        sigma_z=uniform(k_sz, (n, c), sz_lo, sz_hi),
    )


def _pixel_coords(height: int, width: int) -> tuple[jax.Array, jax.Array]:
    """Pixel-centre coordinates: x: float32[W], y: float32[H], both in (0, 1)."""
    x = (jnp.arange(width, dtype=jnp.float32) + 0.5) / width
    y = (jnp.arange(height, dtype=jnp.float32) + 0.5) / height
    return x, y


def _log_fields(params: RBFParams, height: int, width: int) -> jax.Array:
    """log G_i of Eq. 1 (with its minus sign) at every pixel: float32[N, H, W]."""
    x, y = _pixel_coords(height, width)
    mu_x, mu_y = params.mu_xy[:, 0:1], params.mu_xy[:, 1:2]
    s_x, s_y = params.sigma_xy[:, 0:1], params.sigma_xy[:, 1:2]
    log_gx = -((x[None, :] - mu_x) ** 2) / (2.0 * s_x**2)  # [N, W]
    log_gy = -((y[None, :] - mu_y) ** 2) / (2.0 * s_y**2)  # [N, H]
    return log_gy[:, :, None] + log_gx[:, None, :]


def _check_size(height, width) -> tuple[int, int]:
    for name, v in (("height", height), ("width", width)):
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
            raise ValueError(f"{name} must be a positive int, got {v!r}")
    return int(height), int(width)


@functools.partial(jax.jit, static_argnames=("height", "width"))
def _masks(params: RBFParams, height: int, width: int) -> jax.Array:
    log_g = _log_fields(params, height, width).reshape(params.mu_xy.shape[0], height * width)
    # Normalising in log space (softmax subtracts the max) keeps the masks finite even when
    # sigma = 0.005 makes every exp(log G) underflow to 0 on a small image.
    return jax.nn.softmax(log_g, axis=-1)


def masks(params: RBFParams, height: int, width: int) -> jax.Array:
    """Normalised receptive fields, G_i / sum(G_i) (Eq. 1 and 2).

    Args:
      params: RBFParams with N fields.
      height, width: image size in pixels.

    Returns:
      float32[N, H*W], row-major over (row, column); each row is finite and sums to 1.
    """
    height, width = _check_size(height, width)
    return _masks(params, height=height, width=width)


def _check_inputs(params: RBFParams, m: jax.Array, images) -> tuple[int, int, int]:
    """Validates shapes and dtypes; returns (H, W, C). Works on tracers too (static shapes)."""
    shape = tuple(images.shape)
    n, c = params.mu_z.shape
    if len(shape) < 3:
        raise ValueError(
            f"images must have shape [..., H, W, C] (rank >= 3), "
            f"got shape {shape} (rank {len(shape)})"
        )
    h, w, ch = shape[-3:]
    if ch != c:
        raise ValueError(
            f"images have {ch} channels (shape {shape}) but the params expect C={c}: "
            f"expected [..., H, W, {c}]"
        )
    if tuple(m.shape) != (n, h * w):
        raise ValueError(
            f"masks have shape {tuple(m.shape)} but images of size {h}x{w} with N={n} fields "
            f"need masks of shape ({n}, {h * w}); compute them with masks(params, {h}, {w})"
        )
    dtype = jnp.dtype(images.dtype)
    if dtype != jnp.uint8 and dtype not in [jnp.dtype(d) for d in _FLOAT_DTYPES]:
        raise ValueError(
            f"images have dtype {dtype}; allowed: uint8 (0..255) or float32/float16/bfloat16 "
            "in [0, 1]"
        )
    return h, w, c


def _to_unit(images: jax.Array) -> jax.Array:
    if images.dtype == jnp.uint8:
        return images.astype(jnp.float32) / 255.0
    return images.astype(jnp.float32)


@jax.jit
def _extract(params: RBFParams, m: jax.Array, images: jax.Array) -> jax.Array:
    lead = images.shape[:-3]
    h, w, c = images.shape[-3:]
    s = _to_unit(images).reshape(-1, h * w, c)  # [B, P, C]
    # Eq. 2 as two matrix products: sum_p G^(S - mu)^2 = G^.S^2 - 2 mu G^.S + mu^2 (sum_p G^ = 1).
    # S and S^2 share one GEMM: [B, P, 2C] x [N, P] -> [B, N, 2C].
    s_cat = jnp.concatenate([s, s * s], axis=-1)
    moments = jnp.einsum("bpk,np->bnk", s_cat, m, precision=jax.lax.Precision.HIGHEST)
    return _activations(params, moments).reshape(*lead, -1)


def _activations(params: RBFParams, moments: jax.Array) -> jax.Array:
    """Eq. 2 from the masked moments [B, N, 2C] (sum_p G^.S, then sum_p G^.S^2): [B, N, C]."""
    c = params.mu_z.shape[1]
    mean, sq = moments[..., :c], moments[..., c:]
    mu = params.mu_z
    var = jnp.maximum(sq - 2.0 * mu * mean + mu * mu, 0.0)  # rounding can push it below 0
    return jnp.exp(-var / (2.0 * params.sigma_z**2))


def extract(params: RBFParams, m: jax.Array, images) -> jax.Array:
    """VRBFN features of a batch of images (Eq. 2), through matrix products.

    Args:
      params: RBFParams with N fields and C channels.
      m: float32[N, H*W], the masks from ``masks(params, H, W)``.
      images: uint8[..., H, W, C] (divided by 255) or float[..., H, W, C] in [0, 1], with any
        number of leading batch axes.

    Returns:
      float32[..., N*C] in [0, 1], field-major: feature ``i*C + ch`` is field i on channel ch.

    Raises:
      ValueError: on a wrong rank, channel count, mask size or dtype.
    """
    _check_inputs(params, m, images)
    return _extract(params, m, images)


# ----------------------------------------------------------------------------------------------
# The tiled path: each field computed only on the tiles where its mask has weight (the paper's
# sparsity argument, made fast). Most fields are small: at 64x64 with 8x8 tiles a field has mass
# above TILE_MASS_EPS on about a quarter of the tiles, so the products shrink about 3x.

# A field is left out of a tile where its mask's mass there is below this. A field then loses at
# most (tiles x 1e-9) of its unit mass, below float32's epsilon (1.2e-7): the features agree with
# the dense path to rounding.
TILE_MASS_EPS = 1e-9
# Tiles are grouped by how many fields they hold, each group padded to its largest: more groups
# pad less but issue more products. 4 was fastest at 64x64 and 128x128 here.
TILE_GROUPS = 4


class TileGroup(NamedTuple):
    """G tiles that hold at most F fields each.

    Attributes:
      tiles: int32[G], the tiles (row-major over the grid of tiles).
      weights: float32[G, T*T, F], each tile's fields' mask values on its pixels (row-major
        within the tile); zero past the tile's own fields.
      fields: int32[G*F], the field of each (tile, slot); N (no field) past a tile's own.
    """

    tiles: jax.Array
    weights: jax.Array
    fields: jax.Array


class Tiles(NamedTuple):
    """The masks cut into T x T tiles, for :func:`extract_tiled` (from :func:`tiles`)."""

    groups: tuple[TileGroup, ...]

    @property
    def tile(self) -> int:
        return math.isqrt(int(self.groups[0].weights.shape[1]))

    @property
    def num_tiles(self) -> int:
        return sum(int(g.tiles.shape[0]) for g in self.groups)


def tiles(params: RBFParams, m, height: int, width: int, tile: int = 8) -> Tiles:
    """The masks ``m`` cut into ``tile`` x ``tile`` tiles, each field kept on the tiles where its
    mass exceeds :data:`TILE_MASS_EPS`. Built once on the host (the fields are fixed).

    Args:
      params: RBFParams with N fields.
      m: float32[N, H*W], the masks from ``masks(params, height, width)``.
      height, width: the image size; ``tile`` must divide both.
      tile: the tile's side in pixels.

    Returns:
      Tiles for :func:`extract_tiled` on images of this size.

    Raises:
      ValueError: on a tile that does not divide the image, or masks of another size.
    """
    height, width = _check_size(height, width)
    if (
        isinstance(tile, bool)
        or not isinstance(tile, int | np.integer)
        or tile < 1
        or height % tile
        or width % tile
    ):
        allowed = [t for t in range(1, min(height, width) + 1) if not height % t + width % t]
        raise ValueError(
            f"tile must be a positive int that divides the image size {height}x{width}, "
            f"got {tile!r}; allowed: {allowed}"
        )
    n, t = params.num_fields, int(tile)
    m = np.asarray(m, np.float32)
    if m.shape != (n, height * width):
        raise ValueError(
            f"masks have shape {m.shape} but {n} fields on {height}x{width} images need "
            f"({n}, {height * width}); compute them with masks(params, {height}, {width})"
        )
    gy, gx = height // t, width // t
    per_tile = m.reshape(n, gy, t, gx, t).transpose(1, 3, 0, 2, 4).reshape(gy * gx, n, t * t)
    keep = per_tile.sum(axis=-1) > TILE_MASS_EPS  # [tiles, N]
    count = keep.sum(axis=1)
    groups = []
    for part in np.array_split(np.argsort(count, kind="stable"), min(TILE_GROUPS, gy * gx)):
        f = max(1, int(count[part].max()))
        w = np.zeros((len(part), t * t, f), np.float32)
        fields = np.full((len(part), f), n, np.int32)
        for j, k in enumerate(part):
            idx = np.flatnonzero(keep[k])
            w[j, :, : len(idx)] = per_tile[k, idx].T
            fields[j, : len(idx)] = idx
        groups.append(
            TileGroup(jnp.asarray(part, jnp.int32), jnp.asarray(w), jnp.asarray(fields.reshape(-1)))
        )
    return Tiles(tuple(groups))


def _check_tiled_inputs(params: RBFParams, tl: Tiles, images) -> None:
    shape = tuple(images.shape)
    if len(shape) < 3:
        raise ValueError(
            f"images must have shape [..., H, W, C] (rank >= 3), "
            f"got shape {shape} (rank {len(shape)})"
        )
    h, w, t = shape[-3], shape[-2], tl.tile
    if h % t or w % t or (h // t) * (w // t) != tl.num_tiles:
        raise ValueError(
            f"tiles of {tl.num_tiles} {t}x{t} tiles do not cover images of size {h}x{w}; "
            f"compute them with tiles(params, masks(params, {h}, {w}), {h}, {w}, tile)"
        )
    # The rest as for the dense path, against the masks' shape that these tiles stand for.
    _check_inputs(params, jax.ShapeDtypeStruct((params.num_fields, h * w), jnp.float32), images)


@jax.jit
def _extract_tiled(params: RBFParams, tl: Tiles, images: jax.Array) -> jax.Array:
    lead = images.shape[:-3]
    h, w, c = images.shape[-3:]
    t, n = tl.tile, params.mu_xy.shape[0]
    b = math.prod(lead)
    gy, gx = h // t, w // t
    # uint8 frames stay integers here (0..255 and their squares are exact in float32); the
    # 1/255 goes on the N*2C moments instead of on every pixel.
    u = images.reshape(b, gy, t, gx, t, c).transpose(1, 3, 2, 4, 0, 5).astype(jnp.float32)
    s = jnp.concatenate([u, u * u], axis=-1).reshape(gy * gx, t * t, b * 2 * c)  # [tiles, p, q]
    parts = [
        jnp.einsum("gpq,gpf->gfq", s[g.tiles], g.weights, precision=jax.lax.Precision.HIGHEST)
        for g in tl.groups
    ]
    parts = jnp.concatenate([p.reshape(-1, b * 2 * c) for p in parts])
    fields = jnp.concatenate([g.fields for g in tl.groups])
    moments = jax.ops.segment_sum(parts, fields, num_segments=n + 1)[:n]  # slot N: padding
    moments = moments.reshape(n, b, 2 * c).transpose(1, 0, 2)  # [B, N, 2C]
    if images.dtype == jnp.uint8:
        moments = moments * jnp.repeat(jnp.float32([1 / 255, 1 / 255**2]), c)
    return _activations(params, moments).reshape(*lead, -1)


def extract_tiled(params: RBFParams, tl: Tiles, images) -> jax.Array:
    """VRBFN features (Eq. 2) through the tiled masks: :func:`extract`'s result to float32
    rounding (``tests/test_extract.py``), with about 3x fewer multiply-adds at 64x64.

    Args:
      params: RBFParams with N fields and C channels.
      tl: the :class:`Tiles` from ``tiles(params, masks(params, H, W), H, W, tile)``.
      images: uint8[..., H, W, C] or float[..., H, W, C] in [0, 1], any leading batch axes.

    Returns:
      float32[..., N*C] in [0, 1], field-major, as :func:`extract`.

    Raises:
      ValueError: on a wrong rank, channel count, dtype, or tiles of another image size.
    """
    _check_tiled_inputs(params, tl, images)
    return _extract_tiled(params, tl, images)


def select(params: RBFParams, m: jax.Array, fields) -> tuple[RBFParams, jax.Array]:
    """The extractor restricted to ``fields`` (int[K]): ``(params, masks)`` of K fields, whose
    features are the full extractor's at :func:`feature_indices` (the pruned VRBFN of the
    paper's Table 5: the inactive fields are not computed at all).

    Each mask row is normalised on its own, so the rows kept are the same numbers.
    """
    idx = np.asarray(fields, np.int64)
    if idx.ndim != 1 or (idx.size and (idx.min() < 0 or idx.max() >= params.num_fields)):
        raise ValueError(f"fields must be indices in [0, {params.num_fields}), got {fields!r}")
    return RBFParams(*(jnp.asarray(a)[idx] for a in params)), jnp.asarray(m)[idx]


def feature_indices(fields, channels: int) -> np.ndarray:
    """int[K*C]: where the features of ``fields`` sit in the full, field-major feature vector."""
    idx = np.asarray(fields, np.int64)
    return (idx[:, None] * channels + np.arange(channels)[None, :]).reshape(-1)


@jax.jit
def _extract_reference(params: RBFParams, m: jax.Array, images: jax.Array) -> jax.Array:
    lead = images.shape[:-3]
    h, w, c = images.shape[-3:]
    s = _to_unit(images).reshape(-1, h * w, c)  # [B, P, C]

    def one_field(g_hat, mu_z, sigma_z):  # g_hat: [P], mu_z, sigma_z: [C] -> [B, C]
        sq_dist = jnp.sum(((s - mu_z) ** 2) * g_hat[None, :, None], axis=1)
        return jnp.exp(-sq_dist / (2.0 * sigma_z**2))

    h_act = jax.vmap(one_field, out_axes=1)(m, params.mu_z, params.sigma_z)  # [B, N, C]
    return h_act.reshape(*lead, -1)


def extract_reference(params: RBFParams, m: jax.Array, images) -> jax.Array:
    """Eq. 2 evaluated directly, field by field (vmapped). Slow; for tests and for readers.

    Same arguments, result and errors as :func:`extract`.
    """
    _check_inputs(params, m, images)
    return _extract_reference(params, m, images)


class VRBFN(nn.Module):
    """A thin Flax wrapper: ``images[..., H, W, C] -> features[..., N*C]``.

    The RBF params and masks live in the ``"constants"`` collection, not in ``"params"``, so an
    optimiser over ``variables["params"]`` never touches them. They are drawn from the ``"params"``
    RNG at ``init``.
    """

    height: int = 64
    width: int = 64
    num_fields: int = 334
    channels: int = 3
    sigma_xy_range: tuple[float, float] = (0.005, 0.1)
    sigma_z: float = 0.1

    @nn.compact
    def __call__(self, images: jax.Array) -> jax.Array:
        rbf = self.variable(
            "constants",
            "rbf",
            lambda: init(
                self.make_rng("params"),
                self.num_fields,
                self.channels,
                sigma_xy_range=self.sigma_xy_range,
                sigma_z=self.sigma_z,
            ),
        )
        m = self.variable("constants", "masks", lambda: masks(rbf.value, self.height, self.width))
        return extract(rbf.value, m.value, images)


# Centres at exactly 0 or 1 (a uniform draw can give 0) have no finite logit: they start this
# close to the edge instead.
_LOGIT_EDGE = 1e-6


def to_free(params: RBFParams) -> dict:
    """The unconstrained form that an optimiser trains: centres and colour centres as logits,
    widths as logs.

    Returns:
      ``{"logit_mu_xy": [N, 2], "log_sigma_xy": [N, 2], "logit_mu_z": [N, C],
      "log_sigma_z": [N, C]}``.
    """

    def logit(a):
        a = jnp.clip(jnp.asarray(a, jnp.float32), _LOGIT_EDGE, 1.0 - _LOGIT_EDGE)
        return jnp.log(a) - jnp.log1p(-a)

    return {
        "logit_mu_xy": logit(params.mu_xy),
        "log_sigma_xy": jnp.log(jnp.asarray(params.sigma_xy, jnp.float32)),
        "logit_mu_z": logit(params.mu_z),
        "log_sigma_z": jnp.log(jnp.asarray(params.sigma_z, jnp.float32)),
    }


def from_free(free: dict) -> RBFParams:
    """The :class:`RBFParams` of a :func:`to_free` dict, valid whatever its values: centres and
    colour centres are sigmoids of their logits, in (0, 1), widths ``exp`` of their logs. A
    sigmoid rather than a clamp: a clamped centre pushed past an edge has no gradient left to
    bring it back (a third of the fields ended stuck on the image's border so, on hgs)."""
    return RBFParams(
        mu_xy=jax.nn.sigmoid(free["logit_mu_xy"]),
        sigma_xy=jnp.exp(free["log_sigma_xy"]),
        mu_z=jax.nn.sigmoid(free["logit_mu_z"]),
        sigma_z=jnp.exp(free["log_sigma_z"]),
    )


def _moments_gemm(m: jax.Array, images: jax.Array) -> jax.Array:
    """``_extract``'s masked moments as one plain GEMM, ``[B*2C, P] x [N, P]^T`` on channel-major
    frames: the learned fields' path, which runs forward and backward in every minibatch of the
    loss (on 2 cores about 1.4x faster there than ``_extract``'s einsum, whose floats the fixed
    runs keep). uint8 frames stay integers (exact in float32, squares too) and the 1/255 goes on
    the moments, as in the tiled path. Returns [B, N, 2C]."""
    b, h, w, c = images.shape
    u = images.reshape(b, h * w, c).transpose(0, 2, 1).astype(jnp.float32)  # [B, C, P]
    s = jnp.concatenate([u, u * u], axis=1).reshape(b * 2 * c, h * w)
    moments = jax.lax.dot_general(
        s, m, (((1,), (1,)), ((), ())), precision=jax.lax.Precision.HIGHEST
    ).reshape(b, 2 * c, -1)
    if images.dtype == jnp.uint8:
        moments = moments * jnp.repeat(jnp.float32([1 / 255, 1 / 255**2]), c)[None, :, None]
    return moments.transpose(0, 2, 1)


class LearnedVRBFN(nn.Module):
    """VRBFN whose fields are trained: ``frames [B, H, W, C] -> (features f32[B, N*C], 0)``.

    The trainable trunk of ``METHOD=vrbfn_learned`` (the interface of ``ppo``'s trunks: latent
    and an auxiliary loss, here none). Its one parameter, ``"fields"``, is the :func:`to_free`
    dict (of any number of fields); every call rebuilds the masks from it (:func:`from_free`)
    for the frames' size, so acting and the loss always see the current fields, and the
    gradient reaches the centres and widths through the masks as well as through Eq. 2.
    Flax's ``init`` draws the fields as :func:`init`; a run starts instead from the draw of its
    frozen ``vrbfn`` twin (``{"params": {"fields": to_free(rbf)}}``). Acting, whose fields stay
    put for a whole rollout, passes their masks in once (:meth:`acting_cache`) instead.
    """

    num_fields: int = 334
    sigma_xy_range: tuple[float, float] = (0.005, 0.1)
    sigma_z: float = 0.1
    reconstructs = False  # its auxiliary loss is no reconstruction (logged as NaN)

    @nn.compact
    def __call__(self, frames: jax.Array) -> tuple[jax.Array, jax.Array]:
        h, w, c = frames.shape[-3:]
        if self.has_variable("params", "fields"):
            # Given fields of any count (a pruned draw has fewer than num_fields): Flax's
            # ``param`` would hold them to the initializer's shape.
            free = self.get_variable("params", "fields")
        else:
            draw = init(
                self.make_rng("params"),
                self.num_fields,
                c,
                sigma_xy_range=self.sigma_xy_range,
                sigma_z=self.sigma_z,
            )
            free = self.param("fields", lambda rng: to_free(draw))
        rbf = from_free(free)
        lead = frames.shape[:-3]
        if self.has_variable("cache", "masks"):
            m = self.get_variable("cache", "masks")
            if m.shape != (rbf.mu_xy.shape[0], h * w):
                raise ValueError(f"cached masks {m.shape} are not of {h} x {w} frames")
        else:
            m = _masks(rbf, height=h, width=w)
        moments = _moments_gemm(m, frames.reshape(-1, h, w, c))
        feats = _activations(rbf, moments).reshape(*lead, -1)
        return feats, jnp.zeros((), jnp.float32)

    def acting_cache(self, frames: jax.Array) -> dict:
        """``{"cache": {"masks": f32[N, H*W]}}``, the current fields' masks at the frames'
        size, for every step of a rollout to reuse (``ppo.acting_state``)."""
        h, w = frames.shape[-3:-1]
        rbf = from_free(self.get_variable("params", "fields"))
        return {"cache": {"masks": _masks(rbf, height=h, width=w)}}


# ----------------------------------------------------------------------------------------------
# Helpers for visualisation and analysis (notebooks, sparsity studies).


def field_geometry(params: RBFParams, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Receptive-field centres and sizes in pixel units.

    Returns:
      centres: float32[N, 2], (column, row) of each centre; pixel (r, c) has its centre at (c, r).
      sizes: float32[N, 2], the standard deviations (sigma_x * W, sigma_y * H) in pixels.
    """
    height, width = _check_size(height, width)
    mu = np.asarray(params.mu_xy)
    sig = np.asarray(params.sigma_xy)
    scale = np.array([width, height], np.float32)
    return (mu * scale - 0.5).astype(np.float32), (sig * scale).astype(np.float32)


def field_map(params: RBFParams, height: int, width: int) -> jax.Array:
    """All receptive fields overlaid: max_i G_i at every pixel, float32[H, W] in [0, 1]."""
    height, width = _check_size(height, width)
    return jnp.exp(jnp.max(_log_fields(params, height, width), axis=0))


def activation_map(m: jax.Array, features: jax.Array, height: int, width: int) -> jax.Array:
    """Paints features back on the image plane.

    Each field paints its activation with its own footprint (its mask scaled to peak 1); where
    fields overlap, the strongest wins.

    Args:
      m: float32[N, H*W], the masks.
      features: float32[N*C] (field-major), one image's features.
      height, width: the size that ``m`` was computed for.

    Returns:
      float32[H, W, C] in [0, 1].
    """
    height, width = _check_size(height, width)
    n, p = m.shape
    if p != height * width:
        raise ValueError(f"masks have {p} pixels per row, expected height*width={height * width}")
    if features.ndim != 1 or features.shape[0] % n:
        raise ValueError(
            f"features must have shape [N*C] with N={n}, got shape {tuple(features.shape)}"
        )
    c = features.shape[0] // n
    foot = m / jnp.max(m, axis=1, keepdims=True)  # [N, P], peak 1
    act = features.reshape(n, c)
    painted = jnp.max(foot[:, :, None] * act[:, None, :], axis=0)  # [P, C]
    return painted.reshape(height, width, c)
