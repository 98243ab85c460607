"""PPO (Schulman et al. 2017, clipped objective): the train state and the update, pure functions.

Place in the data flow: the agent (``vrbfn_jax.agent``) acts with :func:`act` once per env step
and the rollout fills a :class:`Batch` of ``[T, B]`` arrays; :func:`update` then runs GAE and
``epochs x minibatches`` Adam steps on the loss of ``vrbfn_jax.losses`` under ``lax.scan``, as
one compiled program. :class:`TrainState` holds one :class:`Params` pytree (actor, critic and a
trainable encoder's trunk) that the optimiser sees as it is. Everything fixed (VRBFN masks,
frozen encoders) stays outside it: their features arrive extracted. A *trainable* encoder (the
paper's CNN and CNNauto) is the ``trunk``, a Flax module ``obs -> (latent, aux_loss)``, and
``obs`` are then frames.

Every function here is module-level and takes the learner's static :class:`Parts` first;
:func:`make_learner` only binds a config to them (and jits them):

    learner = make_learner(PPOConfig(), ActionSpec("discrete", 4), num_updates=1000)
    state   = learner.init(key, obs_shape=(1002,))
    action, log_prob, value = learner.act(state, features, key)     # features: f32[B, 1002]
    state, metrics = learner.update(state, batch, key)
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import NamedTuple

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import optax

from vrbfn_jax import losses
from vrbfn_jax import networks as nets
from vrbfn_jax.networks import ActionSpec


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """PPO hyperparameters. The paper gives none; these are the usual pixel-PPO defaults."""

    lr: float = 2.5e-4
    """Adam learning rate (CleanRL's and the PPO paper's Atari value)."""
    anneal_lr: bool = True
    """Anneal the learning rate linearly to 0 over training (PPO paper, Atari)."""
    gamma: float = 0.99
    """Discount factor (PPO paper)."""
    gae_lambda: float = 0.95
    """GAE lambda (PPO paper)."""
    clip_eps: float = 0.2
    """Clipping range of the probability ratio (PPO paper, Atari 0.1 annealed; 0.2 in CleanRL)."""
    epochs: int = 4
    """Passes over each rollout (CleanRL Atari)."""
    num_minibatches: int = 4
    """Minibatches per pass (CleanRL Atari)."""
    ent_coef: float = 0.01
    """Entropy bonus coefficient (PPO paper, Atari)."""
    vf_coef: float = 0.5
    """Value-loss coefficient (CleanRL; the PPO paper uses 1 with a shared trunk)."""
    max_grad_norm: float = 0.5
    """Global-norm gradient clipping over actor and critic together (OpenAI baselines), with a
    trainable encoder's gradient when it trains at their rate (one of its own is left out)."""
    clip_value: bool = False
    """Clip the value update like the policy (baselines' trick; off: Andrychowicz et al. 2021)."""
    norm_adv: bool = True
    """Normalise advantages per minibatch (baselines, CleanRL)."""
    adam_eps: float = 1e-5
    """Adam epsilon (baselines, CleanRL; optax's default 1e-8 is less stable here)."""
    hidden: int = 128
    """Hidden units of each of the two separate heads (fits the paper's 257k parameters)."""
    activation: str = "tanh"
    """Hidden activation of the heads: tanh (CleanRL's MLP PPO) or relu."""
    std_start: float = 1.0
    """Continuous actions: Gaussian standard deviation at the first update (paper: decreasing)."""
    std_end: float = 0.1
    """Continuous actions: standard deviation at the last update, reached linearly."""

    def __post_init__(self):
        checks = {
            "lr": self.lr > 0,
            "gamma": 0 <= self.gamma <= 1,
            "gae_lambda": 0 <= self.gae_lambda <= 1,
            "clip_eps": self.clip_eps > 0,
            "epochs": self.epochs >= 1,
            "num_minibatches": self.num_minibatches >= 1,
            "max_grad_norm": self.max_grad_norm > 0,
            "hidden": self.hidden >= 1,
            "std_start": self.std_start > 0,
            "std_end": self.std_end > 0,
        }
        bad = [k for k, ok in checks.items() if not ok]
        if bad:
            raise ValueError(
                "invalid PPOConfig: " + ", ".join(f"{k}={getattr(self, k)!r}" for k in bad)
            )
        if self.activation not in nets.ACTIVATIONS:
            raise ValueError(
                f"invalid PPOConfig: activation={self.activation!r}; "
                f"allowed: {sorted(nets.ACTIVATIONS)}"
            )


