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
# # What a trained agent sees and uses
#
# Point this notebook at a trained run directory with the flags that `make exp` took, as a JSON
# list in `VRBFN_RUN_ARGS` (default: `["--env", "hgs", "--seed", "0"]`: `runs/hgs/vrbfn/seed0`).
# It shows frames from the project's own envs (HUD included, as the agent sees them), VRBFN's
# activation map over them, which fields the trained actor relies on, a short greedy episode as
# an animation with the action probabilities under it, and, for an `auto` run, the autoencoder's
# reconstructions (the paper's Figure 11). `VRBFN_NOTEBOOK_SMALL=1` (as `make test`) keeps it short.

# %%
import io
import json
import os

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
from IPython.display import Image, display
from matplotlib import animation

from experiments.train import parse
from vrbfn_jax import evaluate
from vrbfn_jax import extract as E
from vrbfn_jax.envs.vector import VectorEnv

SMALL = os.environ.get("VRBFN_NOTEBOOK_SMALL", "0") == "1"
ARGS = json.loads(os.environ.get("VRBFN_RUN_ARGS", '["--env", "hgs", "--seed", "0"]'))
cfg = parse(ARGS)
run = evaluate.load_trained(cfg)  # one line naming the problem if there is no finished run there
print(run.path, "|", cfg.env, "/", cfg.method, "/ seed", cfg.seed)


