"""The kept agent (``agent.safetensors``): written at the end of training, small, and alone (with
``config.json``) enough to act: it repeats the run's evaluations exactly, greedy and sampled,
with no checkpoint, no critic and no optimiser state; a foreign or missing one is refused in
one line."""

import dataclasses
import json
import shutil

import numpy as np
import pytest
from safetensors import safe_open

from experiments import evaluate as eval_cli
from experiments.tools import keep_agent
from experiments.train import parse
from tests.conftest import SMALL, quiet
from tests.test_methods import TINY_AUTO
from vrbfn_jax import config as C
from vrbfn_jax import evaluate as E
from vrbfn_jax import kept, pretrain
from vrbfn_jax import train as T

# What the issue allows a kept agent: the actor and the trainable extractor, about 0.6 MB.
MAX_BYTES = 600_000


def _args(tmp_path, env, method, *extra):
    args = [a if a != "hgs" else env for a in SMALL]
    return [*args, "--method", method, "--runs", str(tmp_path / "runs"), *extra]


def _tensors(f) -> dict:
    with safe_open(str(f), framework="numpy") as st:
        return {k: st.get_tensor(k) for k in st.keys()}  # noqa: SIM118


@pytest.mark.slow
@pytest.mark.parametrize(
    "env, method",
    [("hgs", "vrbfn"), ("loc", "cnn_auto"), ("hgs", "cnn_rdm"), ("loc", "vrbfn_learned")],
)
def test_kept_agent_alone_repeats_both_evaluations(tmp_path, env, method):
    cfg = parse(_args(tmp_path, env, method))
    out = T.train(cfg, log=quiet, progress=False)
    f = out.path / kept.FILE
    assert 0 < f.stat().st_size < MAX_BYTES
    names = set(_tensors(f))
    assert all(n.split("/")[0] in kept.PARTS for n in names)
    assert not any(n.startswith("critic") or "decoder" in n for n in names)
    assert any(n.startswith("trunk/") for n in names) == (method in C.TRAINABLE)
    # The sampled evaluation of the trained state itself, critic and optimiser and all.
    sampled = dataclasses.replace(cfg, eval_policy="sample")
    full = E.load_trained(sampled, from_checkpoint=True)
    want = E.run_eval(full.plan, full.agent.acting, full.state, full.fixed, full.key)

    shutil.rmtree(out.path / "checkpoints")
    run = E.load_trained(sampled)
    assert run.state.params.critic == {} and run.state.opt_state == ()
    got = E.run_eval(run.plan, run.agent.acting, run.state, run.fixed, run.key)
    assert E.episode_differences(got, want) == []
    assert E.verify_kept(cfg, quiet) == []  # and eval.json, written by the training
    record = json.loads(safe_open(str(f), framework="numpy").metadata()["record"])
    assert record["python"].startswith("python -m") and {"commit", "machine"} <= set(record)


@pytest.mark.slow
def test_auto_agent_names_its_autoencoder_which_may_move_but_not_change(tmp_path, capsys):
    args = _args(tmp_path, "hgs", "auto", *TINY_AUTO)
    cfg = parse(args)
    out = T.train(cfg, log=quiet, progress=False)
    meta = safe_open(str(out.path / kept.FILE), framework="numpy").metadata()
    named = json.loads(meta["fixed"])
    cache = pretrain.cache_path(cfg)
    assert named["pretrained"] == "hgs/auto/pretrained/seed0"
    assert (cache / pretrain.KEPT).exists()
    assert not any(n.startswith("fixed/") for n in _tensors(out.path / kept.FILE))
    shutil.rmtree(out.path / "checkpoints")
    # A cache committed under another name is found by its file's sha256.
    moved = cache.with_name("seed0-somewhere")
    cache.rename(moved)
    assert E.verify_kept(cfg, quiet) == []
    # Another autoencoder under the name is not taken for it.
    (moved / pretrain.KEPT).write_bytes(b"x" + (moved / pretrain.KEPT).read_bytes()[1:])
    assert eval_cli.main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is in no cache under" in err[0] and "Traceback" not in err[0]


@pytest.mark.slow
def test_keep_agent_tool_rebuilds_the_file_from_the_checkpoint(tmp_path, capsys):
    args = _args(tmp_path, "hgs", "vrbfn")
    out = T.train(parse(args), log=quiet, progress=False)
    f = out.path / kept.FILE
    before = _tensors(f)
    f.unlink()  # a run trained before agents were kept
    assert keep_agent.main([*args, "--verify"]) == 0
    assert "eval.json: the same" in capsys.readouterr().out
    after = _tensors(f)
    assert set(after) == set(before)
    for k in before:
        np.testing.assert_array_equal(after[k], before[k])


@pytest.mark.slow
def test_a_foreign_unreadable_or_missing_agent_is_refused_in_one_line(tmp_path, capsys):
    args = _args(tmp_path, "hgs", "vrbfn")
    out = T.train(parse(args), log=quiet, progress=False)
    # seed 1's run directory holding seed 0's agent file (a copy gone wrong)
    other = _args(tmp_path, "hgs", "vrbfn", "--seed", "1")
    dest = out.path.parent / "seed1"
    shutil.copytree(out.path, dest)
    config = json.loads((dest / "config.json").read_text())
    config["config"]["seed"] = 1
    (dest / "config.json").write_text(json.dumps(config))
    shutil.rmtree(dest / "checkpoints")

    def refused(match):
        assert eval_cli.main(other) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and match in err[0] and "Traceback" not in err[0], err

    refused("holds another run's agent: seed '0' (run: '1')")
    (dest / kept.FILE).write_bytes(b"not safetensors")
    refused("is unreadable")
    (dest / kept.FILE).unlink()
    refused(f"has neither {kept.FILE} (the kept agent) nor checkpoints/")