@flax.struct.dataclass
class Params:
    """Everything the optimiser trains, as one pytree.

    Attributes:
      actor, critic: Flax params of the two heads.
      trunk: the trainable encoder's Flax params; ``{}`` when the features arrive extracted.
    """

    actor: dict
    critic: dict
    trunk: dict = flax.struct.field(default_factory=dict)


@flax.struct.dataclass
class TrainState:
    """Everything that training changes. Fixed model parts live beside it, never in here.

    Attributes:
      params: the :class:`Params`.
      opt_state: the optax state over ``params``.
      update_step: int32[], updates done so far (drives the lr and std schedules).
      env_steps: int32[], environment steps consumed so far.
    """

    params: Params
    opt_state: optax.OptState
    update_step: jax.Array
    env_steps: jax.Array


def for_acting(state: TrainState) -> TrainState:
    """``state`` without the optimiser's, which is most of its leaves: all that acting reads.
    Each jitted acting call flattens its state, and an actor process is sent it per rollout."""
    return state.replace(opt_state=())


def upgrade_layout(raw: dict) -> dict:
    """A checkpointed train state of the layout before :class:`Params` (``actor_params``,
    ``critic_params``, ``trunk_params`` beside the optimiser's state), as nested dicts, in this
    one's names; a state of this layout is returned as it is. The optimiser's state needs no
    change: it was kept over a dict of the same names."""
    if "params" in raw:
        return raw
    params = {"actor": raw["actor_params"], "critic": raw["critic_params"]}
    params["trunk"] = raw.get("trunk_params") or {}
    keep = ("opt_state", "update_step", "env_steps")
    return {"params": params, **{k: raw[k] for k in keep}}


@flax.struct.dataclass
class Batch:
    """One rollout of T steps from B envs. ``obs`` are what the heads' input is computed from.

    Attributes:
      obs: float32[T, B, F] features, or uint8[T, B, H, W, C] frames for a learner with a trunk.
      actions: int32[T, B] (discrete) or float32[T, B, n] (continuous).
      log_probs: float32[T, B], log pi_old(a_t | s_t).
      values: float32[T, B], V_old(s_t).
      rewards: float32[T, B], r_t.
      next_values: float32[T, B], V(s_{t+1}); on a truncated step, V of the real final obs.
      terminated: bool[T, B], the episode ended in a terminal state at t (death, goal).
      truncated: bool[T, B], the episode was cut at t by a time limit (bootstraps).
    """

    obs: jax.Array
    actions: jax.Array
    log_probs: jax.Array
    values: jax.Array
    rewards: jax.Array
    next_values: jax.Array
    terminated: jax.Array
    truncated: jax.Array


METRIC_NAMES = (
    "loss",
    "policy_loss",
    "value_loss",
    "entropy",
    "approx_kl",
    "clip_frac",
    "grad_norm",
    "lr",
    "std",
    "recon_loss",
    "nonfinite",
)


class Parts(NamedTuple):
    """What every function of the learner is bound to: fixed for one run.

    Attributes:
      config: the :class:`PPOConfig`.
      spec: the action space.
      networks: the two heads.
      trunk: the trainable encoder, or None.
      num_updates: the length of the lr and std schedules.
      trunk_lr: the trunk's own Adam learning rate, or None (the trunk goes with the heads).
      tx: the optimiser (global-norm clipping, then Adam on the lr schedule; with ``trunk_lr``,
        the trunk by its own Adam, outside the clipping).
      lr: ``(optimiser step) -> lr``.
      loss: :func:`vrbfn_jax.losses.ppo_loss` with its settings bound.
    """

    config: PPOConfig
    spec: ActionSpec
    networks: nets.Networks
    trunk: nn.Module | None
    num_updates: int
    trunk_lr: float | None
    tx: optax.GradientTransformation
    lr: Callable
    loss: Callable


def std_at(parts: Parts, update_step: jax.Array) -> jax.Array:
    """The Gaussian's std at ``update_step``: linear from ``std_start`` to ``std_end``."""
    cfg = parts.config
    frac = jnp.clip(update_step / max(parts.num_updates - 1, 1), 0.0, 1.0)
    return jnp.float32(cfg.std_start) + frac * jnp.float32(cfg.std_end - cfg.std_start)


