"""Tests for vrbfn_jax.ppo and vrbfn_jax.networks: GAE references, probes, purity, errors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vrbfn_jax import losses, ppo
from vrbfn_jax import networks as nets
from vrbfn_jax.networks import ActionSpec

from . import probes as P
from .conftest import compile_log

DISCRETE2 = ActionSpec("discrete", 2)
FAST = ppo.PPOConfig(lr=1e-2, anneal_lr=False, gamma=0.9)


def gae_loop(rewards, values, next_values, terminated, truncated, gamma, lam):
    """Plain Python GAE, one env at a time, straight from the recurrence."""
    t_len, b_len = rewards.shape
    adv = np.zeros((t_len, b_len), np.float64)
    for b in range(b_len):
        next_adv = 0.0
        for t in reversed(range(t_len)):
            nonterminal = 0.0 if terminated[t, b] else 1.0
            cont = 0.0 if (terminated[t, b] or truncated[t, b]) else 1.0
            delta = rewards[t, b] + gamma * nonterminal * next_values[t, b] - values[t, b]
            next_adv = delta + gamma * lam * cont * next_adv
            adv[t, b] = next_adv
    return adv, adv + values


def test_gae_matches_python_loop_odd_shapes():
    rng = np.random.default_rng(0)
    t, b = 37, 5
    r, v, nv = (rng.normal(size=(t, b)).astype(np.float32) for _ in range(3))
    term = rng.random((t, b)) < 0.1
    trunc = (rng.random((t, b)) < 0.1) & ~term
    assert term.any() and trunc.any()
    adv, ret = losses.gae(r, v, nv, term, trunc, 0.99, 0.95)
    adv_ref, ret_ref = gae_loop(r, v, nv, term, trunc, 0.99, 0.95)
    np.testing.assert_allclose(adv, adv_ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ret, ret_ref, rtol=1e-5, atol=1e-5)


def test_gae_hand_computed_three_steps():
    # gamma = 0.5, lam = 0.5, one env. Step 1 is truncated, step 2 terminated.
    # delta_2 = 1 + 0.5*0*9 - 1      = 0          A_2 = 0
    # delta_1 = 2 + 0.5*1*4 - 1      = 3          A_1 = 3 (truncated: no A_2 carried)
    # delta_0 = 0 + 0.5*1*1 - 2      = -1.5       A_0 = -1.5 + 0.25*3 = -0.75
    r = np.array([[0.0], [2.0], [1.0]], np.float32)
    v = np.array([[2.0], [1.0], [1.0]], np.float32)
    nv = np.array([[1.0], [4.0], [9.0]], np.float32)
    term = np.array([[False], [False], [True]])
    trunc = np.array([[False], [True], [False]])
    adv, ret = losses.gae(r, v, nv, term, trunc, 0.5, 0.5)
    np.testing.assert_allclose(adv[:, 0], [-0.75, 3.0, 0.0])
    np.testing.assert_allclose(ret[:, 0], [1.25, 4.0, 1.0])


def test_gae_bad_shapes():
    z = np.zeros((4, 3), np.float32)
    with pytest.raises(ValueError, match=r"values\[4, 2\]"):
        losses.gae(z, np.zeros((4, 2)), z, z > 0, z > 0, 0.99, 0.95)
    with pytest.raises(ValueError, match=r"\[T, B\]"):
        losses.gae(z[0], z[0], z[0], z[0] > 0, z[0] > 0, 0.99, 0.95)


def test_param_count_matches_paper():
    learner = ppo.make_learner(ppo.PPOConfig(), ActionSpec("discrete", 4), num_updates=10)
    s = learner.init(jax.random.key(0), (1002,))
    total = nets.param_count(s.params.actor) + nets.param_count(s.params.critic)
    # Paper: 257k trainable parameters for VRBFN (1002 features, separate 128-unit heads).
    assert 256_000 < total < 258_000


# ------------------------------------------------------------------------------------------
# Probes: each trains in seconds and pins down one part of the learner.


def test_probe_constant_reward_value_one():
    learner, s, m = P.train(P.one_step_reward_one(), FAST, DISCRETE2)
    np.testing.assert_allclose(learner.value(s, jnp.ones((1, 1))), 1.0, atol=0.05)
    assert float(m["nonfinite"]) == 0.0


def test_probe_two_steps_discounts():
    learner, s, _ = P.train(P.two_steps(), FAST, DISCRETE2)
    v = learner.value(s, jnp.eye(2))
    np.testing.assert_allclose(v, [FAST.gamma, 1.0], atol=0.05)


def test_probe_bandit_prefers_good_arm():
    learner, s, _ = P.train(P.bandit(), FAST, DISCRETE2)
    logits = learner.networks.actor.apply(s.params.actor, jnp.ones((1, 1)))
    assert float(jax.nn.softmax(logits)[0, 1]) > 0.95
    assert int(learner.act_greedy(s, jnp.ones((1, 1)))[0]) == 1


def test_probe_continuous_mean_to_target_and_std_schedule():
    cfg = ppo.PPOConfig(lr=1e-2, anneal_lr=False, std_start=1.0, std_end=0.1)
    spec = ActionSpec("continuous", 1)
    learner, s, m = P.train(P.continuous_target(), cfg, spec, updates=60)
    mean = learner.act_greedy(s, jnp.ones((1, 1)))
    np.testing.assert_allclose(mean, [[P.TARGET]], atol=0.05)
    # Linear from std_start at update 0 to std_end at the last update (59).
    np.testing.assert_allclose(learner.std(0), 1.0)
    np.testing.assert_allclose(learner.std(59), 0.1, rtol=1e-6)
    np.testing.assert_allclose(learner.std(59 / 2), 0.55, rtol=1e-6)
    np.testing.assert_allclose(m["std"], 0.1, rtol=1e-6)  # the last update ran at std_end
    a, _, _ = learner.act(s, jnp.ones((4096, 1)), jax.random.key(1))
    np.testing.assert_allclose(np.std(np.asarray(a)), learner.std(s.update_step), rtol=0.05)


def test_probe_time_limit_bootstraps():
    cfg = ppo.PPOConfig(lr=1e-2, anneal_lr=False, gamma=0.5)
    lt, st, _ = P.train(P.time_limit(truncate=True), cfg, DISCRETE2)
    lf, sf, _ = P.train(P.time_limit(truncate=False), cfg, DISCRETE2)
    obs = jnp.ones((1, 1))
    np.testing.assert_allclose(lt.value(st, obs), 1.0 / (1.0 - 0.5), atol=0.1)  # bootstrapped
    np.testing.assert_allclose(lf.value(sf, obs), 1.0, atol=0.05)  # terminal


# ------------------------------------------------------------------------------------------
# Purity: no recompiles, vmap over seeds, non-finite guard.


def _random_batch(rng, t=8, b=4, f=6, n_actions=3):
    return ppo.Batch(
        obs=jnp.asarray(rng.random((t, b, f), dtype=np.float32)),
        actions=jnp.asarray(rng.integers(0, n_actions, (t, b)), jnp.int32),
        log_probs=jnp.full((t, b), -np.log(n_actions), jnp.float32),
        values=jnp.asarray(rng.normal(size=(t, b)), jnp.float32),
        rewards=jnp.asarray(rng.normal(size=(t, b)), jnp.float32),
        next_values=jnp.asarray(rng.normal(size=(t, b)), jnp.float32),
        terminated=jnp.asarray(rng.random((t, b)) < 0.1),
        truncated=jnp.asarray(rng.random((t, b)) < 0.1),
    )


@pytest.fixture(scope="module")
def small_learner():
    return ppo.make_learner(ppo.PPOConfig(), ActionSpec("discrete", 3), num_updates=10)


def test_update_does_not_recompile(small_learner):
    rng = np.random.default_rng(0)
    s = small_learner.init(jax.random.key(0), (6,))
    s, _ = small_learner.update(s, _random_batch(rng), jax.random.key(1))
    with compile_log() as compiles:
        s, m = small_learner.update(s, _random_batch(rng), jax.random.key(2))
        jax.block_until_ready(m)
    assert compiles == []
    assert int(s.update_step) == 2 and int(s.env_steps) == 64


def test_vmap_over_seeds_matches_separate_calls(small_learner):
    rng = np.random.default_rng(1)
    keys = jax.random.split(jax.random.key(3), 3)
    states = [small_learner.init(k, (6,)) for k in keys]
    batches = [_random_batch(rng) for _ in keys]
    upd_keys = jax.random.split(jax.random.key(4), 3)
    separate = [
        small_learner.update(s, b, k) for s, b, k in zip(states, batches, upd_keys, strict=True)
    ]
    stack = lambda xs: jax.tree.map(lambda *a: jnp.stack(a), *xs)
    vs, vm = jax.vmap(small_learner.update)(stack(states), stack(batches), upd_keys)
    for i, (s_i, m_i) in enumerate(separate):
        row = jax.tree.map(lambda a, i=i: a[i], (vs, vm))
        jax.tree.map(
            lambda a, b: np.testing.assert_allclose(a, b, rtol=2e-5, atol=1e-6), row, (s_i, m_i)
        )


def test_update_is_deterministic(small_learner):
    rng = np.random.default_rng(2)
    s = small_learner.init(jax.random.key(0), (6,))
    b = _random_batch(rng)
    s1, m1 = small_learner.update(s, b, jax.random.key(5))
    s2, m2 = small_learner.update(s, b, jax.random.key(5))
    jax.tree.map(np.testing.assert_array_equal, (s1, m1), (s2, m2))


def test_nonfinite_loss_is_flagged_and_params_kept(small_learner):
    rng = np.random.default_rng(3)
    s = small_learner.init(jax.random.key(0), (6,))
    bad = _random_batch(rng)
    bad = bad.replace(rewards=bad.rewards.at[0, 0].set(jnp.nan))
    s2, m = small_learner.update(s, bad, jax.random.key(1))
    assert float(m["nonfinite"]) == 1.0
    jax.tree.map(np.testing.assert_array_equal, s2.params.actor, s.params.actor)
    jax.tree.map(np.testing.assert_array_equal, s2.params.critic, s.params.critic)
    _, m_ok = small_learner.update(s, _random_batch(rng), jax.random.key(1))
    assert float(m_ok["nonfinite"]) == 0.0


def test_update_bad_shapes(small_learner):
    rng = np.random.default_rng(4)
    s = small_learner.init(jax.random.key(0), (6,))
    b = _random_batch(rng)
    with pytest.raises(ValueError, match=r"values\[8, 3\]"):
        small_learner.update(s, b.replace(values=b.values[:, :3]), jax.random.key(0))
    with pytest.raises(ValueError, match=r"actions have shape \(8, 4, 3\), expected \(8, 4\)"):
        small_learner.update(s, b.replace(actions=jnp.zeros((8, 4, 3))), jax.random.key(0))
    with pytest.raises(ValueError, match=r"obs have shape \(8, 5, 6\)"):
        small_learner.update(s, b.replace(obs=b.obs[:, :1].repeat(5, 1)), jax.random.key(0))
    odd = _random_batch(rng, t=3, b=3)
    with pytest.raises(ValueError, match="not divisible by num_minibatches=4"):
        small_learner.update(s, odd, jax.random.key(0))


def test_config_validation():
    with pytest.raises(ValueError, match="gamma=1.5"):
        ppo.PPOConfig(gamma=1.5)
    with pytest.raises(ValueError, match="activation='gelu'.*allowed"):
        ppo.PPOConfig(activation="gelu")
    with pytest.raises(ValueError, match="num_updates must be >= 1"):
        ppo.make_learner(ppo.PPOConfig(), DISCRETE2, 0)


def test_distributions_against_closed_forms():
    spec = ActionSpec("continuous", 2)
    mean = jnp.array([[0.0, 1.0]])
    lp = nets.log_prob(spec, mean, jnp.float32(0.5), jnp.array([[0.5, 1.0]]))
    # log N(0.5; 0, 0.5) + log N(1; 1, 0.5)
    expect = (
        -0.5 * 1.0
        - np.log(0.5)
        - 0.5 * np.log(2 * np.pi)
        + (-np.log(0.5) - 0.5 * np.log(2 * np.pi))
    )
    np.testing.assert_allclose(lp, [expect], rtol=1e-6)
    d = ActionSpec("discrete", 4)
    np.testing.assert_allclose(nets.entropy(d, jnp.zeros((1, 4)), 1.0), [np.log(4)], rtol=1e-6)


# ------------------------------------------------------------------------------------------
# A real learning check.


@pytest.mark.slow
def test_cartpole_reaches_195():
    from experiments.tools import cartpole

    out = cartpole.run(steps=150_000, seed=0)
    print(
        f"CartPole: first mean>=195 at {out['steps_to_195']} steps; "
        f"final {out['final_mean_return']:.1f}; {out['wall_s']:.1f} s"
    )
    assert out["final_mean_return"] >= 195.0
