"""PPO's objective as pure functions: GAE over a rollout, and the clipped loss of a minibatch.

Place in the data flow: a rollout's :class:`~vrbfn_jax.ppo.Batch` -> **gae** (advantages and
returns) -> minibatches -> **ppo_loss** -> its gradient, in ``ppo.update``. Nothing here holds
state; ``ppo.make_learner`` binds the loss's settings with ``functools.partial``, as brax's
``training/agents/ppo/losses.py`` is bound by its ``train.py``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from vrbfn_jax import networks as nets


def check_tb(named: dict[str, jax.Array]) -> tuple[int, int]:
    """The ``(T, B)`` that every array of ``named`` shares; a ValueError naming them if not."""
    shapes = {k: tuple(v.shape) for k, v in named.items()}
    first = next(iter(shapes.values()))
    if len(first) != 2 or any(s != first for s in shapes.values()):
        desc = ", ".join(f"{k}{list(s)}" for k, s in shapes.items())
        raise ValueError(f"expected arrays of one shape [T, B]; got {desc}")
    return first


@jax.jit
def gae_unchecked(rewards, values, next_values, terminated, truncated, gamma, lam):
    """:func:`gae` without its checks and conversions, for callers inside ``jit``."""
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
    check_tb(
        {
            "rewards": rewards,
            "values": values,
            "next_values": next_values,
            "terminated": terminated,
            "truncated": truncated,
        }
    )
    return gae_unchecked(
        jnp.asarray(rewards, jnp.float32),
        jnp.asarray(values, jnp.float32),
        jnp.asarray(next_values, jnp.float32),
        jnp.asarray(terminated, bool),
        jnp.asarray(truncated, bool),
        jnp.float32(gamma),
        jnp.float32(lam),
    )


def ppo_loss(
    params,
    data: dict,
    std: jax.Array,
    *,
    networks: nets.Networks,
    spec: nets.ActionSpec,
    trunk=None,
    clip_eps: float,
    ent_coef: float,
    vf_coef: float,
    norm_adv: bool,
    clip_value: bool,
    aux_coef: float = 0.0,
) -> tuple[jax.Array, dict]:
    """PPO's clipped surrogate, value and entropy terms on one minibatch of M samples.

    Args:
      params: a :class:`~vrbfn_jax.ppo.Params` (actor, critic and trunk).
      data: ``obs`` [M, ...] (features, or frames for a ``trunk``), ``actions`` [M] or [M, n],
        and float32[M] ``log_probs`` (of the acting policy), ``values``, ``advantages`` and
        ``returns``.
      std: f32[], the Gaussian's std (continuous actions).
      trunk: the trainable encoder whose ``aux_loss`` (weighted by ``aux_coef``) joins the loss,
        or None when ``obs`` are the heads' input.

    Returns:
      ``(loss f32[], aux)``: ``aux`` holds the loss's parts and PPO's diagnostics, each f32[];
      ``recon_loss`` is the trunk's reconstruction MSE, NaN where nothing is reconstructed.
    """
    x, aux_loss = nets.embed(trunk, params.trunk, data["obs"])
    out = networks.actor.apply(params.actor, x)
    v = networks.critic.apply(params.critic, x)[..., 0]
    logp = nets.log_prob(spec, out, std, data["actions"])
    log_ratio = logp - data["log_probs"]
    ratio = jnp.exp(log_ratio)
    adv = data["advantages"]
    if norm_adv:
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    pg_loss = jnp.maximum(-adv * ratio, -adv * jnp.clip(ratio, 1.0 - clip_eps, 1.0 + clip_eps))
    pg_loss = pg_loss.mean()
    v_loss = (v - data["returns"]) ** 2
    if clip_value:
        v_clip = data["values"] + jnp.clip(v - data["values"], -clip_eps, clip_eps)
        v_loss = jnp.maximum(v_loss, (v_clip - data["returns"]) ** 2)
    v_loss = 0.5 * v_loss.mean()
    ent = nets.entropy(spec, out, std).mean()
    loss = pg_loss - ent_coef * ent + vf_coef * v_loss
    if trunk is not None and aux_coef:
        loss = loss + aux_coef * aux_loss
    reconstructs = bool(getattr(trunk, "reconstructs", False))
    aux = {
        "recon_loss": aux_loss if reconstructs else jnp.float32(jnp.nan),
        "policy_loss": pg_loss,
        "value_loss": v_loss,
        "entropy": ent,
        "approx_kl": ((ratio - 1.0) - log_ratio).mean(),
        "clip_frac": (jnp.abs(ratio - 1.0) > clip_eps).mean(),
    }
    return loss, aux
