"""The agent: what turns frames into actions, and the registry from a config to it.

Place in the data flow: frames (from the envs, through ``bridge``) -> **the method's features**
-> PPO's heads (``ppo``) -> actions. Both the host loop (``train``) and the actor processes
(``rollout``) build their agent here; nothing here imports either.

A :class:`Method` (the paper's section 5) is one clear switch between two kinds:

- **frozen** (vrbfn, auto, cnn_rdm, resnet): ``features(fixed, frames) -> float32[..., F]`` runs
  once per env step; the rollout stores features and the update never touches ``fixed`` (it
  sits beside the train state and in the checkpoint, never in the optimiser);
- **trainable** (cnn, cnn_auto, vrbfn_learned): ``features`` is the identity, the rollout stores
  the uint8 frames, and ``trunk`` (a Flax module ``frames -> (latent, aux_loss)``) is trained
  with the heads by the PPO loss plus ``aux_coef`` times its auxiliary (reconstruction) loss.
  vrbfn_learned's trunk is VRBFN itself (``extract.LearnedVRBFN``), at a learning rate of its
  own (``trunk_lr``), drawn as its ``vrbfn`` twin of the same seed.

``init(key, obs_shape)`` gives a :class:`Drawn`: the frozen params, and for a trunk that starts
from the extractor's draw its initial params (else the trunk's own init from the heads' key).

``random`` takes uniform random actions and has no agent: the host loop handles it alone.

Every key derives from the PPO seed (:func:`keys`): the extractor's draw, the heads' init and
the loop key, from which each env step's action key is ``fold_in(fold_in(loop, 0), step)``.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from vrbfn_jax import cnn, dark, extract, ppo
from vrbfn_jax import networks as nets

# The paper's trainable-parameter counts (section 5), for the log line and the README.
PAPER_PARAMS = {
    "vrbfn": "257k",
    "cnn": "142k",
    "cnn_auto": "209k",
    "auto": "131k",
    "cnn_rdm": "148k",
    "resnet": "131k",
    "vrbfn_learned": "none (not in the paper)",
}


class Drawn(NamedTuple):
    """What a method's ``init`` draws from the extractor's key.

    Attributes:
      fixed: the frozen extractor's params (``{}`` if none).
      trunk: the trainable trunk's initial params when they come from this draw (None: the
        trunk's own init, from the heads' key).
      report: what the run's ``fields.json`` records about the draw (dark fields pruned or
        redrawn), or None.
    """

    fixed: dict
    trunk: dict | None = None
    report: dict | None = None


class Method(NamedTuple):
    """How one method extracts features.

    Attributes:
      name: the METHOD name.
      init: ``(key, obs_shape) -> Drawn``.
      features: ``(fixed, frames uint8[..., H, W, C]) -> inputs``: float32[..., F] features
        (frozen), or the frames themselves (trainable).
      trunk: the trainable encoder, or None for a frozen method.
      aux_coef: weight of the trunk's auxiliary loss in the PPO loss.
      trunk_lr: the trunk's own Adam learning rate, its gradient out of the heads' clipping;
        None: trained with the heads, at theirs.
      fields: ``(trunk params, fixed) -> RBFParams``, the receptive fields as they stand (the
        VRBFN methods), or None.
      keep: ``(fixed) -> (arrays, meta)``, what a kept agent file holds of the frozen params
        (nested dicts of arrays, and JSON-able metadata); default: all of them.
      restore: ``(arrays, meta, obs_shape) -> fixed``, the frozen params again from those.
      acting_trunk: ``(trunk params) -> trunk params``, the part that acting reads (CNNauto:
        the encoder's, not the decoder's); default: all of it.
    """

    name: str
    init: Callable
    features: Callable
    trunk: nn.Module | None = None
    aux_coef: float = 0.0
    trunk_lr: float | None = None
    fields: Callable | None = None
    keep: Callable = lambda fixed: (fixed, {})
    restore: Callable = lambda arrays, meta, obs_shape: arrays
    acting_trunk: Callable = lambda trunk: trunk


def input_spec(method: Method, fixed, obs_shape) -> jax.ShapeDtypeStruct:
    """What the buffer holds per env step: ``features`` of one frame, by shape inference."""
    one = jax.ShapeDtypeStruct((1, *obs_shape), jnp.uint8)
    out = jax.eval_shape(method.features, fixed, one)
    return jax.ShapeDtypeStruct(out.shape[1:], out.dtype)


def _identity(fixed, frames):
    return frames


def _field_draw(cfg, frames: Callable[[], np.ndarray] | None) -> Callable:
    """``(key, channels) -> Settled``: the run's fields, drawn, then pruned or with the dark
    redrawn (``vrbfn_jax.dark``) on ``frames()`` when ``cfg`` asks."""

    def draw(key, channels):
        return extract.init(
            key,
            cfg.num_fields,
            channels,
            sigma_xy_range=(cfg.sigma_xy_min, cfg.sigma_xy_max),
            sigma_z=cfg.sigma_z,
        )

    def settled(key, channels) -> dark.Settled:
        rbf = draw(key, channels)
        if not (cfg.prune or cfg.regenerate):
            return dark.Settled(rbf, None)
        if frames is None:
            raise ValueError("pruning or redrawing dark fields needs frames to measure them on")
        if cfg.prune:
            return dark.prune(rbf, frames(), cfg.prune)
        return dark.regenerate(rbf, frames(), cfg.regenerate, lambda k: draw(k, channels), key)

    return settled


def vrbfn(cfg, frames: Callable[[], np.ndarray] | None = None) -> Method:
    """The VRBFN extractor with the run's :class:`~vrbfn_jax.config.VRBFNConfig`; ``frames()``
    gives the frames on which dark fields are found (for ``prune`` and ``regenerate``)."""
    draw = _field_draw(cfg, frames)

    def settle(rbf: extract.RBFParams, obs_shape: tuple[int, int, int]) -> dict:
        """The fixed params of fields ``rbf``: with their masks (and tiles) at the frame size."""
        h, w, _ = obs_shape
        m = extract.masks(rbf, h, w)
        if cfg.tile:
            return {"rbf": rbf, "masks": m, "tiles": extract.tiles(rbf, m, h, w, cfg.tile)}
        return {"rbf": rbf, "masks": m}

    def init(key: jax.Array, obs_shape: tuple[int, int, int]) -> Drawn:
        rbf, report = draw(key, obs_shape[-1])
        return Drawn(settle(rbf, obs_shape), report=report)

    def features(fixed: dict, frames: jax.Array) -> jax.Array:
        if "tiles" in fixed:
            return extract.extract_tiled(fixed["rbf"], fixed["tiles"], frames)
        return extract.extract(fixed["rbf"], fixed["masks"], frames)

    # The fields alone are kept (1002 x 2 x 5 floats); their masks, 16 MB, follow from them.
    def keep(fixed: dict) -> tuple[dict, dict]:
        return {"rbf": fixed["rbf"]._asdict()}, {}

    def restore(arrays: dict, meta: dict, obs_shape) -> dict:
        rbf = extract.RBFParams(**{k: jnp.asarray(v) for k, v in arrays["rbf"].items()})
        return settle(rbf, obs_shape)

    return Method(
        "vrbfn",
        init,
        features,
        fields=lambda trunk, fixed: fixed["rbf"],
        keep=keep,
        restore=restore,
    )


def vrbfn_learned(cfg, frames: Callable[[], np.ndarray] | None = None) -> Method:
    """VRBFN whose fields PPO trains at ``cfg.lr``, from the draw of ``vrbfn`` of the same seed
    (pruned or redrawn alike)."""
    draw = _field_draw(cfg, frames)
    trunk = extract.LearnedVRBFN(cfg.num_fields, (cfg.sigma_xy_min, cfg.sigma_xy_max), cfg.sigma_z)

    def init(key: jax.Array, obs_shape: tuple[int, int, int]) -> Drawn:
        rbf, report = draw(key, obs_shape[-1])
        return Drawn({}, {"params": {"fields": extract.to_free(rbf)}}, report)

    def fields(trunk_params: dict, fixed: dict) -> extract.RBFParams:
        return extract.from_free(trunk_params["params"]["fields"])

    return Method("vrbfn_learned", init, _identity, trunk, 0.0, cfg.lr, fields)


def cnn_rdm(std: float) -> Method:
    """The CNN's layers with every weight drawn from N(0, std) (paper: 0.1), never trained."""
    enc = cnn.Encoder(relu_out=True, kernel_init=nn.initializers.normal(std))

    def init(key, obs_shape):
        return Drawn(enc.init(key, jnp.zeros((1, *obs_shape), jnp.uint8)))

    return Method("cnn_rdm", init, enc.apply)


