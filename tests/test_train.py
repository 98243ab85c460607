"""The training pipeline end to end, at a tiny scale: artefacts, resume, faults, bad input."""

import dataclasses
import json
import os
import time
import types
from pathlib import Path

import chex
import jax
import numpy as np
import pytest

from experiments import train as cli
from tests.conftest import SMALL, exits_2_with_one_line, final_params, numbers, quiet, run_cli
from vrbfn_jax import agent as A
from vrbfn_jax import config as C
from vrbfn_jax import evaluate as E
from vrbfn_jax import ppo, rundir
from vrbfn_jax import train as T


def _cfg(tmp_path, **kw) -> C.TrainConfig:
    cfg = cli.parse([*SMALL, "--runs", str(tmp_path / "runs")])
    return dataclasses.replace(cfg, **kw)


@pytest.mark.slow
def test_smoke_run_writes_every_artefact(tmp_path):
    cfg = _cfg(tmp_path)
    out = T.train(cfg, log=quiet, progress=False)
    assert out.status == "finished"
    p = out.path
    assert p == (tmp_path / "runs" / "hgs" / "vrbfn" / "seed0").resolve()
    conf = json.loads((p / "config.json").read_text())
    assert conf["config"]["env"] == "hgs" and conf["config"]["ppo"]["gamma"] == 0.99
    assert {"version", "record"} <= set(conf) and "resumes" not in conf
    made = conf["record"]
    assert {"command", "python", "commit", "dirty", "date", "wall_s", "machine"} <= set(made)
    assert {"cpu", "isa", "cpu_count", "platform", "versions", "type"} <= set(made["machine"])
    assert {"jax", "jaxlib", "vizdoom", "pybullet"} <= set(made["machine"]["versions"])
    rows = rundir.read_metrics(p)
    assert [int(r["update"]) for r in rows] == [1, 2, 3, 4, 5, 6]
    assert int(rows[-1]["env_steps"]) == 384
    assert set(rundir.CSV_FIELDS) == set(rows[0])
    assert np.isfinite(float(rows[-1]["loss"]))
    assert list((p / "tb").glob("events.out.tfevents.*"))
    assert rundir.Checkpoints(p).latest() == 6
    assert sorted(int(d.name) for d in (p / "checkpoints").iterdir() if d.name.isdigit()) == [
        2,
        4,
        6,
    ]  # the last 3 kept
    ev = json.loads((p / "eval.json").read_text())
    assert ev["episodes"] == 3 and ev["policy"] == "greedy"
    assert ev["record"]["date"] == made["date"] and ev["record"]["wall_s"] >= ev["wall_s"]
    assert 0 < ev["train_wall_s"] <= ev["record"]["wall_s"]
    assert not (p / ".lock").exists()  # released at the end
    assert {"mean", "std"} <= set(ev["native_return"]) and "length" in ev
    assert (p / "curve.png").read_bytes()[:4] == b"\x89PNG"

    # A finished run is not retrained: it says so and reports its eval.
    logs = []
    again = T.train(cfg, log=logs.append, progress=False)
    assert again.status == "already_done" and again.eval == out.eval
    assert again.eval == {k: v for k, v in ev.items() if k not in E.MADE}  # the file, unmade
    assert any("not retraining" in m for m in logs)

    # Re-evaluation with the sampling policy, without retraining.
    from experiments import evaluate as re_eval

    args = [*SMALL, "--runs", str(tmp_path / "runs"), "--eval-policy", "sample"]
    assert re_eval.main(args) == 0
    ev_s = json.loads((p / "eval_sample.json").read_text())
    assert ev_s["policy"] == "sample" and ev_s["episodes"] == 3


@pytest.mark.slow
def test_same_seed_same_result(tmp_path):
    a = T.train(_cfg(tmp_path / "a", eval_episodes=0), log=quiet, progress=False)
    b = T.train(_cfg(tmp_path / "b", eval_episodes=0), log=quiet, progress=False)
    assert numbers(rundir.read_metrics(a.path)) == numbers(rundir.read_metrics(b.path))


