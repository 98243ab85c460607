"""PPO (Schulman et al. 2017, clipped objective) as pure jitted functions on features.

Place in the data flow: the host loop calls ``act`` once per env step on the batch of features,
fills a :class:`Batch` of ``[T, B]`` arrays, then calls ``update(state, batch, key)`` once per
rollout. ``update`` runs GAE and ``epochs x minibatches`` Adam steps under ``lax.scan``, as one
compiled program. Everything fixed (VRBFN masks, frozen encoders) stays outside
:class:`TrainState`: the features arrive already extracted. A *trainable* encoder (the paper's
CNN and CNNauto) is the learner's ``trunk``: a Flax module ``obs -> (latent, aux_loss)`` whose
params sit in the train state and the optimiser beside the heads', so that ``obs`` are frames.

    learner = make_learner(PPOConfig(), ActionSpec("discrete", 4), num_updates=1000)
    state   = learner.init(key, obs_shape=(1002,))
    action, log_prob, value = learner.act(state, features, key)     # features: f32[B, 1002]
    state, metrics = learner.update(state, batch, key)
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import NamedTuple

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import optax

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
    """Global-norm gradient clipping over actor and critic together (OpenAI baselines)."""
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
class TrainState:
    """Everything that training changes. Fixed model parts live beside it, never in here.

    Attributes:
      actor_params, critic_params: Flax params of the two heads.
      opt_state: the optax state over ``{"actor": ..., "critic": ...}`` (and ``"trunk"``).
      update_step: int32[], updates done so far (drives the std schedule).
      env_steps: int32[], environment steps consumed so far.
    """

    actor_params: dict
    critic_params: dict
    opt_state: optax.OptState
    update_step: jax.Array
    env_steps: jax.Array
    trunk_params: dict = flax.struct.field(default_factory=dict)
    """The trainable encoder's Flax params; ``{}`` when the features arrive extracted."""


def for_acting(state: TrainState) -> TrainState:
    """``state`` without the optimiser's, which is most of its leaves: all that acting reads.
    Each jitted acting call flattens its state, and an actor process is sent it per rollout."""
    return state.replace(opt_state=())


