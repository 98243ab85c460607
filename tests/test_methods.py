"""The paper's baselines: layers against their formulas, ResNet18 against torchvision, parameter
counts, what trains and what stays frozen, auto's pretraining cache, and each method through
the real pipeline at a tiny budget."""

import dataclasses
import json
import shutil

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import train as cli
from tests.conftest import (
    SMALL,
    final_params,
    killed_and_resumed,
    numbers,
    quiet,
    restore_last,
    run_cli,
)
from vrbfn_jax import agent as A
from vrbfn_jax import cnn, ppo, pretrain, resnet, rundir
from vrbfn_jax import config as C
from vrbfn_jax import train as T
from vrbfn_jax.networks import ActionSpec, param_count

HGS = ActionSpec("discrete", 4)
# A tiny pretraining: 96 frames, 2 epochs of 5 steps, no early stop.
TINY_AUTO = [
    *("--auto.frames", "96", "--auto.epochs", "2", "--auto.batch-size", "16"),
    *("--auto.plateau", "0"),
]


def _frames(n, seed=0, size=64):
    return jnp.asarray(np.random.default_rng(seed).integers(0, 256, (n, size, size, 3), np.uint8))


# -- layers against lax's formulas -----------------------------------------------------------


@pytest.mark.parametrize("k, s, c_in, size", [(8, 4, 3, 64), (3, 2, 32, 15), (3, 2, 64, 7)])
def test_im2col_conv_matches_lax(k, s, c_in, size):
    x = jax.random.normal(jax.random.key(0), (2, size, size, c_in))
    layer = cnn.Conv(16, k, s)
    p = layer.init(jax.random.key(1), x)
    p = {"params": {**p["params"], "bias": jax.random.normal(jax.random.key(2), (16,))}}
    want = cnn.conv_reference(x, p["params"]["kernel"], p["params"]["bias"], s)
    np.testing.assert_allclose(layer.apply(p, x), want, atol=1e-5)


@pytest.mark.parametrize("k, s, size", [(8, 4, 15), (3, 2, 3), (3, 2, 7)])
def test_col2im_conv_transpose_matches_lax(k, s, size):
    y = jax.random.normal(jax.random.key(0), (2, size, size, 8))
    layer = cnn.ConvTranspose(5, k, s)
    p = layer.init(jax.random.key(1), y)
    want = cnn.conv_transpose_reference(y, p["params"]["kernel"], p["params"]["bias"], s)
    got = layer.apply(p, y)
    assert got.shape == (2, (size - 1) * s + k, (size - 1) * s + k, 5)
    np.testing.assert_allclose(got, want, atol=1e-5)
    # The hand-written gradient (col2im's transpose is im2col) against autodiff of lax's, with
    # a non-constant cotangent, as a reconstruction loss gives.
    target = jax.random.normal(jax.random.key(3), got.shape)

    def loss(apply):
        return lambda p, y: jnp.mean((apply(p, y) - target) ** 2)

    ref = lambda p, y: cnn.conv_transpose_reference(  # noqa: E731
        y, p["params"]["kernel"], p["params"]["bias"], s
    )
    g_ours = jax.grad(loss(layer.apply), argnums=(0, 1))(p, y)
    g_lax = jax.grad(loss(ref), argnums=(0, 1))(p, y)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, atol=1e-5), g_ours, g_lax)


def test_encoder_decoder_shapes():
    frames = _frames(2)
    enc = cnn.Encoder()
    latent = enc.apply(enc.init(jax.random.key(0), frames), frames)
    assert latent.shape == (2, 576) and cnn.latent_side(64) == 3
    ae = cnn.AutoEncoder()
    p = ae.init(jax.random.key(0), frames)
    assert ae.apply(p, frames).shape == (2, 64, 64, 3)
    assert ae.apply(p, frames, method=cnn.AutoEncoder.encode).shape == (2, 512)


# -- ResNet18 against torchvision ------------------------------------------------------------