@pytest.mark.slow
def test_config_mismatch_refused_unless_overwrite(tmp_path):
    cfg = _cfg(tmp_path, eval_episodes=0)
    T.train(cfg, log=quiet, progress=False)
    other = dataclasses.replace(cfg, rollout_steps=64, ppo=dataclasses.replace(cfg.ppo, lr=1e-3))
    with pytest.raises(
        C.ConfigError,
        match=r"different config.*ppo\.lr: 0\.0003 -> 0\.001.*"
        r"rollout_steps: 32 -> 64.*--overwrite",
    ):
        T.train(other, log=quiet, progress=False)
    out = T.train(dataclasses.replace(other, overwrite=True), log=quiet, progress=False)
    assert out.status == "finished"
    assert rundir.read_config(out.path)["rollout_steps"] == 64


def test_how_envs_are_driven_is_not_compared():
    """Worker processes and CPU pinning change speed, not results: a run made before
    ``pin_cpus`` existed, or resumed with other settings, is the same run."""
    saved = C.to_dict(C.TrainConfig())
    del saved["pin_cpus"]
    assert C.differences(saved, C.to_dict(C.TrainConfig(pin_cpus=False, num_workers=2))) == []


def test_where_the_policy_acts_is_compared_and_old_runs_acted_here():
    """``actors`` changes the floats, so it is compared; a run saved before the field existed
    acted in the trainer's process, which is ``actors=0``."""
    saved = C.to_dict(C.TrainConfig())
    del saved["actors"]
    assert C.differences(saved, C.to_dict(C.TrainConfig())) == []
    assert C.differences(saved, C.to_dict(C.TrainConfig(actors=2))) == ["actors: 0 -> 2"]


def test_tiled_extraction_is_compared_and_old_runs_used_the_dense_masks():
    saved = C.to_dict(C.TrainConfig())
    del saved["vrbfn"]["tile"]
    assert C.differences(saved, C.to_dict(C.TrainConfig())) == []
    tiled = C.TrainConfig(vrbfn=C.VRBFNConfig(tile=8))
    assert C.differences(saved, C.to_dict(tiled)) == ["vrbfn.tile: 0 -> 8"]


@pytest.mark.slow
def test_a_tiled_run_learns_as_the_dense_one_and_resumes_bit_identically(tmp_path, monkeypatch):
    """The tiles are part of the checkpointed extractor: an interrupted tiled run resumes to
    the uninterrupted one's final state. The floats differ from the dense run's, by rounding."""
    tiled = C.VRBFNConfig(tile=8)
    dense = T.train(_cfg(tmp_path / "d", eval_episodes=0), log=quiet, progress=False)
    plain = T.train(_cfg(tmp_path / "a", eval_episodes=0, vrbfn=tiled), log=quiet, progress=False)
    cfg = _cfg(tmp_path / "b", eval_episodes=0, vrbfn=tiled)
    monkeypatch.setenv("VRBFN_FAULT", "sigint@4")  # at a checkpoint: no extra env reset
    assert T.train(cfg, log=quiet, progress=False).status == "interrupted"
    monkeypatch.delenv("VRBFN_FAULT")
    assert T.train(cfg, log=quiet, progress=False).status == "finished"
    final = final_params(plain.path, cfg)[0]
    chex.assert_trees_all_equal(final, final_params(rundir.run_path(cfg), cfg)[0])
    assert numbers(rundir.read_metrics(plain.path)) == numbers(
        rundir.read_metrics(rundir.run_path(cfg))
    )
    base = final_params(dense.path, _cfg(tmp_path / "d", eval_episodes=0))[0]
    w_tiled = np.asarray(final.params.actor["params"]["Dense_0"]["kernel"])
    w_dense = np.asarray(base.params.actor["params"]["Dense_0"]["kernel"])
    assert not np.array_equal(w_tiled, w_dense)
    np.testing.assert_allclose(w_tiled, w_dense, atol=1e-3)