def init(
    parts: Parts,
    key: jax.Array,
    obs_shape: tuple[int, ...],
    obs_dtype=jnp.float32,
    trunk_params: dict | None = None,
):
    """A fresh :class:`TrainState` for inputs ``obs_dtype[B, *obs_shape]``; the trunk starts
    from ``trunk_params`` if given, else from its own init with a key from ``key``."""
    k_a, k_c = jax.random.split(key)
    dummy = jnp.zeros((1, *obs_shape), obs_dtype)
    if parts.trunk is None:
        trunk_params = {}
    else:
        if trunk_params is None:
            trunk_params = parts.trunk.init(jax.random.fold_in(key, 2), dummy)
        dummy = parts.trunk.apply(trunk_params, dummy)[0]
    params = Params(
        parts.networks.actor.init(k_a, dummy), parts.networks.critic.init(k_c, dummy), trunk_params
    )
    zero = jnp.zeros((), jnp.int32)
    return TrainState(params, parts.tx.init(params), zero, zero)


def acting_state(parts: Parts, state: TrainState, obs_shape: tuple[int, ...]) -> TrainState:
    """``state`` as a rollout's acting reads it, for inputs ``[B, *obs_shape]``: without the
    optimiser's state (:func:`for_acting`), and with the trunk's ``acting_cache`` among its
    variables where it has one: what it would otherwise rebuild at every step from params that
    no step of a rollout changes (the learned fields' masks). Acting on it gives, bit for bit,
    what acting on ``state`` gives; the loss never sees the cache."""
    state = for_acting(state)
    if parts.trunk is None or not hasattr(parts.trunk, "acting_cache"):
        return state
    trunk = state.params.trunk
    frames = jax.ShapeDtypeStruct((1, *obs_shape), jnp.uint8)
    cache = parts.trunk.apply(trunk, frames, method="acting_cache")
    return state.replace(params=state.params.replace(trunk={**trunk, **cache}))


def act(parts: Parts, state: TrainState, obs: jax.Array, key: jax.Array):
    """``obs[B, ...] -> (action[B], log_prob f32[B], value f32[B])``, the action sampled."""
    x = nets.latent(parts.trunk, state.params.trunk, obs)
    out = parts.networks.actor.apply(state.params.actor, x)
    std = std_at(parts, state.update_step)
    action = nets.sample(parts.spec, out, std, key)
    value = parts.networks.critic.apply(state.params.critic, x)[..., 0]
    return action, nets.log_prob(parts.spec, out, std, action), value


def act_sampled(parts: Parts, state: TrainState, obs: jax.Array, key: jax.Array) -> jax.Array:
    """``obs[B, ...] -> action[B]``, sampled as :func:`act` samples it (the same key gives the
    same action), from the actor alone: a kept agent has no critic (``vrbfn_jax.kept``)."""
    x = nets.latent(parts.trunk, state.params.trunk, obs)
    out = parts.networks.actor.apply(state.params.actor, x)
    return nets.sample(parts.spec, out, std_at(parts, state.update_step), key)


def act_greedy(parts: Parts, state: TrainState, obs: jax.Array) -> jax.Array:
    """``obs[B, ...] -> action[B]``, the most probable action (the paper's evaluation)."""
    x = nets.latent(parts.trunk, state.params.trunk, obs)
    return nets.mode(parts.spec, parts.networks.actor.apply(state.params.actor, x))


def value(parts: Parts, state: TrainState, obs: jax.Array) -> jax.Array:
    """``obs[B, ...] -> V f32[B]``."""
    x = nets.latent(parts.trunk, state.params.trunk, obs)
    return parts.networks.critic.apply(state.params.critic, x)[..., 0]


def heads_input(parts: Parts, state: TrainState, obs: jax.Array) -> jax.Array:
    """``obs[B, ...] -> f32[B, F]``, what the heads read: the trunk's latent, or ``obs``."""
    return nets.latent(parts.trunk, state.params.trunk, obs).astype(jnp.float32)


def minibatch_step(parts: Parts, carry, data: dict):
    """One Adam step on one minibatch: ``((params, opt_state, std), data) -> (carry, metrics)``."""
    params, opt_state, std = carry
    (loss, aux), grads = jax.value_and_grad(parts.loss, has_aux=True)(params, data, std)
    clipped = grads if parts.trunk_lr is None else (grads.actor, grads.critic)
    # The norm of what the clipping sees; a trunk of its own rate is checked for finiteness.
    grad_norm = optax.tree.norm(clipped)
    trunk_norm = optax.tree.norm(grads.trunk) if parts.trunk_lr is not None else 0.0
    updates, new_opt_state = parts.tx.update(grads, opt_state, params)
    params = optax.apply_updates(params, updates)
    finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm) & jnp.isfinite(trunk_norm)
    metrics = {
        "loss": loss,
        **aux,
        "grad_norm": grad_norm,
        "nonfinite": (~finite).astype(jnp.float32),
    }
    return (params, new_opt_state, std), metrics


