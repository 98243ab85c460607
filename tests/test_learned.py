"""The paper's open questions: receptive fields that PPO trains (``METHOD=vrbfn_learned``), and
dark fields pruned or redrawn before training (``--vrbfn.prune``, ``--vrbfn.regenerate``).

Against references: the learned method starts from its ``vrbfn`` twin's draw; at a fields'
learning rate of 0 it leaves them bit-identical and trains as that twin at the same PPO
settings (to float32 rounding); pruning keeps exactly the fields whose peak reaches tau, on
frames of training seeds only; redrawing replaces only the dark ones, from the seed's key."""

import json
import subprocess

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import train as cli
from tests.conftest import (
    ROOT,
    SMALL,
    exits_2_with_one_line,
    final_params,
    killed_and_resumed,
    numbers,
    quiet,
)
from vrbfn_jax import agent as A
from vrbfn_jax import config as C
from vrbfn_jax import dark, evaluate, extract, rundir
from vrbfn_jax import train as T

# 8 updates of 2 envs x 32 steps: PPOConfig's 4 minibatches of 16.
EIGHT = [*SMALL[:2], "--steps", "512", *SMALL[4:], "--eval-episodes", "0"]
# The control: vrbfn at vrbfn_learned's (the trainable methods') PPO settings.
TRAINABLE_PPO = ["--ppo.lr", "2.5e-4", "--ppo.epochs", "4", "--ppo.num-minibatches", "4"]


def _cfg(tmp_path, *extra):
    return cli.parse([*EIGHT, "--runs", str(tmp_path / "runs"), *extra])