def test_only_the_methods_own_section_is_compared():
    saved = C.to_dict(C.TrainConfig(method="vrbfn"))
    other_auto = C.TrainConfig(method="vrbfn", auto=C.AutoConfig(epochs=3, plateau=0.0))
    assert C.differences(saved, C.to_dict(other_auto)) == []  # auto.* does not touch vrbfn
    other_rbf = C.TrainConfig(method="vrbfn", vrbfn=C.VRBFNConfig(num_fields=100))
    assert C.differences(saved, C.to_dict(other_rbf)) == ["vrbfn.num_fields: 334 -> 100"]
    auto = C.to_dict(C.TrainConfig(method="auto"))
    auto_other = C.to_dict(C.TrainConfig(method="auto", auto=C.AutoConfig(epochs=3)))
    assert C.differences(auto, auto_other) == ["auto.epochs: 12 -> 3"]
    del auto["auto"]["plateau"]  # a run made before the field existed
    assert "auto.plateau: None -> 0.05" in C.differences(
        auto, C.to_dict(C.TrainConfig(method="auto"))
    )


@pytest.mark.slow
def test_sigkill_then_resume_is_bit_identical(tmp_path):
    # One worker process: when the trainer is killed, the worker sees its pipe close and shuts
    # its simulators down.
    args = [*SMALL, "--eval-episodes", "0", "--num-workers", "1"]
    runs_a, runs_b = str(tmp_path / "a"), str(tmp_path / "b")
    plain = run_cli([*args, "--runs", runs_a], tmp_path)
    assert plain.returncode == 0, plain.stderr
    # Killed after update 3, i.e. after the checkpoint at 2 and one more metrics row.
    killed = run_cli([*args, "--runs", runs_b], tmp_path, {"VRBFN_FAULT": "kill@3"})
    assert killed.returncode == -9
    path_b = Path(runs_b).resolve() / "hgs" / "vrbfn" / "seed0"
    assert len(rundir.read_metrics(path_b)) == 3
    resumed = run_cli([*args, "--runs", runs_b], tmp_path)
    assert resumed.returncode == 0, resumed.stderr
    assert "resuming from the checkpoint at update 2" in resumed.stdout
    path_a = Path(runs_a).resolve() / "hgs" / "vrbfn" / "seed0"
    cfg = _cfg(tmp_path)
    state_a, meta_a = final_params(path_a, cfg)
    state_b, meta_b = final_params(path_b, cfg)
    jax.tree.map(np.testing.assert_array_equal, state_a, state_b)
    assert meta_a == meta_b
    assert numbers(rundir.read_metrics(path_a)) == numbers(rundir.read_metrics(path_b))


@pytest.mark.slow
@pytest.mark.parametrize("sig", ["sigint", "sigterm"])  # Ctrl-C, and a scheduler's preemption
def test_an_interrupt_saves_and_says_how_to_resume(tmp_path, sig):
    args = [*SMALL, "--eval-episodes", "0", "--runs", str(tmp_path / "runs")]
    out = run_cli(args, tmp_path, {"VRBFN_FAULT": f"{sig}@3"})
    assert out.returncode == 130, out.stderr
    assert "checkpoint saved at update 3" in out.stdout and "again to resume" in out.stdout
    assert "Traceback" not in out.stderr
    done = run_cli(args, tmp_path)
    assert done.returncode == 0 and "resuming from the checkpoint at update 3" in done.stdout


@pytest.mark.slow
@pytest.mark.parametrize("actors", ["0", "2"])
def test_ctrl_c_at_the_terminal_spares_the_simulators(tmp_path, actors):
    """A terminal's Ctrl-C reaches the whole process group, ViZDoom's engine processes too
    (they are the trainer's children when envs step in-process): only the trainer acts on it.
    Actor processes, in a session of their own, do not see it."""
    args = [*SMALL, "--eval-episodes", "0", "--runs", str(tmp_path / "runs"), "--actors", actors]
    out = run_cli(args, tmp_path, {"VRBFN_FAULT": "groupint@3"}, new_session=True)
    assert out.returncode == 130, out.stderr
    assert "checkpoint saved at update 3" in out.stdout
    assert "simulator died" not in out.stderr and "Traceback" not in out.stderr
    rows = rundir.read_metrics(tmp_path / "runs" / "hgs" / "vrbfn" / "seed0")
    assert [int(r["restarts"]) for r in rows] == [0, 0, 0]