@pytest.mark.slow
def test_resnet_matches_torchvision(resnet_weights):
    import torch

    net, path = resnet_weights
    net.fc = torch.nn.Identity()
    frames = np.asarray(_frames(4, seed=3))
    x = torch.from_numpy(frames.copy()).permute(0, 3, 1, 2).float() / 255.0
    mean = torch.tensor(resnet.IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(resnet.IMAGENET_STD).view(1, 3, 1, 1)
    with torch.no_grad():
        want = net((x - mean) / std).numpy()
    params = resnet.load(path)
    got = np.asarray(resnet.features(params, frames))
    assert got.shape == (4, 512) and got.dtype == np.float32
    np.testing.assert_allclose(got, want, atol=1e-4, rtol=1e-4)
    # uint8 and [0, 1] float frames give the same features.
    np.testing.assert_allclose(resnet.features(params, frames / 255.0), got, atol=1e-5, rtol=1e-5)


def test_benchmark_resnet_weights_have_torchvision_names_and_shapes(tmp_path, resnet_weights):
    """bench_methods times resnet on random weights: they must be a real resnet18's layout."""
    from safetensors.numpy import load_file

    from experiments.bench.methods import random_resnet_weights

    ours = load_file(str(random_resnet_weights(tmp_path / "random.safetensors")))
    theirs = load_file(str(resnet_weights[1]))
    theirs = {k: v for k, v in theirs.items() if not k.startswith("fc.")}
    assert {k: v.shape for k, v in ours.items()} == {
        k: v.shape for k, v in theirs.items() if not k.endswith("num_batches_tracked")
    }


def test_resnet_load_refuses_a_missing_or_foreign_file(tmp_path):
    from safetensors.numpy import save_file

    with pytest.raises(FileNotFoundError, match="convert_resnet"):
        resnet.load(tmp_path / "nope.safetensors")
    save_file({"w": np.zeros(3, np.float32)}, str(tmp_path / "other.safetensors"))
    with pytest.raises(ValueError, match="not a torchvision resnet18"):
        resnet.load(tmp_path / "other.safetensors")


def test_resnet_without_weights_exits_2_with_how_to(capsys, monkeypatch):
    monkeypatch.delenv(C.RESNET_ENV_VAR, raising=False)
    assert cli.main(["--method", "resnet"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert "experiments.tools.convert_resnet" in err and C.RESNET_ENV_VAR in err


# -- parameter counts, against the paper's (section 5) ---------------------------------------


def _heads_and_trunk(method: A.Method, obs_shape=(64, 64, 3)) -> int:
    """The trainable parameters, counted on shapes alone (no init runs or compiles)."""
    learner = ppo.make_learner(
        ppo.PPOConfig(), HGS, 10, trunk=method.trunk, trunk_lr=method.trunk_lr
    )
    drawn = jax.eval_shape(lambda k: method.init(k, obs_shape), jax.random.key(0))
    spec = A.input_spec(method, drawn.fixed, obs_shape)
    init = lambda k, t: learner.init(k, spec.shape, spec.dtype, t)  # noqa: E731
    state = jax.eval_shape(init, jax.random.key(0), drawn.trunk)
    return sum(A.trainable_params(state).values())


def test_trainable_parameter_counts():
    ae = cnn.AutoEncoder()
    ae_params = jax.eval_shape(
        ae.init, jax.random.key(0), jax.ShapeDtypeStruct((1, 64, 64, 3), jnp.uint8)
    )
    cases = {
        "vrbfn": (A.vrbfn(C.VRBFNConfig()), 257_413),
        # The same heads, and the fields: 334 x (2 + 2 + 3 + 3).
        "vrbfn_learned": (A.vrbfn_learned(C.VRBFNConfig()), 257_413 + 3_340),
        "cnn": (A.cnn_trainable("cnn", 1.0, 64), 209_957),
        "cnn_auto": (A.cnn_trainable("cnn_auto", 1.0, 64), 271_496),
        "cnn_rdm": (A.cnn_rdm(0.1), 148_357),
        "auto": (A.auto(lambda: ae_params, 512, 64), 131_973),
    }
    for name, (method, want) in cases.items():
        assert _heads_and_trunk(method) == want, name
    # resnet: two 512 -> 128 heads, like auto.
    learner = ppo.make_learner(ppo.PPOConfig(), HGS, 10)
    st = jax.eval_shape(lambda k: learner.init(k, (512,)), jax.random.key(0))
    assert param_count(st.params.actor) + param_count(st.params.critic) == 131_973


def test_cnn_rdm_weights_are_normal_with_the_paper_std():
    fixed = A.cnn_rdm(0.1).init(jax.random.key(0), (64, 64, 3)).fixed
    w = np.concatenate([np.ravel(x) for x in jax.tree.leaves(fixed) if np.ndim(x) == 4])
    assert abs(w.std() - 0.1) < 0.005 and abs(w.mean()) < 0.005


# -- what trains and what stays frozen -------------------------------------------------------


def _batch(obs, t=4, b=16, seed=0):
    rng = np.random.default_rng(seed)
    z = lambda: jnp.asarray(rng.normal(size=(t, b)).astype(np.float32))
    return ppo.Batch(
        obs=obs.reshape(t, b, *obs.shape[1:]),
        actions=jnp.asarray(rng.integers(0, 4, (t, b)), jnp.int32),
        log_probs=jnp.full((t, b), -np.log(4.0), jnp.float32),
        values=z(),
        rewards=z(),
        next_values=z(),
        terminated=jnp.zeros((t, b), bool),
        truncated=jnp.zeros((t, b), bool),
    )


@pytest.mark.slow
def test_trainable_encoder_changes_and_decoder_gets_gradient():
    frames = _frames(64)
    for name in ("cnn", "cnn_auto"):
        m = A.cnn_trainable(name, 1.0, 64)
        learner = ppo.make_learner(ppo.PPOConfig(), HGS, 10, trunk=m.trunk, aux_coef=1.0)
        state = learner.init(jax.random.key(0), (64, 64, 3), jnp.uint8)
        new, metrics = learner.update(state, _batch(frames), jax.random.key(1))
        before, after = jax.tree.leaves(state.params.trunk), jax.tree.leaves(new.params.trunk)
        assert all(not np.array_equal(a, b) for a, b in zip(before, after, strict=True)), name
        assert np.isfinite(metrics["recon_loss"]) == (name == "cnn_auto")
    # cnn_auto: the decoder's params move, so the reconstruction loss reaches them.
    dec = lambda s: s.params.trunk["params"]["decoder"]
    assert not any(
        np.array_equal(a, b)
        for a, b in zip(jax.tree.leaves(dec(state)), jax.tree.leaves(dec(new)), strict=True)
    )


@pytest.mark.slow
def test_cnn_auto_loss_includes_the_weighted_reconstruction_term():
    frames = _frames(64)
    trunk = cnn.ConvAuto()
    losses = {}
    # One minibatch step: the metrics are the loss at the initial params, before any change.
    one_step = ppo.PPOConfig(epochs=1, num_minibatches=1)
    for coef in (0.0, 2.0):
        learner = ppo.make_learner(one_step, HGS, 10, trunk=trunk, aux_coef=coef)
        state = learner.init(jax.random.key(0), (64, 64, 3), jnp.uint8)
        _, metrics = learner.update(state, _batch(frames), jax.random.key(1))
        losses[coef] = metrics
    recon = float(losses[0.0]["recon_loss"])
    assert recon > 0 and float(losses[2.0]["recon_loss"]) == recon
    gap = float(losses[2.0]["loss"] - losses[0.0]["loss"])
    np.testing.assert_allclose(gap, 2.0 * recon, rtol=1e-5)


# -- the pipeline, every method --------------------------------------------------------------


def _cfg(tmp_path, method, *extra):
    return cli.parse([*SMALL, "--runs", str(tmp_path / "runs"), "--method", method, *extra])


@pytest.mark.slow
@pytest.mark.parametrize("method", ["cnn", "cnn_auto", "cnn_rdm", "auto"])
def test_each_method_trains_and_evaluates(tmp_path, method):
    extra = TINY_AUTO if method == "auto" else []
    out = T.train(_cfg(tmp_path, method, *extra), log=quiet, progress=False)
    assert out.status == "finished"
    p = out.path
    assert p == (tmp_path / "runs" / "hgs" / method / "seed0").resolve()
    rows = rundir.read_metrics(p)
    assert len(rows) == 6 and np.isfinite(float(rows[-1]["loss"]))
    assert np.isfinite(float(rows[-1]["recon_loss"])) == (method == "cnn_auto")
    ev = json.loads((p / "eval.json").read_text())
    assert ev["episodes"] == 3 and ev["policy"] == "greedy"
    assert (p / "curve.png").exists()
    assert not (p / "fields.npz").exists()  # no receptive fields to keep
    saved = rundir.read_config(p)
    assert saved["method"] == method
    # End-to-end methods take the Atari update size; frozen ones the pipeline's.
    assert saved["ppo"]["epochs"] == (4 if method in C.TRAINABLE else 10)


@pytest.mark.slow
def test_frozen_extractor_is_bit_identical_after_training(tmp_path):
    cfg = _cfg(tmp_path, "cnn_rdm")
    T.train(dataclasses.replace(cfg, eval_episodes=0), log=quiet, progress=False)
    agent, tree, _ = restore_last(rundir.run_path(cfg), cfg)
    chex.assert_trees_all_equal(tree["fixed"], agent.fixed)
    assert not np.array_equal(
        tree["state"].params.actor["params"]["Dense_0"]["kernel"],
        agent.state.params.actor["params"]["Dense_0"]["kernel"],
    )


@pytest.mark.slow
def test_resnet_method_runs_with_weights(tmp_path, resnet_weights):
    _, weights = resnet_weights
    cfg = _cfg(tmp_path, "resnet", "--resnet.weights", str(weights), "--eval-episodes", "2")
    out = T.train(cfg, log=quiet, progress=False)
    assert out.status == "finished" and out.eval["episodes"] == 2
    assert rundir.read_config(out.path)["resnet"]["weights"] == str(weights.resolve())


@pytest.mark.slow
def test_random_method_writes_config_and_eval_only(tmp_path):
    out = T.train(_cfg(tmp_path, "random", "--eval-episodes", "4"), log=quiet, progress=False)
    p = out.path
    assert sorted(x.name for x in p.iterdir()) == ["config.json", "eval.json"]
    ev = json.loads((p / "eval.json").read_text())
    assert ev["episodes"] == 4 and ev["policy"] == "uniform"
    again = T.train(_cfg(tmp_path, "random", "--eval-episodes", "4"), log=quiet, progress=False)
    assert again.status == "already_done"


@pytest.mark.slow
@pytest.mark.parametrize("method", ["cnn", "cnn_rdm"])
def test_sigkill_then_resume_is_bit_identical_per_method(tmp_path, method):
    args = [*SMALL, "--eval-episodes", "0", "--num-workers", "1", "--method", method]
    path_a, path_b, cfg = killed_and_resumed(args, tmp_path)
    (state_a, meta_a), (state_b, meta_b) = (final_params(p, cfg) for p in (path_a, path_b))
    chex.assert_trees_all_equal(state_a, state_b)
    assert meta_a == meta_b
    assert numbers(rundir.read_metrics(path_a)) == numbers(rundir.read_metrics(path_b))


# -- auto's pretraining ----------------------------------------------------------------------


@pytest.mark.slow
def test_pretraining_lowers_heldout_loss_and_is_cached(tmp_path):
    cfg = _cfg(tmp_path, "auto", *TINY_AUTO)
    logs = []
    path = pretrain.ensure(C.resolve(cfg), log=logs.append, progress=False)
    losses = json.loads((path / "losses.json").read_text())
    assert losses["heldout"][-1] < losses["heldout"][0]
    for f in ("frames.npy", "loss.png", "reconstructions.png", "config.json"):
        assert (path / f).exists(), f
    assert np.load(path / "frames.npy").shape == (96, 64, 64, 3)
    # Reused: nothing is gathered or trained again, for any PPO seed.
    again = []
    pretrain.ensure(C.resolve(dataclasses.replace(cfg, seed=3)), log=again.append, progress=False)
    assert again == []
    # The frozen features come from the cached params.
    params = pretrain.load(cfg)
    feats = A.auto(lambda: params, 512, 64).features(params, _frames(2))
    assert feats.shape == (2, 512)


@pytest.mark.slow
def test_pretraining_cache_with_another_config_is_refused(tmp_path):
    cfg = _cfg(tmp_path, "auto", *TINY_AUTO)
    pretrain.ensure(C.resolve(cfg), log=quiet, progress=False)
    other = dataclasses.replace(cfg, auto=dataclasses.replace(cfg.auto, lr=1e-3))
    with pytest.raises(C.ConfigError, match=r"different config.*auto\.lr.*--overwrite"):
        T.train(other, log=quiet, progress=False)
    assert not rundir.run_path(other).exists()  # nothing was started
    assert (pretrain.cache_path(cfg) / "losses.json").exists()  # nothing was lost


@pytest.mark.slow
def test_pretraining_resumes_after_an_interrupted_epoch(tmp_path, monkeypatch):
    cfg = _cfg(tmp_path, "auto", *TINY_AUTO)
    real_save = rundir.Checkpoints.save

    def save_then_die(self, step, tree, meta):
        real_save(self, step, tree, meta)
        if step == 1:
            raise KeyboardInterrupt

    monkeypatch.setattr(rundir.Checkpoints, "save", save_then_die)
    with pytest.raises(KeyboardInterrupt):
        pretrain.ensure(C.resolve(cfg), log=quiet, progress=False)
    monkeypatch.setattr(rundir.Checkpoints, "save", real_save)
    logs = []
    pretrain.ensure(C.resolve(cfg), log=logs.append, progress=False)
    assert any("resuming pretraining after epoch 1" in m for m in logs)
    assert not any("gathering" in m for m in logs)  # the frames were kept

    fresh = _cfg(tmp_path / "fresh", "auto", *TINY_AUTO)
    pretrain.ensure(C.resolve(fresh), log=quiet, progress=False)
    chex.assert_trees_all_equal(pretrain.load(cfg), pretrain.load(fresh))


@pytest.mark.slow
def test_pretraining_cache_without_its_checkpoints_is_rebuilt(tmp_path):
    # As a cache copied from results/ (records, no checkpoints): the pass is trained again, from
    # the kept frames, to the same params, instead of every PPO seed failing at load time.
    cfg = _cfg(tmp_path, "auto", *TINY_AUTO)
    path = pretrain.ensure(C.resolve(cfg), log=quiet, progress=False)
    before = pretrain.load(cfg)
    shutil.rmtree(path / "checkpoints")
    logs = []
    pretrain.ensure(C.resolve(dataclasses.replace(cfg, seed=1)), log=logs.append, progress=False)
    assert any("neither its checkpoint nor" in m and "pre-training again" in m for m in logs)
    assert not any("gathering" in m for m in logs)
    chex.assert_trees_all_equal(pretrain.load(cfg), before)


@pytest.mark.slow
def test_committed_pretraining_cache_serves_new_seeds_from_its_kept_autoencoder(tmp_path):
    # As a cache committed under results/: its records and autoencoder.safetensors, neither
    # checkpoints nor frames. A new PPO seed trains on the kept pass, pre-training nothing.
    from safetensors.numpy import load_file, save_file

    cfg = _cfg(tmp_path, "auto", *TINY_AUTO)
    path = pretrain.ensure(C.resolve(cfg), log=quiet, progress=False)
    before = pretrain.load(cfg)
    named = pretrain.names(cfg)  # the kept file, as an auto run that keeps its agent writes it
    shutil.rmtree(path / "checkpoints")
    (path / "frames.npy").unlink()
    kept_file = path / pretrain.KEPT
    tensors = load_file(str(kept_file))
    save_file(tensors, str(kept_file))  # a file written before the epoch was in its metadata
    logs = []
    out = T.train(dataclasses.replace(cfg, seed=1), log=logs.append, progress=False)
    assert out.status == "finished"
    assert not any("pre-training again" in m or "gathering" in m for m in logs)
    assert not (path / "checkpoints").exists()
    chex.assert_trees_all_equal(pretrain.load(cfg), before)
    assert pretrain.names(cfg)["sha256"] != named["sha256"]  # the rewritten file, not rebuilt
    # A kept file of another pass is not taken for the one this config uses.
    used = json.loads((path / "losses.json").read_text())["used"]
    save_file(tensors, str(kept_file), metadata={"epoch": str(used + 1)})
    logs = []
    pretrain.ensure(C.resolve(cfg), log=logs.append, progress=False)
    assert any("pre-training again" in m for m in logs)
    chex.assert_trees_all_equal(pretrain.load(cfg), before)


def test_pretraining_stops_at_the_heldout_plateau():
    h = [1.0, 0.5, 0.3, 0.29, 0.2]  # pass 3 gains 3.3 %
    assert pretrain.stop_epoch(h, 10, 0.05) == 3
    assert pretrain.stop_epoch(h, 10, 0.02) is None  # not yet: train on
    assert pretrain.stop_epoch(h, 4, 0.02) == 4  # the most epochs
    assert pretrain.stop_epoch(h, 2, 0.05) == 2  # the cap comes first
    assert pretrain.stop_epoch(h, 10, 0.0) is None  # plateau 0: epochs only
    assert pretrain.stop_epoch([1.0, 1.2], 10, 0.05) == 1  # a pass that made it worse
    assert pretrain.stop_epoch([1.0], 3, 0.05) is None


@pytest.mark.slow
def test_pretraining_length_reuses_the_cache_shorter_or_longer(tmp_path):
    two = _cfg(tmp_path / "a", "auto", *TINY_AUTO)
    three = dataclasses.replace(two, auto=dataclasses.replace(two.auto, epochs=3))
    pretrain.ensure(C.resolve(two), log=quiet, progress=False)
    p2 = pretrain.load(two)
    logs = []
    pretrain.ensure(
        C.resolve(three), log=logs.append, progress=False
    )  # not refused: trains one more
    assert any("resuming pretraining after epoch 2" in m for m in logs)
    assert sum("auto: epoch" in m for m in logs) == 1
    again = []
    pretrain.ensure(
        C.resolve(two), log=again.append, progress=False
    )  # a longer cache serves epoch 2
    assert not any("auto: epoch" in m or "gathering" in m for m in again)
    assert json.loads((pretrain.cache_path(two) / "losses.json").read_text())["used"] == 2
    chex.assert_trees_all_equal(pretrain.load(two), p2)
    straight = dataclasses.replace(three, runs=str(tmp_path / "b"))
    pretrain.ensure(C.resolve(straight), log=quiet, progress=False)
    chex.assert_trees_all_equal(pretrain.load(three), pretrain.load(straight))
    with pytest.raises(AssertionError):  # the two passes differ: the check can fail
        chex.assert_trees_all_equal(pretrain.load(three), p2)


def test_help_lists_the_methods(tmp_path):
    out = run_cli(["--help"], tmp_path)
    for m in C.METHODS:
        assert m in out.stdout
    assert "--auto.epochs" in out.stdout and "--resnet.weights" in out.stdout