def cnn_trainable(name: str, recon_coef: float, obs_size: int) -> Method:
    """cnn (the encoder trained end to end) or cnn_auto (plus a decoder and its MSE)."""
    side = cnn.latent_side(obs_size)
    if name == "cnn_auto":
        encoder = lambda p: {"params": {"encoder": p["params"]["encoder"]}}  # noqa: E731
        trunk = cnn.ConvAuto(side)
        return Method(name, _drawn_nothing, _identity, trunk, recon_coef, acting_trunk=encoder)
    return Method(name, _drawn_nothing, _identity, cnn.ConvTrunk(), recon_coef)


def _drawn_nothing(key, obs_shape) -> Drawn:
    return Drawn({})


def auto(
    load: Callable[..., dict],
    latent: int,
    obs_size: int,
    names: Callable[[], dict] | None = None,
) -> Method:
    """The pre-trained autoencoder's ``latent``-d code, frozen. ``load(meta=None)`` gives its
    params (those of the pretraining cache that ``meta``, from ``names()``, names)."""
    ae = cnn.AutoEncoder(latent, cnn.latent_side(obs_size))

    def features(fixed, frames):
        return ae.apply(fixed, frames, method=cnn.AutoEncoder.encode)

    # The autoencoder is kept once, in its pretraining cache, which the agent file names.
    def keep(fixed):
        return {}, (names() if names is not None else {})

    return Method(
        "auto",
        lambda key, obs_shape: Drawn(load()),
        features,
        keep=keep,
        restore=lambda arrays, meta, obs_shape: load(meta),
    )