@pytest.mark.slow
def test_nonfinite_loss_stops_and_keeps_last_checkpoint(tmp_path, monkeypatch):
    real = ppo.make_learner

    def poisoned(*a, **kw):
        learner = real(*a, **kw)
        calls = {"n": 0}

        def update(state, batch, key):
            calls["n"] += 1
            if calls["n"] == 3:
                batch = batch.replace(rewards=batch.rewards * np.nan)
            return learner.update(state, batch, key)

        return learner._replace(update=update)

    monkeypatch.setattr(T.ppo, "make_learner", poisoned)
    logs = []
    out = T.train(_cfg(tmp_path), log=logs.append, progress=False)
    assert out.status == "nonfinite"
    assert any("non-finite loss at update 3" in m and "update 2" in m for m in logs)
    assert rundir.Checkpoints(out.path).latest() == 2
    assert not (out.path / "eval.json").exists()


@pytest.mark.slow
def test_simulator_killed_mid_run_is_restarted_and_logged(tmp_path, monkeypatch):
    monkeypatch.setenv("VRBFN_FAULT", "simkill@2")
    with pytest.warns(UserWarning, match="simulator died"):
        out = T.train(_cfg(tmp_path, eval_episodes=0), log=quiet, progress=False)
    assert out.status == "finished"
    rows = rundir.read_metrics(out.path)
    assert [int(r["restarts"]) for r in rows] == [0, 0, 1, 1, 1, 1]


@pytest.mark.parametrize(
    "args, match",
    [
        (["--env", "pong"], "unknown ENV 'pong'; valid: dtc, hgs, mwh, loc, reach"),
        (
            ["--method", "cnnx"],
            "unknown METHOD 'cnnx'; valid: vrbfn, cnn, cnn_auto, auto, cnn_rdm, resnet, random",
        ),
        (["--seed", "abc"], "--seed"),
        (["--steps", "0"], "STEPS must be > 0"),
        (["--seed=-1"], "SEED must be >= 0, got -1"),
        (["--eval-policy", "max"], "valid: greedy, sample"),
        (["--method", "auto", "--auto.plateau", "1"], "auto.plateau must be in [0, 1), got 1.0"),
        (["--actors", "3"], "actors=3 must be 0 or divide num_envs=8"),
        (["--vrbfn.tile", "7"], "vrbfn.tile=7 must be 0 (dense masks) or divide obs_size=64"),
    ],
)
def test_bad_arguments_exit_2_with_one_line(args, match, capsys):
    exits_2_with_one_line(args, match, capsys)


def test_help_documents_fields(tmp_path):
    out = run_cli(["--help"], tmp_path)
    assert out.returncode == 0
    for flag in ("--env", "--seed", "--steps", "--eval-episodes", "--ppo.lr", "--vrbfn.num-fields"):
        assert flag in out.stdout


def test_progress_lines_average_the_episodes_since_the_last_line():
    plan = types.SimpleNamespace(num_updates=40, batch_steps=10)
    lines = []
    shown = T._Progress(plan, 0, False, lines.append)
    ep = lambda r: {"return": r, "native_return": 10 * r, "length": 5}  # noqa: E731
    row = lambda u: {"update": u, "env_steps": 10 * u, "steps_per_s": 100.0, "restarts": 0}  # noqa: E731
    shown.show(row(1), [ep(1.0)])
    shown.show(row(2), [ep(3.0), ep(5.0)])  # update 2 ends the first 5 % of 40: a line
    shown.show(row(3), [ep(100.0)])
    shown.show(row(4), [])  # the second line: only update 3's episode
    shown.show(row(5), [])
    shown.show(row(6), [])  # a line with no episode: said, not nan
    assert len(lines) == 3 and not any("nan" in m for m in lines)
    assert "return 3.000  native 30.00 over 3 episodes" in lines[0]
    assert "return 100.000  native 1000.00 over 1 episode" in lines[1]
    assert "no episode ended since the last line" in lines[2] and "update 6/40" in lines[2]

    bar = T._Progress(plan, 0, True, lines.append)  # the terminal's bar: the last 100 episodes
    bar.show(row(1), [])
    assert not bar.bar.postfix  # nothing ended yet: no nan shown
    for u in range(2, 5):
        bar.show(row(u), [ep(float(u))] * 60)
    bar.close()
    assert len(bar.window) == 100 and "ret=3.600" in bar.bar.postfix  # 40 of 3.0, 60 of 4.0