def test_learned_fields_start_from_the_vrbfn_draw_of_the_same_seed():
    plan = lambda m: C.resolve(C.defaults(m))  # noqa: E731
    fixed = A.build(plan("vrbfn")).fixed["rbf"]
    learned = A.build(plan("vrbfn_learned"))
    rbf = extract.from_free(learned.state.params.trunk["params"]["fields"])
    np.testing.assert_allclose(rbf.mu_xy, fixed.mu_xy, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(rbf.mu_z, fixed.mu_z, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(rbf.sigma_xy, fixed.sigma_xy, rtol=1e-6)
    np.testing.assert_allclose(rbf.sigma_z, fixed.sigma_z, rtol=1e-6)
    assert learned.acting.inputs.dtype == jnp.uint8  # the rollout stores frames
    assert learned.learner.config.epochs == 4  # the trainable methods' PPO settings


def test_learned_fields_stay_valid_whatever_their_free_values():
    free = {
        "logit_mu_xy": jnp.float32([[-50.0, 40.0]]),
        "log_sigma_xy": jnp.float32([[-30.0, 3.0]]),
        "logit_mu_z": jnp.float32([[20.0, -1.0, 0.5]]),
        "log_sigma_z": jnp.float32([[-2.3, 0.0, 1.0]]),
    }
    rbf = extract.from_free(free)
    assert float(rbf.mu_xy.min()) >= 0 and float(rbf.mu_xy.max()) <= 1
    assert float(rbf.mu_z.min()) >= 0 and float(rbf.mu_z.max()) <= 1
    # A centre far past an edge still has a gradient to come back by (no clamp).
    g = jax.grad(lambda f: extract.from_free(f).mu_xy[0, 0])(free)["logit_mu_xy"]
    assert float(g[0, 0]) > 0
    assert float(rbf.sigma_xy.min()) > 0 and float(rbf.sigma_z.min()) > 0
    m = extract.masks(rbf, 16, 16)
    assert np.isfinite(np.asarray(m)).all()
    np.testing.assert_allclose(np.asarray(m).sum(-1), 1.0, rtol=1e-5)


@pytest.mark.parametrize("size", [32, 64, 128])
def test_learned_trunk_is_eq_2_with_its_fields_masks_at_any_frame_size(size):
    rbf = extract.init(jax.random.key(3), 40, 3)
    params = {"params": {"fields": extract.to_free(rbf)}}
    frames = jnp.asarray(np.random.default_rng(size).integers(0, 256, (2, size, size, 3), np.uint8))
    got, aux = extract.LearnedVRBFN(40).apply(params, frames)
    bound = extract.from_free(params["params"]["fields"])
    want = extract.extract_reference(bound, extract.masks(bound, size, size), frames)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-6)
    assert got.shape == (2, 40 * 3) and float(aux) == 0.0


@pytest.mark.parametrize("method", ["vrbfn_learned", "cnn"])
def test_acting_on_the_prepared_state_is_acting_on_the_state_bit_for_bit(method):
    # The learned fields' masks, built once per rollout, against rebuilt at every step; a trunk
    # with nothing to cache only loses the optimiser's state.
    agent = A.build(C.resolve(C.defaults(method)))
    state = agent.state.replace(update_step=jnp.int32(3))
    ready = agent.acting.prepare(state)
    cached = "cache" in ready.params.trunk
    assert cached == (method == "vrbfn_learned") and ready.opt_state == ()
    frames = jnp.asarray(np.random.default_rng(0).integers(0, 256, (8, 64, 64, 3), np.uint8))
    key, step, a = jax.random.key(1), jnp.int32(5), agent.acting
    chex.assert_trees_all_equal(
        a.policy_step(ready, agent.fixed, frames, key, step),
        a.policy_step(state, agent.fixed, frames, key, step),
    )
    chex.assert_trees_all_equal(
        a.value_of(ready, agent.fixed, frames), a.value_of(state, agent.fixed, frames)
    )
    chex.assert_trees_all_equal(
        a.greedy_step(ready, agent.fixed, frames), a.greedy_step(state, agent.fixed, frames)
    )
    if cached:  # masks of another frame size are refused, not misread
        with pytest.raises(ValueError, match="cached masks"):
            a.greedy_step(ready, agent.fixed, frames[:, :32, :32])


@pytest.mark.slow
def test_fields_lr_0_keeps_them_and_trains_as_the_vrbfn_control(tmp_path):
    learned = T.train(_cfg(tmp_path, "--method", "vrbfn_learned", "--vrbfn.lr", "0"), quiet, False)
    control = _cfg(tmp_path, "--method", "vrbfn", "--label", "trainable_ppo", *TRAINABLE_PPO)
    T.train(control, log=quiet, progress=False)
    cfg = _cfg(tmp_path, "--method", "vrbfn_learned", "--vrbfn.lr", "0")
    state, _ = final_params(learned.path, cfg)
    start = A.build(C.resolve(cfg)).state.params.trunk
    chex.assert_trees_all_equal(state.params.trunk, start)  # bit for bit
    snaps = rundir.read_fields(learned.path)
    assert sorted(snaps) == list(range(9))
    chex.assert_trees_all_equal(snaps[8], snaps[0])
    a = rundir.read_metrics(learned.path)
    b = rundir.read_metrics(rundir.run_path(control))
    for k in ("loss", "policy_loss", "value_loss", "entropy", "grad_norm"):
        x, y = (np.array([float(r[k]) for r in rows]) for rows in (a, b))
        np.testing.assert_allclose(x, y, rtol=2e-4, atol=1e-6, err_msg=k)
    assert [r["episodes"] for r in a] == [r["episodes"] for r in b]


@pytest.mark.slow
def test_learned_fields_move_are_snapshotted_and_resume_bit_identically(tmp_path):
    args = [*EIGHT, "--method", "vrbfn_learned", "--vrbfn.lr", "0.01", "--num-workers", "1"]
    pa, pb, cfg = killed_and_resumed(args, tmp_path)
    (state_a, meta_a), (state_b, meta_b) = final_params(pa, cfg), final_params(pb, cfg)
    chex.assert_trees_all_equal(state_a, state_b)
    assert meta_a == meta_b
    assert numbers(rundir.read_metrics(pa)) == numbers(rundir.read_metrics(pb))
    snaps_a, snaps_b = rundir.read_fields(pa), rundir.read_fields(pb)
    chex.assert_trees_all_equal(snaps_a, snaps_b)
    first, last = snaps_a[0], snaps_a[8]
    assert np.abs(last.mu_xy - first.mu_xy).max() > 1e-3  # the fields moved
    assert last.mu_xy.min() >= 0 and last.mu_xy.max() <= 1 and last.sigma_xy.min() > 0
    end = extract.from_free(state_a.params.trunk["params"]["fields"])
    np.testing.assert_array_equal(np.asarray(end.mu_xy), last.mu_xy)


def _bright_and_dark(n=6):
    """Frames of one grey level (0.5 on every channel), and fields of which the odd ones sit
    far from it in colour (mu_z = 1, sigma_z = 0.1: activation exp(-12.5), dark at 0.01)."""
    frames = np.full((20, 8, 8, 3), 128, np.uint8)
    rbf = extract.init(jax.random.key(0), n, 3, sigma_z=0.1)
    mu_z = np.full((n, 3), 128 / 255, np.float32)
    mu_z[1::2] = 1.0
    return frames, rbf._replace(mu_z=jnp.asarray(mu_z))


def test_prune_keeps_exactly_the_fields_whose_peak_reaches_tau():
    frames, rbf = _bright_and_dark()
    out = dark.prune(rbf, frames, 0.01)
    assert out.report["kept"] == [0, 2, 4] and out.report["dark"] == [1, 3, 5]
    np.testing.assert_array_equal(out.rbf.mu_xy, np.asarray(rbf.mu_xy)[[0, 2, 4]])
    peaks = dark.peaks(rbf, frames)
    assert (peaks[[0, 2, 4]] >= 0.01).all() and (peaks[[1, 3, 5]] < 0.01).all()


def test_regenerate_redraws_only_the_dark_fields_from_the_key():
    frames, rbf = _bright_and_dark()

    def draw(key):  # fresh fields, all of the frames' colour: active on these frames
        fresh = extract.init(key, 6, 3)
        return fresh._replace(mu_z=jnp.full((6, 3), 128 / 255, jnp.float32))

    out = dark.regenerate(rbf, frames, 0.01, draw, jax.random.key(7))
    rep = out.report
    assert rep["dark"] == [1, 3, 5] and rep["rounds"] == 1 and rep["dark_after"] == []
    kept, redrawn = np.array([0, 2, 4]), np.array([1, 3, 5])
    np.testing.assert_array_equal(out.rbf.mu_xy[kept], np.asarray(rbf.mu_xy)[kept])
    fresh = draw(jax.random.fold_in(jax.random.key(7), 1))
    np.testing.assert_array_equal(out.rbf.mu_xy[redrawn], np.asarray(fresh.mu_xy)[redrawn])
    assert (dark.peaks(out.rbf, frames) >= 0.01).all()
    never = dark.regenerate(rbf, frames, 0.01, lambda k: rbf, jax.random.key(7))
    assert never.report["rounds"] == dark.ROUNDS and never.report["dark_after"] == [1, 3, 5]


def test_dark_fields_are_measured_on_training_seeds_only(tmp_path, monkeypatch):
    seen = []
    real = dark.random_frames

    def spy(plan, seed, n, rng, act=None):
        seen.append((list(seed), n))
        return real(plan, seed, n, rng, act)

    monkeypatch.setattr(dark, "random_frames", spy)
    cfg = _cfg(tmp_path, "--vrbfn.prune", "0.01")
    agent = A.build(C.resolve(cfg))
    assert seen == [([cfg.seed, 0, 0], dark.FRAMES)]
    assert seen[0][0] == T._env_seed(cfg, 0)  # the envs' first training reset
    assert seen[0][0][1] != evaluate.EVAL_BRANCH
    kept = agent.report["kept"]
    assert agent.fixed["rbf"].num_fields == len(kept) < 334
    assert agent.acting.inputs.shape == (len(kept) * 3,)  # heads on the fields kept
    again = A.build(C.resolve(cfg))  # a resumed run draws the same
    chex.assert_trees_all_equal(again.fixed, agent.fixed)
    # Learned fields start from the same pruned draw.
    learned = A.build(
        C.resolve(_cfg(tmp_path, "--vrbfn.prune", "0.01", "--method", "vrbfn_learned"))
    )
    assert learned.report == agent.report
    start = extract.from_free(learned.state.params.trunk["params"]["fields"])
    np.testing.assert_allclose(start.mu_xy, agent.fixed["rbf"].mu_xy, rtol=1e-6, atol=1e-6)


@pytest.mark.slow
def test_pruned_and_redrawn_runs_record_their_fields(tmp_path):
    for flag, label in (("--vrbfn.prune", "pruned"), ("--vrbfn.regenerate", "redrawn")):
        cfg = _cfg(tmp_path, flag, "0.01", "--label", label, "--steps", "128")
        out = T.train(cfg, log=quiet, progress=False)
        rec = json.loads((out.path / "fields.json").read_text())
        assert rec["tau"] == 0.01 and rec["frames"] == dark.FRAMES and "record" in rec
        assert rec["mode"] == flag.split(".")[1]
        snaps = rundir.read_fields(out.path)
        assert list(snaps) == [0]  # fixed fields: as drawn
        fixed = A.build(C.resolve(cfg)).fixed["rbf"]
        np.testing.assert_array_equal(snaps[0].mu_xy, np.asarray(fixed.mu_xy))


@pytest.mark.parametrize(
    "args, match",
    [
        (["--vrbfn.prune", "1.5"], "--vrbfn.prune 1.5: tau must be in [0, 1)"),
        (["--vrbfn.regenerate=-0.1"], "--vrbfn.regenerate -0.1: tau must be in [0, 1)"),
        (["--method", "cnn", "--vrbfn.prune", "0.01"], "applies to METHOD=vrbfn or vrbfn_learned"),
        (["--vrbfn.prune", "0.01", "--vrbfn.regenerate", "0.01"], "exclude each other"),
        (["--method", "vrbfn_learned", "--vrbfn.lr=-1"], "learning rate must be >= 0"),
        (["--vrbfn.lr", "0.1"], "trains the fields of METHOD=vrbfn_learned only"),
        (["--method", "vrbfn_learned", "--vrbfn.tile", "8"], "learned ones move"),
    ],
)
def test_bad_field_settings_exit_2_with_one_line(args, match, capsys):
    exits_2_with_one_line(args, match, capsys)


@pytest.mark.parametrize(
    "var, flag, label",
    [
        ("PRUNE", "--vrbfn.prune 0.01", "prune0.01"),
        ("REGENERATE", "--vrbfn.regenerate 0.2", "regenerate0.2"),
    ],
)
def test_make_exp_passes_the_dark_field_settings_with_a_label_of_their_own(var, flag, label):
    value = flag.split()[1]
    out = subprocess.run(
        ["make", "-n", "exp", f"{var}={value}"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    assert flag in out and f'--label "{label}"' in out
    plain = subprocess.run(
        ["make", "-n", "exp"], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout
    assert '--label ""' in plain and "--vrbfn.prune 0 " in plain


def test_the_fields_rate_is_compared_only_for_learned_fields():
    fixed = C.to_dict(C.defaults("vrbfn"))
    fixed["vrbfn"]["lr"] = 0.001  # saved under another default: the fixed run does not read it
    assert C.differences(fixed, C.to_dict(C.defaults("vrbfn"))) == []
    learned = C.to_dict(C.defaults("vrbfn_learned"))
    learned["vrbfn"]["lr"] = 0.001
    assert C.differences(learned, C.to_dict(C.defaults("vrbfn_learned"))) == [
        f"vrbfn.lr: 0.001 -> {C.VRBFNConfig.lr!r}"
    ]