def _flat_rollout(parts: Parts, batch: Batch) -> dict:
    """The rollout's samples for the minibatches: ``[T, B, ...] -> [T*B, ...]``, with GAE's
    advantages and returns."""
    cfg = parts.config
    adv, ret = losses.gae_unchecked(
        batch.rewards.astype(jnp.float32),
        batch.values.astype(jnp.float32),
        batch.next_values.astype(jnp.float32),
        batch.terminated.astype(bool),
        batch.truncated.astype(bool),
        jnp.float32(cfg.gamma),
        jnp.float32(cfg.gae_lambda),
    )
    flat = {
        # Frames stay uint8 (4x less to shuffle); the trunk converts them.
        "obs": batch.obs if parts.trunk is not None else batch.obs.astype(jnp.float32),
        "actions": batch.actions,
        "log_probs": batch.log_probs.astype(jnp.float32),
        "values": batch.values.astype(jnp.float32),
        "advantages": adv,
        "returns": ret,
    }
    n = batch.rewards.shape[0] * batch.rewards.shape[1]
    return jax.tree.map(lambda x: x.reshape(n, *x.shape[2:]), flat)


def update(parts: Parts, state: TrainState, batch: Batch, key: jax.Array):
    """One PPO update on a rollout: ``(state, Batch, key) -> (state, metrics f32[] each)``.

    ``epochs`` passes, each over a fresh permutation of the T*B samples cut into
    ``num_minibatches`` minibatches. A non-finite loss or gradient anywhere rejects the whole
    update: the state comes back unchanged and ``metrics["nonfinite"]`` is 1, so the host loop
    stops instead of training on poison."""
    cfg = parts.config
    flat = _flat_rollout(parts, batch)
    n = flat["returns"].shape[0]
    std = std_at(parts, state.update_step)
    mb_size = n // cfg.num_minibatches

    def epoch(carry, k):
        perm = jax.random.permutation(k, n)
        mbs = jax.tree.map(
            lambda x: x[perm].reshape(cfg.num_minibatches, mb_size, *x.shape[1:]), flat
        )
        return jax.lax.scan(functools.partial(minibatch_step, parts), carry, mbs)

    (params, opt_state, _), metrics = jax.lax.scan(
        epoch, (state.params, state.opt_state, std), jax.random.split(key, cfg.epochs)
    )
    metrics = jax.tree.map(jnp.mean, metrics)
    ok = metrics["nonfinite"] == 0
    # recon_loss is NaN by design where nothing is reconstructed: not a failure.
    metrics["nonfinite"] = (~ok).astype(jnp.float32)
    metrics["std"] = std
    metrics["lr"] = jnp.asarray(parts.lr(state.update_step * cfg.epochs * cfg.num_minibatches))
    new_state = state.replace(
        params=params,
        opt_state=opt_state,
        update_step=state.update_step + 1,
        env_steps=state.env_steps + n,
    )
    new_state = jax.tree.map(lambda a, b: jnp.where(ok, a, b), new_state, state)
    return new_state, metrics


def check_batch(parts: Parts, batch: Batch) -> None:
    """A ValueError that names what is wrong with ``batch``'s shapes, before ``update`` runs."""
    t, b = losses.check_tb(
        {
            "rewards": batch.rewards,
            "values": batch.values,
            "next_values": batch.next_values,
            "log_probs": batch.log_probs,
            "terminated": batch.terminated,
            "truncated": batch.truncated,
        }
    )
    spec, k = parts.spec, parts.config.num_minibatches
    want_actions = (t, b) if spec.kind == "discrete" else (t, b, spec.n)
    if tuple(batch.actions.shape) != want_actions:
        raise ValueError(
            f"actions have shape {tuple(batch.actions.shape)}, expected {want_actions} "
            f"for a {spec.kind} action space of size {spec.n}"
        )
    if tuple(batch.obs.shape[:2]) != (t, b):
        raise ValueError(f"obs have shape {tuple(batch.obs.shape)}, expected [{t}, {b}, ...]")
    if (t * b) % k:
        raise ValueError(f"T*B = {t}*{b} = {t * b} is not divisible by num_minibatches={k}")


def _checked(parts: Parts, jitted: Callable, state: TrainState, batch: Batch, key: jax.Array):
    check_batch(parts, batch)
    return jitted(state, batch, key)