def test_summary_reports_success_and_the_table_2_outcome():
    from vrbfn_jax import evaluate

    eps = [
        {"native_return": r, "return": r, "length": 10, "success": r > 0}
        for r in (0.9, -4, -4, 0.8)
    ]
    out = evaluate.summarise(eps, with_success=True)
    assert out["episodes"] == 4 and out["success_rate"] == 0.5
    assert out["outcome"] == {"mean": 0.0, "std": 1.0}
    assert out["native_return"]["mean"] == pytest.approx(-1.575)
    assert "outcome" not in evaluate.summarise(eps, with_success=False)


def _corrupt(ckpt_dir: Path, update: int) -> None:
    for f in (ckpt_dir / str(update)).rglob("*"):
        if f.is_file() and "meta" not in f.parts:
            f.write_bytes(b"not a checkpoint")


@pytest.mark.slow
def test_a_corrupt_checkpoint_is_skipped_for_the_newest_good_one(tmp_path, monkeypatch, capsys):
    """The newest checkpoint unreadable: a warning names it, the run resumes from the one
    before and ends bit-identical to an uninterrupted run; none readable: one line, exit 1."""
    plain = T.train(_cfg(tmp_path / "a", eval_episodes=0), log=quiet, progress=False)
    cfg = _cfg(tmp_path / "b", eval_episodes=0)
    monkeypatch.setenv("VRBFN_FAULT", "sigint@5")
    assert T.train(cfg, log=quiet, progress=False).status == "interrupted"
    monkeypatch.delenv("VRBFN_FAULT")
    path = rundir.run_path(cfg)
    _corrupt(path / "checkpoints", 5)
    logged = []
    assert T.train(cfg, log=logged.append, progress=False).status == "finished"
    warning = next(m for m in logged if m.startswith("warning"))
    assert "checkpoint at update 5" in warning and "trying an older one" in warning
    assert any(m.startswith("resuming from the checkpoint at update 4") for m in logged)
    chex.assert_trees_all_equal(final_params(plain.path, cfg)[0], final_params(path, cfg)[0])

    # Every checkpoint of an unfinished run unreadable.
    args = [*SMALL, "--eval-episodes", "0", "--runs", str(tmp_path / "c")]
    monkeypatch.setenv("VRBFN_FAULT", "sigint@3")
    assert T.train(cli.parse(args), log=quiet, progress=False).status == "interrupted"
    monkeypatch.delenv("VRBFN_FAULT")
    for update in (2, 3):
        _corrupt(rundir.run_path(cli.parse(args)) / "checkpoints", update)
    capsys.readouterr()
    assert cli.main(args) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "none of the checkpoints" in err, err


def _engines(tag: str) -> set[int]:
    """The ViZDoom engines started under ``VRBFN_TEST_TAG=tag`` (they inherit the trainer's
    environment), so that other runs on the machine do not count."""
    import psutil

    out = set()
    for p in psutil.process_iter(["name"]):
        if p.info["name"] != "vizdoom":
            continue
        try:
            if p.environ().get("VRBFN_TEST_TAG") == tag:
                out.add(p.pid)
        except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
            pass
    return out


@pytest.mark.slow
@pytest.mark.parametrize("workers", ["0", "2"])
def test_a_killed_trainer_leaves_no_simulator_behind(tmp_path, workers):
    """SIGKILL gives the trainer no chance to close its games: the watchdog (``envs.reaper``)
    must, in the threaded mode (engines are the trainer's children) and the worker mode."""
    tag = f"{os.getpid()}-{workers}-{time.monotonic_ns()}"
    args = [*SMALL, "--eval-episodes", "0", "--num-workers", workers, "--runs", str(tmp_path)]
    out = run_cli(args, tmp_path, {"VRBFN_FAULT": "kill@1", "VRBFN_TEST_TAG": tag})
    assert out.returncode == -9, out.stderr
    deadline = time.monotonic() + 15
    while (left := _engines(tag)) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not left, f"{len(left)} ViZDoom engines outlived the trainer"


# The actor layout (``--actors``): each actor process acts and steps its own envs.
ACTORS = [*SMALL, "--eval-episodes", "0", "--actors", "2"]