def show(fig):
    """Displays a figure as a PNG whatever the matplotlib backend, and closes it."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    display(Image(data=buf.getvalue()))


# %% [markdown]
# ## A greedy episode, as the agent sees it
#
# The agent's own frames (64x64, the HUD drawn), on a test seed, with the trained greedy policy.

# %%
MAX_STEPS = 24 if SMALL else 300
actor = run.agent.learner.networks.actor
acting = run.agent.acting  # the agent's jitted steps


frames, outputs = [], []
with VectorEnv(cfg.env, 1, 0, seed=[cfg.seed, 1, 6], env_kwargs=run.plan.env_kwargs) as venv:
    obs = venv.reset()
    for _ in range(MAX_STEPS):
        out = np.asarray(
            actor.apply(run.state.params.actor, acting.heads_input(run.state, run.fixed, obs))
        )[0]
        frames.append(obs[0])
        outputs.append(out)
        obs, _, term, trunc, _ = venv.step(
            np.asarray(acting.greedy_step(run.state, run.fixed, obs))
        )
        if term[0] or trunc[0]:
            break
frames, outputs = np.stack(frames), np.stack(outputs)
discrete = run.agent.learner.spec.kind == "discrete"
shown = jax.nn.softmax(outputs, axis=-1) if discrete else outputs
print(
    f"{len(frames)} steps; {'action probabilities' if discrete else 'action means'}: {shown.shape}"
)

# %%
fig, (ax_img, ax_bar) = plt.subplots(
    2, 1, figsize=(3.2, 4.6), gridspec_kw={"height_ratios": [3, 1]}
)
img = ax_img.imshow(frames[0])
ax_img.axis("off")
bars = ax_bar.bar(range(shown.shape[1]), shown[0])
ax_bar.set_ylim(0, 1 if discrete else max(1.0, float(np.abs(shown).max())))
ax_bar.set_xlabel("action")
fig.tight_layout()


def draw(t):
    img.set_data(frames[t])
    for b, v in zip(bars, shown[t], strict=True):
        b.set_height(v)
    ax_img.set_title(f"step {t}", fontsize=9)
    return [img, *bars]


gif = run.path / "greedy_episode.gif"
animation.FuncAnimation(fig, draw, frames=len(frames), interval=100).save(
    gif, writer=animation.PillowWriter(fps=10)
)
plt.close(fig)
display(Image(filename=str(gif)))

# %% [markdown]
# ## VRBFN: the activation map, and the fields the actor relies on
#
# The activation map paints each field's three colour activations with its own footprint. The
# actor's reliance on a field is shown two ways: the norm of its first-layer weights from that
# field's three features (what the trained weights can pass on at all), and the gradient of
# the chosen action's logit with respect to them, times the activation, on one frame (what it
# used there).

# %%
fields_of = run.agent.method.fields  # the VRBFN methods' fields as they stand, else None
if fields_of is not None:
    rbf = fields_of(run.state.params.trunk, run.fixed)
    h, w = frames.shape[1:3]
    masks = E.masks(rbf, h, w)
    kernel = np.asarray(run.state.params.actor["params"]["Dense_0"]["kernel"])  # [N*C, hidden]
    n = rbf.num_fields
    weight_norm = np.linalg.norm(kernel.reshape(n, -1), axis=1)
    t = len(frames) // 2
    feats = run.agent.acting.heads_input(run.state, run.fixed, jnp.asarray(frames[t : t + 1]))[0]
    chosen = int(np.argmax(outputs[t])) if discrete else 0

    def logit(f):
        return actor.apply(run.state.params.actor, f[None])[0, chosen]

    saliency = np.abs(np.asarray(jax.grad(logit)(feats) * feats)).reshape(n, -1).sum(axis=1)
    fig, axes = plt.subplots(1, 4, figsize=(13, 3.4))
    axes[0].imshow(frames[t])
    axes[0].set_title(f"frame (step {t})")
    axes[1].imshow(np.clip(E.activation_map(masks, feats, h, w), 0, 1))
    axes[1].set_title("activation map")
    for ax, value, title in (
        (axes[2], weight_norm, "weight norm per field"),
        (axes[3], saliency, "|gradient x activation|"),
    ):
        painted = E.activation_map(masks, jnp.asarray(value / value.max()), h, w)[..., 0]
        ax.imshow(painted, cmap="magma")
        ax.set_title(title)
    for ax in axes:
        ax.axis("off")
    fig.tight_layout()
    show(fig)
else:
    print(f"{cfg.method}: no receptive fields to draw")

# %% [markdown]
# ## The fields over training
#
# `fields.npz` keeps the run's fields as drawn and, for `vrbfn_learned`, after every 1/20 of
# the updates. Drawn over a frame of the task: each field's centre and one-sigma ellipse as
# drawn (white) and at the end (pink), an arrow from where each centre started to where it
# ended; then the snapshots as an animation, `fields_over_training.gif` in the run directory.
# Fixed VRBFN has one snapshot: its fields as drawn (pruned or redrawn, if the run asked).

# %%
from experiments.reports import figures  # noqa: E402
from vrbfn_jax import rundir  # noqa: E402

snaps = rundir.read_fields(run.path)
if snaps:
    ups = sorted(snaps)
    first, last = snaps[ups[0]], snaps[ups[-1]]
    fig, axes = plt.subplots(1, 3, figsize=(13, 4.4))
    figures.draw_fields(axes[0], frames[0], first, "w")
    axes[0].set_title("as drawn", fontsize=9)
    figures.draw_fields(axes[1], frames[0], last, "C6")
    axes[1].set_title(f"at update {ups[-1]}", fontsize=9)
    figures.draw_fields(axes[2], frames[0], last, "C6", start=first)
    axes[2].set_title("where each centre went", fontsize=9)
    fig.tight_layout()
    show(fig)
    if len(ups) > 1:
        fig, ax = plt.subplots(figsize=(4.6, 4.6))

        def draw_snapshot(i):
            ax.clear()
            figures.draw_fields(ax, frames[0], snaps[ups[i]], "C6")
            ax.set_title(f"update {ups[i]}", fontsize=9)

        gif = run.path / "fields_over_training.gif"
        animation.FuncAnimation(fig, draw_snapshot, frames=len(ups), interval=300).save(
            gif, writer=animation.PillowWriter(fps=3)
        )
        plt.close(fig)
        display(Image(filename=str(gif)))
else:
    print(f"{cfg.method}: no fields.npz in {run.path}")

# %% [markdown]
# ## `auto`: the autoencoder's reconstructions (Figure 11)

# %%
if cfg.method == "auto":
    from vrbfn_jax import kept, pretrain

    model = pretrain._model(cfg)
    # The autoencoder its agent file names (kept in the cache by its sha256), else the cache's.
    params = pretrain.load(cfg, kept.metadata(run.path).get("fixed"))
    pick = frames[:: max(1, len(frames) // 6)][:6]
    recon = np.clip(np.asarray(model.apply(params, jnp.asarray(pick))), 0, 1)
    fig, axes = plt.subplots(2, len(pick), figsize=(1.7 * len(pick), 3.6), squeeze=False)
    for i in range(len(pick)):
        axes[0, i].imshow(pick[i])
        axes[1, i].imshow(recon[i])
        axes[0, i].axis("off")
        axes[1, i].axis("off")
    axes[0, 0].set_title("frames", loc="left", fontsize=9)
    axes[1, 0].set_title("reconstructions", loc="left", fontsize=9)
    show(fig)
else:
    print(f"{cfg.method}: no autoencoder (give an auto run for Figure 11)")
