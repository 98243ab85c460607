# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#       format_version: '1.3'
#       jupytext_version: 1.19.7
#   kernelspec:
#     display_name: Python 3 (ipykernel)
#     language: python
#     name: python3
# ---

# %% [markdown]
# # VRBFN activation maps on ViZDoom frames
#
# This notebook looks at what the Visual Radial Basis Function Network extractor
# (`vrbfn_jax.extract`, Eq. 1 and 2 of Hautot et al., 2023) sees in the three ViZDoom scenarios:
# the random receptive fields, the 1002 activations, how they move between frames, how sparse they
# are (the paper's Table 5), and how little they change when the image is resized (Table 4).
#
# Set `VRBFN_NOTEBOOK_SMALL=1` for a quick run (fewer frames); `make test` does that.

# %%
import os

import jax
import jax.numpy as jnp
import matplotlib
import matplotlib.pyplot as plt
import numpy as np
import vizdoom as vzd

from vrbfn_jax import extract as E

SMALL = os.environ.get("VRBFN_NOTEBOOK_SMALL", "0") == "1"
NUM_FRAMES = 40 if SMALL else 1000
SCENARIOS = ["defend_the_center", "health_gathering_supreme", "my_way_home"]


# %% [markdown]
# ## Real frames, grabbed with `vizdoom` directly
#
# 160x120 RGB24 rendering, random actions with frame skip 4, as in the paper; resized to 64x64
# with bilinear interpolation.


# %%
def grab_frames(scenario: str, n: int, seed: int = 0) -> np.ndarray:
    """n frames uint8[n, 120, 160, 3] from a headless game driven by random actions."""
    game = vzd.DoomGame()
    game.load_config(os.path.join(vzd.scenarios_path, f"{scenario}.cfg"))
    game.set_window_visible(False)
    game.set_screen_format(vzd.ScreenFormat.RGB24)
    game.set_screen_resolution(vzd.ScreenResolution.RES_160X120)
    game.set_seed(seed)
    game.init()
    rng = np.random.default_rng(seed)
    buttons = len(game.get_available_buttons())
    frames = []
    game.new_episode()
    while len(frames) < n:
        if game.is_episode_finished():
            game.new_episode()
        frames.append(game.get_state().screen_buffer.copy())
        action = [0] * buttons
        action[rng.integers(buttons)] = 1
        game.make_action(action, 4)
    game.close()
    return np.stack(frames)


def resize(frames: np.ndarray, size: int) -> np.ndarray:
    """Bilinear resize of uint8[..., H, W, 3] frames to [..., size, size, 3], as float in [0, 1]."""
    x = jnp.asarray(frames, jnp.float32) / 255.0
    shape = (*x.shape[:-3], size, size, x.shape[-1])
    return np.asarray(jnp.clip(jax.image.resize(x, shape, "bilinear"), 0.0, 1.0))


raw = {s: grab_frames(s, NUM_FRAMES) for s in SCENARIOS}
frames64 = {s: resize(f, 64) for s, f in raw.items()}