@pytest.mark.slow
def test_actors_killed_trainer_resumes_bit_identically_and_leaves_no_simulator(tmp_path):
    """With actors, as in this process: same seed, same run; a SIGKILLed trainer's actors close
    their engines; the run resumed from its checkpoint equals the uninterrupted one."""
    runs_a, runs_b = str(tmp_path / "a"), str(tmp_path / "b")
    plain = run_cli([*ACTORS, "--runs", runs_a], tmp_path)
    assert plain.returncode == 0, plain.stderr
    tag = f"{os.getpid()}-actors-{time.monotonic_ns()}"
    killed = run_cli(
        [*ACTORS, "--runs", runs_b], tmp_path, {"VRBFN_FAULT": "kill@3", "VRBFN_TEST_TAG": tag}
    )
    assert killed.returncode == -9
    deadline = time.monotonic() + 15
    while (left := _engines(tag)) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not left, f"{len(left)} ViZDoom engines outlived the trainer"
    resumed = run_cli([*ACTORS, "--runs", runs_b], tmp_path)
    assert resumed.returncode == 0, resumed.stderr
    assert "resuming from the checkpoint at update 2" in resumed.stdout
    cfg = cli.parse([*ACTORS, "--runs", runs_a])
    state_a, meta_a = final_params(rundir.run_path(cfg), cfg)
    path_b = Path(runs_b).resolve() / "hgs" / "vrbfn" / "seed0"
    state_b, meta_b = final_params(path_b, cfg)
    chex.assert_trees_all_equal(state_a, state_b)
    assert meta_a == meta_b
    rows_a = numbers(rundir.read_metrics(rundir.run_path(cfg)))
    assert rows_a == numbers(rundir.read_metrics(path_b))
    # The same PPO, other floats than acting in this process (the config's docstring says why).
    here = T.train(_cfg(tmp_path / "here", eval_episodes=0), log=quiet, progress=False)
    rows_here = numbers(rundir.read_metrics(here.path))
    assert [r["env_steps"] for r in rows_a] == [r["env_steps"] for r in rows_here]
    assert rows_a != rows_here


@pytest.mark.parametrize(
    "fault, match", [("actorkill", "actor 0 died"), ("simkill", "simulator died")]
)
@pytest.mark.slow
def test_actors_a_dead_actor_or_simulator_is_replaced_and_logged(
    tmp_path, monkeypatch, fault, match
):
    monkeypatch.setenv("VRBFN_FAULT", f"{fault}@2")
    with pytest.warns(UserWarning, match=match):
        out = T.train(_cfg(tmp_path, eval_episodes=0, actors=2), log=quiet, progress=False)
    assert out.status == "finished"
    rows = rundir.read_metrics(out.path)
    assert [int(r["restarts"]) for r in rows] == [0, 0, 1, 1, 1, 1]


def test_a_checkpoint_of_the_layout_before_params_restores_into_this_one(tmp_path):
    # Checkpoints written before the train state held one Params pytree kept the heads' and
    # the trunk's params in fields of their own, the optimiser's state over a dict of them.
    cfg = _cfg(tmp_path)
    agent = A.build(C.resolve(cfg))
    p = agent.state.params
    heads = {"actor": p.actor, "critic": p.critic}
    old_state = {
        "actor_params": p.actor,
        "critic_params": p.critic,
        "opt_state": agent.learner.parts.tx.init(heads),
        "update_step": agent.state.update_step + 3,
        "env_steps": agent.state.env_steps + 192,
        "trunk_params": {},
    }
    path = rundir.run_path(cfg)
    ck = rundir.Checkpoints(path)
    ck.save(3, {"state": old_state, "fixed": agent.fixed, "key": agent.key}, {"update": 3})
    like = {"state": agent.state, "fixed": agent.fixed, "key": agent.key}
    with pytest.raises(Exception):  # noqa: B017 - Orbax's own error for a tree of another shape
        ck.restore(3, like)
    tree, meta = ck.restore(3, like, E.upgrade_checkpoint)
    ck.close()
    assert meta == {"update": 3}
    assert int(tree["state"].update_step) == 3 and int(tree["state"].env_steps) == 192
    chex.assert_trees_all_equal(tree["state"].params, agent.state.params)
    chex.assert_trees_all_equal(tree["state"].opt_state, agent.state.opt_state)
