"""The studies of a trained run (paper, section 7), at a tiny scale on a tiny trained run."""

from __future__ import annotations

import json

import chex
import jax
import numpy as np
import pytest

from experiments.studies import noise as SN
from experiments.studies import resize as SR
from experiments.studies import sizes as SZ
from experiments.studies import sparsity as SP
from experiments.train import parse
from tests.conftest import SMALL, quiet
from vrbfn_jax import evaluate as E
from vrbfn_jax import record
from vrbfn_jax import train as T


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny trained and evaluated vrbfn run on hgs, shared by the studies: (args, outcome)."""
    args = [*SMALL, "--runs", str(tmp_path_factory.mktemp("studies") / "runs")]
    return args, T.train(parse(args), log=quiet, progress=False)


def test_inactive_is_the_max_below_tau():
    x = np.array([[0.0, 0.05, 0.3], [0.0, 0.15, 0.1]], np.float32)
    assert SP.inactive(x, 0.01).tolist() == [True, False, False]
    assert SP.inactive(x, 0.2).tolist() == [True, True, False]
    assert not SP.inactive(x, 0.0).any()  # nothing is below 0: tau 0 prunes nothing


@pytest.mark.slow
def test_sparsity_study_on_a_trained_run(trained, capsys):
    args, out = trained
    assert SP.main([*args, "--", "--frames", "24", "--taus", "0", "0.3"]) == 0
    rec = json.loads((out.path / "study_sparsity.json").read_text())
    assert rec["study"] == "sparsity" and rec["inputs"] == 1002 and rec["frames"] == 24
    shares = rec["inactive_share"]
    assert shares["run"][0] == 0.0 and 0.0 <= shares["run"][1] <= 1.0
    assert len(shares["per_seed"]) == 5 and len(shares["mean"]) == 2
    # The run's extractor is seed 0's: the same share.
    assert shares["per_seed"][0] == shares["run"]
    # tau 0 removes nothing: the same test episodes as eval.json, to the last digit.
    assert rec["pruned"][0]["inactive"] == 0
    assert rec["pruned"][0]["eval"] | {"wall_s": 0} == out.eval | {"wall_s": 0}
    made = rec["record"]  # the study's own record: command, code, date, wall time, machine
    assert made["python"].startswith("python -m experiments.studies.sparsity")
    assert made["machine"]["cpu"] == record.cpu_model() and made["machine"]["isa"] == (
        record.isa_flags()
    )
    assert {"commit", "dirty", "date", "wall_s", "command"} <= set(made)
    assert not (out.path / ".lock").exists()  # the study's lock is gone with it

    # Pruning cuts exactly the dead inputs' rows from both heads (the checkpoint has a critic).
    run = E.load_trained(parse(args), from_checkpoint=True)
    dead = np.zeros(1002, bool)
    dead[::3] = True
    pruned = SP.prune(run.state, dead)
    for before, after in (
        (run.state.params.actor, pruned.params.actor),
        (run.state.params.critic, pruned.params.critic),
    ):
        k0, k1 = before["params"]["Dense_0"]["kernel"], after["params"]["Dense_0"]["kernel"]
        assert np.all(np.asarray(k1)[dead] == 0)
        np.testing.assert_array_equal(np.asarray(k1)[~dead], np.asarray(k0)[~dead])
        chex.assert_trees_all_equal(before["params"]["Dense_1"], after["params"]["Dense_1"])
    x = jax.random.uniform(jax.random.key(0), (4, 1002))
    y = x.at[:, dead].set(5.0)  # what the dead inputs carry no longer matters
    a = run.agent.learner.value
    chex.assert_trees_all_close(a(pruned, x), a(pruned, y), atol=1e-6)
    assert not np.allclose(a(run.state, x), a(run.state, y))


def test_sparsity_study_bad_flags_exit_2(tmp_path, capsys):
    args = [*SMALL, "--runs", str(tmp_path / "runs")]
    assert SP.main([*args, "--", "--frames", "0"]) == 2
    assert SP.main(args) == 2  # no run there yet
    err = capsys.readouterr().err.strip().splitlines()
    assert err[0].startswith("error: --frames must be >= 1") and "no run in" in err[1]


def test_noise_functions():
    frames = np.full((2, 64, 64, 3), 128, np.uint8)
    sp = SN.salt_pepper(frames, 0.25, np.random.default_rng(0))
    hit = np.any(sp != 128, axis=-1)
    assert 0.22 < hit.mean() < 0.28
    assert set(np.unique(sp[hit])) <= {0, 255} and np.all(sp[~hit] == 128)
    g = SN.gaussian(frames, 0.1, np.random.default_rng(0))
    assert g.dtype == np.uint8 and 20 < np.std(g.astype(float)) < 31  # 0.1 x 255 = 25.5
    np.testing.assert_array_equal(g, SN.gaussian(frames, 0.1, np.random.default_rng(0)))


@pytest.mark.slow
def test_noise_study_on_a_trained_run(trained):
    args, out = trained
    assert SN.main([*args, "--", "--gaussian", "0.5", "--salt-pepper", "0.5"]) == 0
    rec = json.loads((out.path / "study_noise.json").read_text())
    assert rec["study"] == "noise" and rec["episodes"] == 3
    for kind in ("gaussian", "salt_pepper"):
        levels = [p["level"] for p in rec["curves"][kind]]
        assert levels == [0.0, 0.5]
        # Level 0 is the clean test: eval.json's episodes exactly.
        assert rec["curves"][kind][0]["eval"] | {"wall_s": 0} == out.eval | {"wall_s": 0}
    assert (out.path / "study_noise.png").read_bytes()[:4] == b"\x89PNG"
    assert SN.main([*args, "--", "--salt-pepper", "2"]) == 2


@pytest.mark.slow
def test_resize_study_pairs_the_same_states(trained):
    args, out = trained
    assert SR.main([*args, "--", "--frames", "40"]) == 0
    rec = json.loads((out.path / "study_resize.json").read_text())
    assert rec["study"] == "resize" and rec["pairs"] == 40
    # 160 x 120 is what the run trained on: eval.json's episodes exactly.
    assert rec["evals"]["160x120"] | {"wall_s": 0} == out.eval | {"wall_s": 0}
    assert 0 < rec["image_mse"] < 0.05 and rec["feature_mse"] >= 0


@pytest.mark.slow
def test_paired_engines_that_part_are_caught(trained, monkeypatch):
    args, _ = trained
    run = E.load_trained(parse(args))
    import vrbfn_jax.envs.doom as doom

    calls = {"n": 0}
    original = doom.DoomEnv.step

    def drift(self, action):  # now and then the 320 x 240 engine gets another action
        calls["n"] += 1
        if self.resolution == (320, 240) and calls["n"] % 10 == 0:
            action = (action + 1) % self.action_space.n
        return original(self, action)

    monkeypatch.setattr(doom.DoomEnv, "step", drift)
    with pytest.raises(SR.NotTheSameStates, match="parted"):
        SR.paired_frames(parse(args), run, 200)


@pytest.mark.slow
def test_sizes_study_recomputes_the_masks(trained):
    args, out = trained
    assert SZ.main([*args, "--", "--sizes", "96"]) == 0
    rec = json.loads((out.path / "study_sizes.json").read_text())
    assert [s["size"] for s in rec["sizes"]] == [64, 96]
    assert rec["sizes"][0]["eval"] | {"wall_s": 0} == out.eval | {"wall_s": 0}
    assert rec["sizes"][1]["render"] == "320x240" and rec["sizes"][1]["eval"]["episodes"] == 3
    # At the trained size the recomputed masks are the run's own.
    run = E.load_trained(parse(args))
    chex.assert_trees_all_equal(SZ.fixed_at(run, "vrbfn", 64), run.fixed)
    cnn_args = [a if a != "vrbfn" else "cnn" for a in args] + ["--method", "cnn"]
    assert SZ.main([*cnn_args, "--", "--sizes", "96"]) == 2


def _ev(mean, std, n=2):
    stat = {"mean": mean, "std": std}
    return {"policy": "greedy", "episodes": n, "native_return": stat, "return": stat}


def test_study_tables_from_fixture_run_directories(tmp_path):
    from experiments import aggregate
    from experiments.reports import tables
    from tests.conftest import fixture_run

    root = tmp_path / "results"
    a = fixture_run(root, "dtc", "vrbfn", 0, [10.0, 20.0])
    b = fixture_run(root, "dtc", "vrbfn", 1, [30.0, 30.0])
    learned = fixture_run(root, "dtc", "vrbfn_learned", 1, [25.0, 25.0])
    for path, (m320, m160) in ((a, (5.0, 15.0)), (b, (7.0, 30.0)), (learned, (9.0, 9.0))):
        resize = {
            "evals": {"320x240": _ev(m320, 1.0), "160x120": _ev(m160, 1.0)},
            "image_mse": 0.01 if path == a else 0.03,
            "feature_mse": 0.002,
        }
        (path / "study_resize.json").write_text(json.dumps(resize))
    sparsity = {
        "taus": [0.01, 0.1],
        "inactive_share": {"run": [0.3, 0.5], "mean": [0.36, 0.51], "std": [0.01, 0.02]},
        "pruned": [{"tau": 0.01, "eval": _ev(18.0, 2.0)}, {"tau": 0.1, "eval": _ev(16.0, 0.0)}],
    }
    (a / "study_sparsity.json").write_text(json.dumps(sparsity))
    rows = "".join(f"{u},{1000 * u},{u * 1.5}\n" for u in range(1, 11))
    (a / "metrics.csv").write_text("update,env_steps,native_return_mean\n" + rows)

    runs = tables.find_runs([root])
    t3 = tables.table3(runs)
    c = t3.cells["vrbfn"]["dtc"]
    # 320 x 240: seeds of mean 5 and 7 (std 1 each, 2 episodes): pooled mean 6, std sqrt(2).
    assert c["mean"] == 6.0 and abs(c["std"] - 2**0.5) < 1e-12 and c["seeds"] == 2
    assert abs(c["image_mse"] - 0.02) < 1e-12 and c["trained_resolution_mean"] == 22.5
    assert t3.cells["vrbfn"]["hgs"] is None and t3.text["cnn"]["dtc"] == "no study"
    # The learned fields' row, after VRBFN's, only because a run of it has the study.
    assert t3.rows[:3] == ("vrbfn", "vrbfn_learned", "resnet")
    assert t3.cells["vrbfn_learned"]["dtc"]["mean"] == 9.0 and t3.paper["vrbfn_learned"] == {}
    assert "vrbfn_learned" not in tables.table3([r for r in runs if r.method == "vrbfn"]).rows
    t5 = tables.table5(runs)
    assert (
        t5.text["dtc %"]["0.01"] == "36% +- 1.0%" and t5.text["dtc %"]["0.2"] == "tau not studied"
    )
    assert t5.cells["dtc reward"]["0.1"]["mean"] == 16.0
    assert t5.cells["dtc reward"]["none"]["mean"] == 15.0  # eval.json of the runs studied: seed 0
    assert t5.text["hgs %"]["0.1"] == "no study"

    out = tmp_path / "tables"
    assert aggregate.main(["--roots", str(root), "--out", str(out)]) == 0
    md = (out / "tables.md").read_text()
    assert "## Table 3" in md and "## Table 5" in md and "figure9_vizdoom.png" in md
    first = {p.name: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert aggregate.main(["--roots", str(root), "--out", str(out)]) == 0
    assert {
        p.name: p.read_bytes() for p in out.rglob("*") if p.is_file()
    } == first  # the same files


@pytest.mark.slow
def test_every_study_runs_on_a_resnet_run(tmp_path, resnet_weights):
    """The method with no committed run (its ImageNet weights cannot be fetched offline), on
    random weights: each study writes its JSON, level 0 / the trained size / tau 0 give
    eval.json's episodes, and Table 4 runs on the resized input (global pooling)."""
    _, weights = resnet_weights
    args = [*SMALL, "--runs", str(tmp_path / "runs"), "--method", "resnet"]
    args += ["--resnet.weights", str(weights), "--steps", "128", "--eval-episodes", "1"]
    out = T.train(parse(args), log=quiet, progress=False)
    same = lambda ev: ev | {"wall_s": 0} == out.eval | {"wall_s": 0}
    assert SP.main([*args, "--", "--frames", "8", "--taus", "0", "0.3"]) == 0
    rec = json.loads((out.path / "study_sparsity.json").read_text())
    assert rec["inputs"] == 512 and same(rec["pruned"][0]["eval"])
    assert SN.main([*args, "--", "--gaussian", "0.5", "--salt-pepper", "0.5"]) == 0
    rec = json.loads((out.path / "study_noise.json").read_text())
    assert same(rec["curves"]["gaussian"][0]["eval"])
    assert SR.main([*args, "--", "--frames", "8"]) == 0
    rec = json.loads((out.path / "study_resize.json").read_text())
    assert same(rec["evals"]["160x120"]) and rec["feature_mse"] >= 0
    assert SZ.main([*args, "--", "--sizes", "96"]) == 0
    rec = json.loads((out.path / "study_sizes.json").read_text())
    assert same(rec["sizes"][0]["eval"]) and rec["sizes"][1]["eval"]["episodes"] == 1