def resnet_method(load: Callable[[], dict]) -> Method:
    """torchvision's ResNet18 with the user's ImageNet weights, frozen: 512 pooled features
    (the user's weights file, not the agent file, holds them)."""
    from vrbfn_jax import resnet

    return Method(
        "resnet",
        lambda key, obs_shape: Drawn(load()),
        resnet.features,
        keep=lambda fixed: ({}, {}),
        restore=lambda arrays, meta, obs_shape: load(),
    )


def make_method(cfg, frames: Callable[[], np.ndarray] | None = None) -> Method:
    """The registry: the :class:`Method` of a :class:`~vrbfn_jax.config.TrainConfig` (not
    ``random``). ``frames()``: the frames that dark fields are found on (``--vrbfn.prune``,
    ``--vrbfn.regenerate``), gathered only when the extractor is drawn."""
    name = cfg.method
    if name == "vrbfn":
        return vrbfn(cfg.vrbfn, frames)
    if name == "vrbfn_learned":
        return vrbfn_learned(cfg.vrbfn, frames)
    if name == "cnn_rdm":
        return cnn_rdm(cfg.cnn.rdm_std)
    if name in ("cnn", "cnn_auto"):
        return cnn_trainable(name, cfg.cnn.recon_coef, cfg.obs_size)
    if name == "auto":
        from vrbfn_jax import pretrain  # loaded only when the extractor is drawn (init)

        return auto(
            lambda meta=None: pretrain.load(cfg, meta),
            cfg.auto.latent,
            cfg.obs_size,
            names=lambda: pretrain.names(cfg),
        )
    if name == "resnet":
        from vrbfn_jax import resnet

        return resnet_method(lambda: resnet.load(cfg.resnet.weights_path()))
    raise ValueError(f"no extractor for method {name!r}")


# ----------------------------------------------------------------------------------------------
# The agent: a method, a learner, and their jitted steps