fig, axes = plt.subplots(1, 3, figsize=(12, 3.2))
for ax, s in zip(axes, SCENARIOS, strict=True):
    ax.imshow(frames64[s][NUM_FRAMES // 2])
    ax.set_title(s)
    ax.axis("off")
plt.show()

# %% [markdown]
# ## The receptive fields
#
# 334 fields x 3 colour RBFs = 1002 features (the paper's 1002 neurons; see `extract.init`).
# Each circle is one field, of radius one standard deviation, over a frame.

# %%
params = E.init(jax.random.key(0), num_fields=334, channels=3)
masks64 = E.masks(params, 64, 64)
centres, sizes = E.field_geometry(params, 64, 64)

fig, axes = plt.subplots(1, 2, figsize=(9, 4.5))
axes[0].imshow(frames64["health_gathering_supreme"][NUM_FRAMES // 2])
for (cx, cy), (sx, sy) in zip(centres, sizes, strict=True):
    axes[0].add_patch(
        matplotlib.patches.Ellipse((cx, cy), 2 * sx, 2 * sy, fill=False, lw=0.5, color="yellow")
    )
axes[0].set_title("fields over a frame (1 sigma)")
axes[1].imshow(E.field_map(params, 64, 64), cmap="magma")
axes[1].set_title("field_map: max_i G_i")
for ax in axes:
    ax.axis("off")
plt.show()

# %% [markdown]
# ## The 1002 activations: as a map on the image plane and as a histogram

# %%
feats = {s: np.asarray(E.extract(params, masks64, frames64[s])) for s in SCENARIOS}

fig, axes = plt.subplots(2, 3, figsize=(12, 6.5))
for col, s in enumerate(SCENARIOS):
    f = feats[s][NUM_FRAMES // 2]
    axes[0, col].imshow(E.activation_map(masks64, jnp.asarray(f), 64, 64))
    axes[0, col].set_title(f"{s}: activation map")
    axes[0, col].axis("off")
    axes[1, col].hist(f, bins=50)
    axes[1, col].set_xlabel("activation h")
    axes[1, col].set_yscale("log")
plt.tight_layout()
plt.show()

# %% [markdown]
# ## Between two consecutive frames
#
# The extractor is local: a small change in the scene moves few activations.

# %%
s = "defend_the_center"
t = NUM_FRAMES // 2
delta = feats[s][t + 1] - feats[s][t]
fig, axes = plt.subplots(1, 3, figsize=(12, 3.5))
axes[0].imshow(frames64[s][t])
axes[0].set_title("frame t")
axes[1].imshow(frames64[s][t + 1])
axes[1].set_title("frame t+1")
axes[2].stem(delta, markerfmt=" ")
axes[2].set_title("h(t+1) - h(t)")
for ax in axes[:2]:
    ax.axis("off")
plt.show()
print(f"features that moved by more than 0.05: {(np.abs(delta) > 0.05).mean():.1%}")

# %% [markdown]
# ## Sparsity: the share of near-zero activations
#
# As in the paper's Table 5: a neuron is inactive for threshold tau if its activation stays below
# tau on every frame. (Paper, 1000 random frames: DTC 36/51/60 %, HGS 42/52/57 %,
# MWH 13/21/26 % for tau = 0.01/0.1/0.2.)

# %%
taus = [0.01, 0.1, 0.2]
print(f"{len(raw[SCENARIOS[0]])} frames per scenario")
print(f"{'scenario':<26}" + "".join(f"tau={t:<8}" for t in taus) + "  mean share h<0.01")
for s in SCENARIOS:
    peak = feats[s].max(axis=0)
    inactive = [(peak < t).mean() for t in taus]
    print(
        f"{s:<26}" + "".join(f"{v:<12.1%}" for v in inactive) + f"  {(feats[s] < 0.01).mean():.1%}"
    )

# %% [markdown]
# ## Robustness to resolution: the same frame at 64x64 and 256x256
#
# Pixel-centre coordinates make a field cover the same part of the scene at every size, so the
# features of the two resizings should nearly agree.

# %%
masks256 = E.masks(params, 256, 256)
frame = raw["my_way_home"][NUM_FRAMES // 2]
img64, img256 = resize(frame, 64), resize(frame, 256)
f64 = np.asarray(E.extract(params, masks64, img64))
f256 = np.asarray(E.extract(params, masks256, img256))
fig, axes = plt.subplots(1, 3, figsize=(12, 3.5))
axes[0].imshow(img64)
axes[0].set_title("64x64")
axes[1].imshow(img256)
axes[1].set_title("256x256")
axes[2].scatter(f64, f256, s=3)
axes[2].plot([0, 1], [0, 1], "k--", lw=0.5)
axes[2].set_xlabel("features at 64x64")
axes[2].set_ylabel("features at 256x256")
for ax in axes[:2]:
    ax.axis("off")
plt.show()
print(f"image MSE (256 downsampled to 64 vs 64): {np.mean((resize(img256, 64) - img64) ** 2):.5f}")
print(f"feature MSE 64 vs 256: {np.mean((f64 - f256) ** 2):.5f}")
