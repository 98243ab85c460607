"""Tests for vrbfn_jax.extract: the fast path against Eq. 2, masks, shapes, errors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vrbfn_jax import extract as E

from .conftest import compile_log

# Two float32 paths to one value: their GEMMs sum in another order, and by how much that
# rounds depends on the kernel the CPU's instruction set selects (AVX2 against AVX-512).
F32 = dict(atol=1e-5, rtol=1e-5)


@pytest.fixture(scope="module")
def params():
    return E.init(jax.random.key(0), num_fields=334, channels=3)


def _images(shape, dtype, seed=0):
    rng = np.random.default_rng(seed)
    if dtype == np.uint8:
        return rng.integers(0, 256, shape, dtype=np.uint8)
    return rng.random(shape, dtype=np.float32)


def test_init_shapes_and_ranges(params):
    assert params.mu_xy.shape == (334, 2) and params.sigma_xy.shape == (334, 2)
    assert params.mu_z.shape == (334, 3) and params.sigma_z.shape == (334, 3)
    assert all(a.dtype == jnp.float32 for a in params)
    assert E.num_features(params) == 1002
    assert float(params.sigma_xy.min()) >= 0.005 and float(params.sigma_xy.max()) <= 0.1
    assert float(params.mu_xy.min()) >= 0.0 and float(params.mu_xy.max()) <= 1.0
    np.testing.assert_allclose(params.sigma_z, 0.1)


def test_init_keyword_choices():
    p = E.init(jax.random.key(1), 10, 1, sigma_xy_range=(0.2, 0.3), sigma_z=(0.05, 0.2))
    assert p.mu_z.shape == (10, 1)
    assert 0.2 <= float(p.sigma_xy.min()) and float(p.sigma_xy.max()) <= 0.3
    assert 0.05 <= float(p.sigma_z.min()) and float(p.sigma_z.max()) <= 0.2


def test_same_key_same_params_different_key_different():
    a = E.init(jax.random.key(7))
    b = E.init(jax.random.key(7))
    c = E.init(jax.random.key(8))
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a.mu_xy, c.mu_xy)


@pytest.mark.parametrize("hw", [(64, 64), (48, 80), (120, 160)])
@pytest.mark.parametrize("dtype", [np.uint8, np.float32])
def test_fast_path_matches_reference(params, hw, dtype):
    h, w = hw
    m = E.masks(params, h, w)
    imgs = _images((3, h, w, 3), dtype, seed=h + w)
    fast = E.extract(params, m, imgs)
    ref = E.extract_reference(params, m, imgs)
    assert fast.shape == (3, 1002) and fast.dtype == jnp.float32
    np.testing.assert_allclose(fast, ref, atol=1e-5, rtol=0)
    assert float(fast.min()) >= 0.0 and float(fast.max()) <= 1.0


def test_uint8_and_float_inputs_agree(params):
    m = E.masks(params, 64, 64)
    u8 = _images((2, 64, 64, 3), np.uint8)
    f32 = u8.astype(np.float32) / 255.0
    np.testing.assert_allclose(E.extract(params, m, u8), E.extract(params, m, f32), **F32)


def test_image_equal_to_mu_z_gives_ones():
    # A field whose intensity centre equals the pixel value everywhere: the squared distance
    # under the mask is 0, so h = exp(0) = 1. The reference gives exactly 1.0; the fast path
    # computes 0 as G.S^2 - 2 mu G.S + mu^2 in float32 and lands within a few 1e-5 of it (how
    # close depends on the GEMM kernel that the CPU's instruction set selects).
    p = E.init(jax.random.key(3), num_fields=5, channels=3)
    m = E.masks(p, 16, 16)
    for i in range(5):
        img = jnp.broadcast_to(p.mu_z[i], (16, 16, 3))
        ref = E.extract_reference(p, m, img).reshape(5, 3)
        np.testing.assert_array_equal(ref[i], 1.0)
        fast = E.extract(p, m, img).reshape(5, 3)
        np.testing.assert_allclose(fast[i], 1.0, atol=1e-4, rtol=0)
    # With a float image equal to 0.5 and mu_z = 0.5 - 0.1, h = exp(-0.01 / 0.02) = exp(-0.5).
    p2 = p._replace(mu_z=jnp.full((5, 3), 0.4, jnp.float32))
    f2 = E.extract(p2, m, jnp.full((16, 16, 3), 0.5, jnp.float32))
    np.testing.assert_allclose(f2, np.exp(-0.5), rtol=1e-5)


def test_masks_normalised_and_finite_at_8x8_tiny_sigma():
    p = E.init(jax.random.key(4), num_fields=50, sigma_xy_range=(0.005, 0.005))
    m = E.masks(p, 8, 8)
    assert m.shape == (50, 64)
    assert bool(jnp.isfinite(m).all())
    np.testing.assert_allclose(m.sum(axis=1), 1.0, atol=1e-5)


@pytest.mark.parametrize("hw", [(8, 8), (64, 64), (120, 160)])
def test_masks_rows_sum_to_one(params, hw):
    m = E.masks(params, *hw)
    assert bool(jnp.isfinite(m).all())
    np.testing.assert_allclose(m.sum(axis=1), 1.0, atol=1e-5)


def test_mask_peak_at_field_centre(params):
    h, w = 64, 80
    m = np.asarray(E.masks(params, h, w)).reshape(-1, h, w)
    centres, _ = E.field_geometry(params, h, w)
    peak = np.stack(np.unravel_index(m.reshape(len(m), -1).argmax(1), (h, w)), 1)  # (row, col)
    # The peak pixel is the pixel whose centre is nearest the field centre (clipped to the image).
    expect_col = np.clip(np.rint(centres[:, 0]), 0, w - 1)
    expect_row = np.clip(np.rint(centres[:, 1]), 0, h - 1)
    np.testing.assert_array_equal(peak[:, 1], expect_col)
    np.testing.assert_array_equal(peak[:, 0], expect_row)


def test_resolution_independence(params):
    # A 64x64 image and its 4x nearest-neighbour upsample show the same scene. On white noise
    # (the worst case: every pixel differs from its neighbours) fields with sigma >= 1 px at 64x64
    # agree to ~2.4e-3 (measured); sub-pixel fields see one pixel at 64x64 but integrate over a
    # block edge at 256x256, so they can differ by up to ~0.3. Overall MSE measured ~5e-5.
    img = _images((2, 64, 64, 3), np.uint8, seed=11)
    up = img.repeat(4, axis=1).repeat(4, axis=2)
    f64 = E.extract(params, E.masks(params, 64, 64), img)
    f256 = E.extract(params, E.masks(params, 256, 256), up)
    diff = np.abs(np.asarray(f64) - np.asarray(f256))
    assert float((diff**2).mean()) < 1e-3
    wide = np.repeat(np.asarray(params.sigma_xy).min(axis=1) * 64 >= 1.0, 3)
    assert wide.sum() > 100
    assert float(diff[:, wide].max()) < 5e-3


def test_batch_axes_agree(params):
    m = E.masks(params, 32, 32)
    imgs = _images((2, 3, 32, 32, 3), np.uint8)
    f_tb = E.extract(params, m, imgs)
    f_b = E.extract(params, m, imgs[0])
    f_1 = E.extract(params, m, imgs[0, 1])
    assert f_tb.shape == (2, 3, 1002) and f_b.shape == (3, 1002) and f_1.shape == (1002,)
    np.testing.assert_allclose(f_tb[0], f_b, **F32)
    np.testing.assert_allclose(f_b[1], f_1, **F32)


def test_feature_order_is_field_major(params):
    m = E.masks(params, 16, 16)
    img = _images((16, 16, 3), np.float32)
    f = E.extract(params, m, img)
    # Changing field 7's intensity centre on channel 2 only moves feature 7*3 + 2.
    p2 = params._replace(mu_z=params.mu_z.at[7, 2].add(0.3))
    changed = np.flatnonzero(np.asarray(E.extract(p2, m, img)) != np.asarray(f))
    np.testing.assert_array_equal(changed, [7 * 3 + 2])


@pytest.mark.parametrize(
    "hw, tile", [((64, 64), 8), ((48, 80), 16), ((120, 160), 8), ((16, 16), 4)]
)
@pytest.mark.parametrize("dtype", [np.uint8, np.float32])
def test_tiled_path_matches_reference_and_dense(params, hw, tile, dtype):
    h, w = hw
    m = E.masks(params, h, w)
    imgs = _images((3, h, w, 3), dtype, seed=h + w + tile)
    tiled = E.extract_tiled(params, E.tiles(params, m, h, w, tile), imgs)
    assert tiled.shape == (3, 1002) and tiled.dtype == jnp.float32
    # Rounding level: the tiles drop less mass than float32 resolves, and the sums go in another
    # order. On small images (large, sharp fields) both paths sit about 1e-5 from Eq. 2.
    np.testing.assert_allclose(tiled, E.extract_reference(params, m, imgs), atol=2e-5, rtol=0)
    np.testing.assert_allclose(tiled, E.extract(params, m, imgs), atol=2e-5, rtol=0)


def test_tiles_hold_each_field_where_its_mask_has_weight(params):
    m = np.asarray(E.masks(params, 64, 64))
    tl = E.tiles(params, m, 64, 64, 8)
    assert tl.tile == 8 and tl.num_tiles == 64
    assert len(tl.groups) == E.TILE_GROUPS
    # Rebuilt from the tiles, the masks are the dense ones wherever a field is kept, and what is
    # dropped is below float32's epsilon for every field.
    rebuilt = np.zeros((334 + 1, 8, 8, 8, 8), np.float32)  # [field (+ padding), ty, tx, r, c]
    for g in tl.groups:
        fields = np.asarray(g.fields).reshape(len(g.tiles), -1)
        for k, tile in enumerate(np.asarray(g.tiles)):
            ty, tx = divmod(int(tile), 8)
            rebuilt[fields[k], ty, tx] += np.asarray(g.weights[k]).T.reshape(-1, 8, 8)
    dense = rebuilt[:334].transpose(0, 1, 3, 2, 4).reshape(334, 64 * 64)
    kept = dense > 0
    np.testing.assert_array_equal(dense[kept], m[kept])
    assert float((m - dense).sum(axis=1).max()) < 1.2e-7
    # Most fields are small: the products are a fraction of the dense ones, padding included.
    slots = sum(g.weights.shape[0] * g.weights.shape[2] for g in tl.groups)
    assert slots / (64 * 334) < 0.5


def test_tiled_path_under_user_jit_and_without_recompiling(params):
    m = E.masks(params, 24, 24)
    tl = E.tiles(params, m, 24, 24, 8)
    imgs = _images((4, 24, 24, 3), np.uint8)
    direct = E.extract_tiled(params, tl, imgs)
    np.testing.assert_allclose(jax.jit(E.extract_tiled)(params, tl, imgs), direct, **F32)
    with compile_log() as compiles:
        E.extract_tiled(params, tl, _images((4, 24, 24, 3), np.uint8, seed=3))
    assert compiles == []
    one = E.extract_tiled(params, tl, imgs[1])  # no batch axis
    np.testing.assert_allclose(one, direct[1], **F32)


@pytest.mark.parametrize(
    "tile, match",
    [
        (7, r"tile must be a positive int that divides the image size 64x64, got 7; allowed"),
        (0, r"tile must be .* got 0"),
        (8.0, r"tile must be .* got 8.0"),
    ],
)
def test_bad_tile_raises_clear_error(params, tile, match):
    with pytest.raises(ValueError, match=match):
        E.tiles(params, E.masks(params, 64, 64), 64, 64, tile)


def test_tiled_path_bad_input_raises_clear_error(params):
    m = E.masks(params, 64, 64)
    tl = E.tiles(params, m, 64, 64, 8)
    with pytest.raises(
        ValueError, match=r"tiles of 64 8x8 tiles do not cover images of size 32x32"
    ):
        E.extract_tiled(params, tl, np.zeros((2, 32, 32, 3), np.uint8))
    with pytest.raises(ValueError, match=r"4 channels.*C=3"):
        E.extract_tiled(params, tl, np.zeros((2, 64, 64, 4), np.uint8))
    with pytest.raises(ValueError, match=r"dtype float64.*allowed: uint8"):
        E.extract_tiled(params, tl, np.zeros((2, 64, 64, 3), np.float64))
    with pytest.raises(ValueError, match=r"masks have shape \(334, 1024\)"):
        E.tiles(params, E.masks(params, 32, 32), 64, 64, 8)


def test_no_recompile_on_second_call(params):
    m = E.masks(params, 24, 24)
    E.extract(params, m, _images((5, 24, 24, 3), np.uint8, seed=1))  # warm the cache
    with compile_log() as compiles:
        E.extract(params, m, _images((5, 24, 24, 3), np.uint8, seed=2))
    assert compiles == []
    with compile_log() as compiles:  # the check itself can fail: a new shape does compile
        E.extract(params, m, _images((6, 24, 24, 3), np.uint8, seed=2))
    assert compiles


def test_works_under_user_jit_and_vmap(params):
    m = E.masks(params, 16, 16)
    imgs = _images((4, 16, 16, 3), np.float32)
    direct = E.extract(params, m, imgs)
    jitted = jax.jit(E.extract)(params, m, imgs)
    vmapped = jax.vmap(E.extract, in_axes=(None, None, 0))(params, m, imgs)
    np.testing.assert_allclose(jitted, direct, **F32)
    np.testing.assert_allclose(vmapped, direct, **F32)


@pytest.mark.parametrize(
    "images, match",
    [
        (np.zeros((64, 64), np.uint8), r"rank >= 3.*\(64, 64\)"),
        (np.zeros((2, 64, 64, 4), np.uint8), r"4 channels.*C=3"),
        (np.zeros((2, 32, 32, 3), np.uint8), r"masks have shape \(334, 4096\).*\(334, 1024\)"),
        (np.zeros((2, 64, 64, 3), np.float64), r"dtype float64.*allowed: uint8"),
        (np.zeros((2, 64, 64, 3), np.int32), r"dtype int32.*allowed: uint8"),
    ],
)
def test_bad_input_raises_clear_error(params, images, match):
    m = E.masks(params, 64, 64)
    with pytest.raises(ValueError, match=match):
        E.extract(params, m, images)
    with pytest.raises(ValueError, match=match):
        E.extract_reference(params, m, images)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"num_fields": 0}, "num_fields and channels must be >= 1"),
        ({"num_fields": 3.5}, "num_fields must be a positive int"),
        ({"sigma_xy_range": (0.2, 0.1)}, "sigma_xy_range must satisfy"),
        ({"mu_z_range": (0.0, 2.0)}, "mu_z_range must satisfy"),
        ({"sigma_z": -1.0}, "sigma_z must be in"),
    ],
)
def test_bad_init_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        E.init(jax.random.key(0), **kwargs)


def test_bad_mask_size(params):
    with pytest.raises(ValueError, match="height must be a positive int"):
        E.masks(params, 0, 64)


def test_flax_module_matches_function():
    mod = E.VRBFN(height=32, width=32, num_fields=20, channels=3)
    imgs = _images((2, 32, 32, 3), np.uint8)
    variables = mod.init(jax.random.key(5), imgs)
    assert "params" not in variables  # nothing trainable
    rbf = E.RBFParams(*variables["constants"]["rbf"])
    m = E.masks(rbf, 32, 32)
    np.testing.assert_array_equal(variables["constants"]["masks"], m)
    np.testing.assert_allclose(mod.apply(variables, imgs), E.extract(rbf, m, imgs), atol=1e-7)


def test_helpers(params):
    centres, sizes = E.field_geometry(params, 64, 32)
    assert centres.shape == (334, 2) and sizes.shape == (334, 2)
    np.testing.assert_allclose(sizes[:, 0], np.asarray(params.sigma_xy[:, 0]) * 32, rtol=1e-6)
    fmap = E.field_map(params, 64, 32)
    assert fmap.shape == (64, 32) and float(fmap.max()) <= 1.0 and float(fmap.min()) >= 0.0
    m = E.masks(params, 64, 32)
    feats = E.extract(params, m, _images((64, 32, 3), np.uint8))
    amap = E.activation_map(m, feats, 64, 32)
    assert amap.shape == (64, 32, 3)
    # Each field paints its own activation at its peak pixel, unless a stronger field covers it.
    peak = np.asarray(m).argmax(axis=1)
    painted = np.asarray(amap).reshape(-1, 3)[peak]
    assert np.all(painted >= np.asarray(feats).reshape(334, 3) - 1e-6)
    with pytest.raises(ValueError, match="features must have shape"):
        E.activation_map(m, feats[:-1], 64, 32)


def test_a_pruned_extractor_gives_the_full_features_at_the_kept_indices():
    params = E.init(jax.random.key(3), num_fields=40, channels=3)
    m = E.masks(params, 32, 32)
    imgs = jnp.asarray(np.random.default_rng(0).integers(0, 256, (5, 32, 32, 3), np.uint8))
    kept = np.array([0, 3, 4, 17, 39])
    sub_p, sub_m = E.select(params, m, kept)
    full = E.extract(params, m, imgs)
    got = E.extract(sub_p, sub_m, imgs)
    assert got.shape == (5, 15)
    idx = E.feature_indices(kept, 3)
    assert idx.tolist()[:6] == [0, 1, 2, 9, 10, 11]
    np.testing.assert_allclose(got, full[:, idx], rtol=1e-6, atol=1e-7)
    with pytest.raises(ValueError, match="fields must be indices"):
        E.select(params, m, [40])


def test_the_features_gradient_in_each_parameter_matches_finite_differences():
    """What receptive fields that learn rest on: the features, masks included, differentiate
    through a field's centre and width and through its colour centre and width. In float64,
    central differences against autodiff, on fields wide enough to see several pixels."""
    rng = np.random.default_rng(0)
    images = jnp.asarray(rng.integers(0, 256, (2, 16, 16, 3), np.uint8))
    with jax.enable_x64(True):
        p = jax.tree.map(
            lambda x: jnp.asarray(x, jnp.float64), E.init(jax.random.key(0), num_fields=6)
        )
        p = p._replace(sigma_xy=jnp.full_like(p.sigma_xy, 0.12), sigma_z=p.sigma_z * 3.0)
        w = jnp.asarray(rng.normal(size=(2, 18)))

        def f(q):
            return jnp.sum(w * E.extract(q, E.masks(q, 16, 16), images))

        grads, h = jax.grad(f)(p), 1e-6
        for name, idx in (
            ("mu_xy", (2, 0)),
            ("sigma_xy", (3, 1)),
            ("mu_z", (1, 2)),
            ("sigma_z", (4, 0)),
        ):
            leaf = getattr(p, name)
            up = p._replace(**{name: leaf.at[idx].add(h)})
            down = p._replace(**{name: leaf.at[idx].add(-h)})
            fd = (f(up) - f(down)) / (2 * h)
            got = getattr(grads, name)[idx]
            assert abs(float(fd)) > 1e-6, name  # the check can fail: the slope is not zero
            np.testing.assert_allclose(got, fd, rtol=1e-5, err_msg=name)