def keys(seed: int) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The extractor's, the heads' init and the loop key of PPO seed ``seed``."""
    k_enc, k_init, k_loop = jax.random.split(jax.random.key(seed), 3)
    return k_enc, k_init, k_loop


class Acting(NamedTuple):
    """The agent's jitted steps on frames uint8[B, H, W, C], for acting and for evaluation.

    Attributes:
      inputs: shape and dtype of the heads' input per frame (features, or the frame itself).
      actions: shape and dtype of one action.
      prepare: ``(state) -> state``, what the steps below read, once per rollout or evaluation
        (``ppo.acting_state``); they take an unprepared state too, only slower.
      policy_step: ``(state, fixed, frames, key, step) -> (action, log_prob, value, inputs)``,
        the action sampled with key ``fold_in(key, step)``.
      sample_step: ``(state, fixed, frames, key, step) -> action``, that action from the actor
        alone (the sampled evaluation; a kept agent has no critic).
      value_of: ``(state, fixed, frames) -> value f32[B]``.
      greedy_step: ``(state, fixed, frames) -> action``, the most probable one.
      heads_input: ``(state, fixed, frames) -> f32[B, F]``, what the heads read (the studies).
    """

    inputs: jax.ShapeDtypeStruct
    actions: jax.ShapeDtypeStruct
    prepare: Callable
    policy_step: Callable
    sample_step: Callable
    value_of: Callable
    greedy_step: Callable
    heads_input: Callable


def _policy_step(method, learner, state, fixed, frames, key, step):
    x = method.features(fixed, frames)
    action, log_prob, value = learner.act(state, x, jax.random.fold_in(key, step))
    return action, log_prob, value, x


def _sample_step(method, learner, state, fixed, frames, key, step):
    x = method.features(fixed, frames)
    return learner.act_sampled(state, x, jax.random.fold_in(key, step))


def _value_of(method, learner, state, fixed, frames):
    return learner.value(state, method.features(fixed, frames))


def _greedy_step(method, learner, state, fixed, frames):
    return learner.act_greedy(state, method.features(fixed, frames))


def _heads_input(method, learner, state, fixed, frames):
    return learner.embed(state, method.features(fixed, frames))


def acting(method: Method, learner: ppo.Learner, fixed, obs_shape) -> Acting:
    """The jitted steps of ``method`` and ``learner`` (``fixed``: the frozen extractor's params,
    whose shapes the inputs' follow)."""
    bind = lambda f: jax.jit(functools.partial(f, method, learner))  # noqa: E731
    spec = learner.spec
    action = (
        jax.ShapeDtypeStruct((), np.dtype(np.int32))
        if spec.kind == "discrete"
        else jax.ShapeDtypeStruct((spec.n,), np.dtype(np.float32))
    )
    return Acting(
        inputs=input_spec(method, fixed, obs_shape),
        actions=action,
        prepare=functools.partial(learner.acting_state, obs_shape=tuple(obs_shape)),
        policy_step=bind(_policy_step),
        sample_step=bind(_sample_step),
        value_of=bind(_value_of),
        greedy_step=bind(_greedy_step),
        heads_input=bind(_heads_input),
    )


class Agent(NamedTuple):
    """One run's agent, built from its plan.

    Attributes:
      method: the :class:`Method` (what the rollout stores, what trains).
      learner: PPO's functions.
      fixed: the frozen extractor's params (``{}`` for a trainable method).
      state: the initial :class:`~vrbfn_jax.ppo.TrainState`.
      key: the loop key (actions, updates, evaluation).
      acting: the jitted steps (:class:`Acting`).
      report: what the draw found (:class:`Drawn`), for ``fields.json``; None if nothing.
    """

    method: Method
    learner: ppo.Learner
    fixed: dict
    state: ppo.TrainState
    key: jax.Array
    acting: Acting
    report: dict | None = None


def _method_and_learner(plan) -> tuple[Method, ppo.Learner]:
    cfg = plan.cfg
    method = make_method(cfg, lambda: dark.training_frames(plan))
    spec = nets.ActionSpec.of(plan.action_space)
    learner = ppo.make_learner(
        cfg.ppo,
        spec,
        plan.num_updates,
        trunk=method.trunk,
        aux_coef=method.aux_coef,
        trunk_lr=method.trunk_lr,
    )
    return method, learner


def build(plan) -> Agent:
    """The agent of a :class:`~vrbfn_jax.config.Plan`: its method, learner, the extractor drawn
    (dark fields pruned or redrawn on training frames, if asked) and the heads initialised from
    the plan's seed."""
    method, learner = _method_and_learner(plan)
    k_enc, k_init, k_loop = keys(plan.cfg.seed)
    drawn = method.init(k_enc, plan.obs_shape)
    steps = acting(method, learner, drawn.fixed, plan.obs_shape)
    state = learner.init(k_init, steps.inputs.shape, steps.inputs.dtype, drawn.trunk)
    return Agent(method, learner, drawn.fixed, state, k_loop, steps, drawn.report)


def assemble(plan, fixed, state: ppo.TrainState) -> Agent:
    """The agent of ``plan`` around given ``fixed`` params and ``state`` (a kept agent's, say:
    ``vrbfn_jax.kept``), without drawing the extractor or initialising the heads."""
    method, learner = _method_and_learner(plan)
    steps = acting(method, learner, fixed, plan.obs_shape)
    return Agent(method, learner, fixed, state, keys(plan.cfg.seed)[2], steps)


def acting_of(plan, fixed) -> Acting:
    """What an actor process needs to act: the jitted steps of ``plan``'s agent for the given
    ``fixed`` params, without drawing the extractor or initialising the heads."""
    method, learner = _method_and_learner(plan)
    return acting(method, learner, fixed, plan.obs_shape)


def trainable_params(state: ppo.TrainState) -> dict[str, int]:
    """Trainable parameter counts: actor, critic and trunk (the trained encoder, if any)."""
    p = state.params
    return {
        "actor": nets.param_count(p.actor),
        "critic": nets.param_count(p.critic),
        "trunk": nets.param_count(p.trunk),
    }