@flax.struct.dataclass
class Batch:
    """One rollout of T steps from B envs. ``obs`` are the features the heads consume.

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


# ----------------------------------------------------------------------------------------------
# GAE


def _check_tb(named: dict[str, jax.Array]) -> tuple[int, int]:
    shapes = {k: tuple(v.shape) for k, v in named.items()}
    first = next(iter(shapes.values()))
    if len(first) != 2 or any(s != first for s in shapes.values()):
        desc = ", ".join(f"{k}{list(s)}" for k, s in shapes.items())
        raise ValueError(f"expected arrays of one shape [T, B]; got {desc}")
    return first


@jax.jit
def _gae(rewards, values, next_values, terminated, truncated, gamma, lam):
    term = terminated.astype(jnp.float32)
    done = jnp.logical_or(terminated, truncated).astype(jnp.float32)
    deltas = rewards + gamma * (1.0 - term) * next_values - values

    def back(adv_next, x):
        delta_t, done_t = x
        adv_t = delta_t + gamma * lam * (1.0 - done_t) * adv_next
        return adv_t, adv_t

    _, adv = jax.lax.scan(back, jnp.zeros_like(rewards[0]), (deltas, done), reverse=True)
    return adv, adv + values


def gae(rewards, values, next_values, terminated, truncated, gamma, lam):
    """Generalised advantage estimation over a ``[T, B]`` rollout.

    delta_t = r_t + gamma (1 - terminated_t) V(s_{t+1}) - V(s_t)
    A_t     = delta_t + gamma lam (1 - (terminated_t or truncated_t)) A_{t+1}

    Args:
      rewards, values, next_values: float32[T, B]; ``next_values[t]`` is V(s_{t+1}), the real
        final observation's value on a truncated step, so time limits bootstrap.
      terminated, truncated: bool[T, B].
      gamma, lam: discount and GAE lambda.

    Returns:
      (advantages, returns), both float32[T, B]; returns = advantages + values.
    """
    _check_tb(
        {
            "rewards": rewards,
            "values": values,
            "next_values": next_values,
            "terminated": terminated,
            "truncated": truncated,
        }
    )
    return _gae(
        jnp.asarray(rewards, jnp.float32),
        jnp.asarray(values, jnp.float32),
        jnp.asarray(next_values, jnp.float32),
        jnp.asarray(terminated, bool),
        jnp.asarray(truncated, bool),
        jnp.float32(gamma),
        jnp.float32(lam),
    )


# ----------------------------------------------------------------------------------------------
# The learner


class Learner(NamedTuple):
    """PPO's pure functions for one config and action space.

    Attributes:
      init: ``(key, obs_shape) -> TrainState``.
      act: ``(state, obs[B, ...], key) -> (action[B], log_prob f32[B], value f32[B])``, sampled.
      act_greedy: ``(state, obs[B, ...]) -> action[B]``, the most probable action (evaluation).
      value: ``(state, obs[B, ...]) -> f32[B]``.
      embed: ``(state, obs[B, ...]) -> f32[B, F]``, the heads' input (the trunk's latent, or the
        features as given).
      update: ``(state, Batch, key) -> (state, metrics)``, jitted as a whole.
      std: ``(update_step) -> f32[]``, the scheduled Gaussian std (continuous actions).
    """

    config: PPOConfig
    spec: ActionSpec
    networks: nets.Networks
    num_updates: int
    init: Callable
    act: Callable
    act_greedy: Callable
    value: Callable
    embed: Callable
    update: Callable
    std: Callable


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


def make_learner(
    config: PPOConfig,
    spec: ActionSpec,
    num_updates: int,
    trunk: nn.Module | None = None,
    aux_coef: float = 0.0,
) -> Learner:
    """Builds the PPO functions. ``num_updates`` is the length of the lr and std schedules.

    ``trunk``: an optional trainable encoder, ``trunk.apply(params, obs) -> (latent [B, L],
    aux_loss [])``, trained by the PPO loss plus ``aux_coef * aux_loss`` (CNNauto's
    reconstruction). Its ``reconstructs`` attribute says whether ``aux_loss`` is a
    reconstruction loss, logged as ``recon_loss`` (NaN otherwise).
    """
    if num_updates < 1:
        raise ValueError(f"num_updates must be >= 1, got {num_updates}")
    if spec.kind not in ("discrete", "continuous") or spec.n < 1:
        raise ValueError(f"invalid action spec {spec}; kind: discrete|continuous, n >= 1")
    cfg = config
    net = nets.make_networks(spec, cfg.hidden, cfg.activation)
    opt_steps = num_updates * cfg.epochs * cfg.num_minibatches
    lr_fn = optax.linear_schedule(cfg.lr, 0.0, opt_steps) if cfg.anneal_lr else (lambda _: cfg.lr)
    tx = optax.chain(
        optax.clip_by_global_norm(cfg.max_grad_norm),
        optax.adam(lr_fn, eps=cfg.adam_eps),
    )

    def std_fn(update_step):
        frac = jnp.clip(update_step / max(num_updates - 1, 1), 0.0, 1.0)
        return jnp.float32(cfg.std_start) + frac * jnp.float32(cfg.std_end - cfg.std_start)

    reconstructs = bool(getattr(trunk, "reconstructs", False))

    def embed(trunk_params, obs):
        """obs -> (the heads' input, aux loss): the trunk's latent, or the features as given."""
        if trunk is None:
            return obs, jnp.zeros((), jnp.float32)
        return trunk.apply(trunk_params, obs)

    def init(key: jax.Array, obs_shape: tuple[int, ...], obs_dtype=jnp.float32) -> TrainState:
        k_a, k_c = jax.random.split(key)
        dummy = jnp.zeros((1, *obs_shape), obs_dtype)
        params = {}
        if trunk is not None:
            trunk_params = trunk.init(jax.random.fold_in(key, 2), dummy)
            dummy = trunk.apply(trunk_params, dummy)[0]
            params["trunk"] = trunk_params
        actor_params = net.actor.init(k_a, dummy)
        critic_params = net.critic.init(k_c, dummy)
        opt_state = tx.init({"actor": actor_params, "critic": critic_params, **params})
        zero = jnp.zeros((), jnp.int32)
        return TrainState(
            actor_params, critic_params, opt_state, zero, zero, params.get("trunk", {})
        )

    @jax.jit
    def act(state: TrainState, obs: jax.Array, key: jax.Array):
        x, _ = embed(state.trunk_params, obs)
        out = net.actor.apply(state.actor_params, x)
        std = std_fn(state.update_step)
        action = nets.sample(spec, out, std, key)
        value = net.critic.apply(state.critic_params, x)[..., 0]
        return action, nets.log_prob(spec, out, std, action), value

    @jax.jit
    def act_greedy(state: TrainState, obs: jax.Array):
        x, _ = embed(state.trunk_params, obs)
        return nets.mode(spec, net.actor.apply(state.actor_params, x))

    @jax.jit
    def value(state: TrainState, obs: jax.Array):
        x, _ = embed(state.trunk_params, obs)
        return net.critic.apply(state.critic_params, x)[..., 0]

    @jax.jit
    def heads_input(state: TrainState, obs: jax.Array):
        return embed(state.trunk_params, obs)[0].astype(jnp.float32)

    def loss_fn(params, mb, std):
        x, aux_loss = embed(params.get("trunk"), mb["obs"])
        out = net.actor.apply(params["actor"], x)
        v = net.critic.apply(params["critic"], x)[..., 0]
        logp = nets.log_prob(spec, out, std, mb["actions"])
        log_ratio = logp - mb["log_probs"]
        ratio = jnp.exp(log_ratio)
        adv = mb["advantages"]
        if cfg.norm_adv:
            adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        pg_loss = jnp.maximum(
            -adv * ratio, -adv * jnp.clip(ratio, 1.0 - cfg.clip_eps, 1.0 + cfg.clip_eps)
        ).mean()
        v_loss = (v - mb["returns"]) ** 2
        if cfg.clip_value:
            v_clip = mb["values"] + jnp.clip(v - mb["values"], -cfg.clip_eps, cfg.clip_eps)
            v_loss = jnp.maximum(v_loss, (v_clip - mb["returns"]) ** 2)
        v_loss = 0.5 * v_loss.mean()
        ent = nets.entropy(spec, out, std).mean()
        loss = pg_loss - cfg.ent_coef * ent + cfg.vf_coef * v_loss
        if trunk is not None and aux_coef:
            loss = loss + aux_coef * aux_loss
        aux = {
            "recon_loss": aux_loss if reconstructs else jnp.float32(jnp.nan),
            "policy_loss": pg_loss,
            "value_loss": v_loss,
            "entropy": ent,
            "approx_kl": ((ratio - 1.0) - log_ratio).mean(),
            "clip_frac": (jnp.abs(ratio - 1.0) > cfg.clip_eps).mean(),
        }
        return loss, aux

    def minibatch_step(carry, mb):
        params, opt_state, std = carry
        (loss, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, mb, std)
        grad_norm = optax.tree.norm(grads)
        updates, new_opt_state = tx.update(grads, opt_state, params)
        params = optax.apply_updates(params, updates)
        finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm)
        metrics = {
            "loss": loss,
            **aux,
            "grad_norm": grad_norm,
            "nonfinite": (~finite).astype(jnp.float32),
        }
        return (params, new_opt_state, std), metrics

    @jax.jit
    def _update(state: TrainState, batch: Batch, key: jax.Array):
        t, b = batch.rewards.shape
        n = t * b
        adv, ret = _gae(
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
            "obs": batch.obs if trunk is not None else batch.obs.astype(jnp.float32),
            "actions": batch.actions,
            "log_probs": batch.log_probs.astype(jnp.float32),
            "values": batch.values.astype(jnp.float32),
            "advantages": adv,
            "returns": ret,
        }
        flat = jax.tree.map(lambda x: x.reshape(n, *x.shape[2:]), flat)
        std = std_fn(state.update_step)
        mb_size = n // cfg.num_minibatches

        def epoch(carry, k):
            perm = jax.random.permutation(k, n)
            mbs = jax.tree.map(
                lambda x: x[perm].reshape(cfg.num_minibatches, mb_size, *x.shape[1:]), flat
            )
            return jax.lax.scan(minibatch_step, carry, mbs)

        params = {"actor": state.actor_params, "critic": state.critic_params}
        if trunk is not None:
            params["trunk"] = state.trunk_params
        (params, opt_state, _), metrics = jax.lax.scan(
            epoch, (params, state.opt_state, std), jax.random.split(key, cfg.epochs)
        )
        metrics = jax.tree.map(jnp.mean, metrics)
        ok = metrics["nonfinite"] == 0
        # recon_loss is NaN by design where nothing is reconstructed: not a failure.
        metrics["nonfinite"] = (~ok).astype(jnp.float32)
        metrics["std"] = std
        metrics["lr"] = jnp.asarray(lr_fn(state.update_step * cfg.epochs * cfg.num_minibatches))
        new_state = state.replace(
            actor_params=params["actor"],
            critic_params=params["critic"],
            trunk_params=params.get("trunk", {}),
            opt_state=opt_state,
            update_step=state.update_step + 1,
            env_steps=state.env_steps + n,
        )
        # A non-finite loss or gradient anywhere rejects the whole update: the state comes back
        # unchanged and the metric flags it, so the host loop stops instead of training on poison.
        new_state = jax.tree.map(lambda a, b: jnp.where(ok, a, b), new_state, state)
        return new_state, metrics

    def update(state: TrainState, batch: Batch, key: jax.Array):
        t, b = _check_tb(
            {
                "rewards": batch.rewards,
                "values": batch.values,
                "next_values": batch.next_values,
                "log_probs": batch.log_probs,
                "terminated": batch.terminated,
                "truncated": batch.truncated,
            }
        )
        want_actions = (t, b) if spec.kind == "discrete" else (t, b, spec.n)
        if tuple(batch.actions.shape) != want_actions:
            raise ValueError(
                f"actions have shape {tuple(batch.actions.shape)}, expected {want_actions} "
                f"for a {spec.kind} action space of size {spec.n}"
            )
        if tuple(batch.obs.shape[:2]) != (t, b):
            raise ValueError(f"obs have shape {tuple(batch.obs.shape)}, expected [{t}, {b}, ...]")
        if (t * b) % cfg.num_minibatches:
            raise ValueError(
                f"T*B = {t}*{b} = {t * b} is not divisible by num_minibatches={cfg.num_minibatches}"
            )
        return _update(state, batch, key)

    return Learner(
        cfg, spec, net, num_updates, init, act, act_greedy, value, heads_input, update, std_fn
    )