class Learner(NamedTuple):
    """PPO's functions bound to one config and action space.

    Attributes:
      parts: what they are bound to (:class:`Parts`).
      init: ``(key, obs_shape, obs_dtype, trunk_params=None) -> TrainState``.
      act: ``(state, obs[B, ...], key) -> (action[B], log_prob f32[B], value f32[B])``, sampled.
      act_sampled: ``(state, obs[B, ...], key) -> action[B]``, as ``act`` samples it, from the
        actor alone (sampled evaluation).
      act_greedy: ``(state, obs[B, ...]) -> action[B]``, the most probable action (evaluation).
      value: ``(state, obs[B, ...]) -> f32[B]``.
      embed: ``(state, obs[B, ...]) -> f32[B, F]``, the heads' input (the trunk's latent, or the
        features as given).
      update: ``(state, Batch, key) -> (state, metrics)``, checked, then jitted as a whole.
      std: ``(update_step) -> f32[]``, the scheduled Gaussian std (continuous actions).
      acting_state: ``(state, obs_shape) -> state``, what a rollout acts with
        (:func:`acting_state`).
    """

    parts: Parts
    init: Callable
    acting_state: Callable
    act: Callable
    act_sampled: Callable
    act_greedy: Callable
    value: Callable
    embed: Callable
    update: Callable
    std: Callable

    @property
    def config(self) -> PPOConfig:
        return self.parts.config

    @property
    def spec(self) -> ActionSpec:
        return self.parts.spec

    @property
    def networks(self) -> nets.Networks:
        return self.parts.networks


def _trunk_apart(params: Params) -> Params:
    """optax's labels of ``params``: the heads' leaves ``"heads"``, the trunk's ``"trunk"``."""
    label = lambda tree, name: jax.tree.map(lambda _: name, tree)  # noqa: E731
    return Params(
        label(params.actor, "heads"), label(params.critic, "heads"), label(params.trunk, "trunk")
    )


def make_learner(
    config: PPOConfig,
    spec: ActionSpec,
    num_updates: int,
    trunk: nn.Module | None = None,
    aux_coef: float = 0.0,
    trunk_lr: float | None = None,
) -> Learner:
    """PPO's functions for ``config``; ``num_updates`` is the length of the lr and std schedules.

    ``trunk``: an optional trainable encoder, ``trunk.apply(params, obs) -> (latent [B, L],
    aux_loss [])``, trained by the PPO loss plus ``aux_coef * aux_loss`` (CNNauto's
    reconstruction). Its ``reconstructs`` attribute says whether ``aux_loss`` is a
    reconstruction loss, logged as ``recon_loss`` (NaN otherwise). ``trunk_lr``: the trunk's
    own Adam learning rate (annealed as the heads' if ``anneal_lr``), its gradient outside the
    heads' global-norm clipping, so that a trunk at rate 0 leaves the heads' update as without
    it; None: the trunk is trained with the heads. A trunk may also have a method
    ``acting_cache(frames) -> variables``, computed once per rollout (:func:`acting_state`).
    """
    if num_updates < 1:
        raise ValueError(f"num_updates must be >= 1, got {num_updates}")
    if spec.kind not in ("discrete", "continuous") or spec.n < 1:
        raise ValueError(f"invalid action spec {spec}; kind: discrete|continuous, n >= 1")
    cfg = config
    opt_steps = num_updates * cfg.epochs * cfg.num_minibatches

    def schedule(rate):
        return optax.linear_schedule(rate, 0.0, opt_steps) if cfg.anneal_lr else (lambda _: rate)

    lr = schedule(cfg.lr)
    tx = optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(lr, eps=cfg.adam_eps))
    if trunk_lr is not None:
        tx = optax.multi_transform(
            {"heads": tx, "trunk": optax.adam(schedule(trunk_lr), eps=cfg.adam_eps)},
            _trunk_apart,
        )
    networks = nets.make_networks(spec, cfg.hidden, cfg.activation)
    loss = functools.partial(
        losses.ppo_loss,
        networks=networks,
        spec=spec,
        trunk=trunk,
        clip_eps=cfg.clip_eps,
        ent_coef=cfg.ent_coef,
        vf_coef=cfg.vf_coef,
        norm_adv=cfg.norm_adv,
        clip_value=cfg.clip_value,
        aux_coef=aux_coef,
    )
    parts = Parts(cfg, spec, networks, trunk, num_updates, trunk_lr, tx, lr, loss)
    bind = functools.partial
    return Learner(
        parts,
        init=bind(init, parts),
        acting_state=jax.jit(bind(acting_state, parts), static_argnames="obs_shape"),
        act=jax.jit(bind(act, parts)),
        act_sampled=jax.jit(bind(act_sampled, parts)),
        act_greedy=jax.jit(bind(act_greedy, parts)),
        value=jax.jit(bind(value, parts)),
        embed=jax.jit(bind(heads_input, parts)),
        update=bind(_checked, parts, jax.jit(bind(update, parts))),
        std=bind(std_at, parts),
    )
