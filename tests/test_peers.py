"""make bench-peers: SB3's copy of the paper's CNN against ours, Sample Factory's task config,
the parts' bookkeeping (skip, merge, ratios on one machine type) and bad input."""

from __future__ import annotations

import json
from pathlib import Path

import jax
import numpy as np
import pytest

from experiments.bench import peers, sf_peer
from vrbfn_jax import cnn


def test_sb3_paper_cnn_matches_ours():
    import torch

    from experiments.bench.sb3_peer import PaperCNN, load_flax

    frames = np.random.default_rng(0).integers(0, 256, (3, 64, 64, 3), dtype=np.uint8)
    enc = cnn.Encoder()
    params = enc.init(jax.random.PRNGKey(1), frames)["params"]
    ours = np.asarray(enc.apply({"params": params}, frames))
    net = PaperCNN()
    load_flax(net, params)
    x = torch.from_numpy(frames).permute(0, 3, 1, 2).float() / 255.0  # what SB3 feeds it
    with torch.no_grad():
        theirs = net(x).numpy()
    assert theirs.shape == ours.shape == (3, 576)
    np.testing.assert_allclose(theirs, ours, rtol=1e-4, atol=1e-5)
    n_torch = sum(p.numel() for p in net.parameters())
    assert n_torch == sum(x.size for x in jax.tree_util.tree_leaves(params))


@pytest.mark.parametrize("task", sorted(sf_peer.TASKS))
def test_sample_factory_config_is_our_task(task, tmp_path):
    import vizdoom as vzd

    from vrbfn_jax.envs.doom import SCENARIOS

    path = sf_peer.write_config(task, str(tmp_path))
    text = open(path).read()
    assert "render_hud = true" in text
    assert (tmp_path / f"{SCENARIOS[task].cfg}.wad").exists()
    game = vzd.DoomGame()
    game.load_config(path)
    game.set_window_visible(False)
    game.set_sound_enabled(False)
    game.init()
    try:
        names = [b.name for b in game.get_available_buttons()]
        assert tuple(names) == SCENARIOS[task].buttons
        assert game.get_episode_timeout() == 2100
    finally:
        game.close()


def test_sample_factory_counts_frames():
    argv = sf_peer.sf_argv("hgs", 1000, "/tmp/x", 0)
    assert f"--train_for_env_steps={1000 * sf_peer.FRAME_SKIP}" in argv
    assert "--env=vrbfn_hgs" in argv


def test_score_matches_numpy():
    r = [1.0, 3.0, 2.0, 6.0]
    s = peers.score(returns=r)
    assert s["mean"] == pytest.approx(np.mean(r)) and s["std"] == pytest.approx(np.std(r))
    half = 1.96 * np.std(r) / 2
    assert s["ci95"] == pytest.approx([np.mean(r) - half, np.mean(r) + half])
    ours = peers.score(summary={"episodes": 4, "native_return": {"mean": 3.0, "std": 1.0}})
    assert ours["ci95"] == pytest.approx([3.0 - 0.98, 3.0 + 0.98])


def _part(tmp, task, peer, part, machine="A [1]", **fig):
    path = tmp / "peers" / task / f"{peer}-{part}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"record": {"machine": {"type": machine}}, **fig}))


def test_merge_ratios_only_on_one_machine_type(tmp_path):
    _part(tmp_path, "hgs", "ours_cnn", "throughput", steps_per_s=400.0)
    _part(tmp_path, "hgs", "sb3_our_cnn", "throughput", steps_per_s=100.0)
    _part(tmp_path, "hgs", "ours_vrbfn", "throughput", machine="B [2]", steps_per_s=1000.0)
    _part(tmp_path, "hgs", "sample_factory", "throughput", steps_per_s=200.0)
    ret = {"native_return": {"mean": 500.0}}
    _part(tmp_path, "hgs", "ours_cnn", "wall", **ret)
    _part(tmp_path, "hgs", "sample_factory", "wall", native_return={"mean": 1000.0})
    got = peers.merge(tmp_path)["ratios"]["hgs"]
    assert got["sb3_our_cnn/ours_cnn"] == {"steps_per_s": 0.25}
    assert got["sample_factory/ours_vrbfn"] == {"throughput": "n/a: other machine types"}
    assert got["sample_factory/ours_cnn"] == {
        "steps_per_s": 0.5,
        "score": 2.0,
        "score_difference": 500.0,
    }
    assert "sb3_cnn_policy/ours_cnn" not in got  # no part: no ratio


def test_wall_part_needs_its_throughput(tmp_path):
    with pytest.raises(peers.PeerError, match="throughput part first"):
        peers.wall("sb3_our_cnn", "dtc", 1.0, 10, tmp_path, tmp_path / "runs")


def test_a_failed_test_repeats_only_the_test(tmp_path, monkeypatch):
    _part(tmp_path, "dtc", "sample_factory", "throughput", steps_per_s=10.0)
    calls = []

    def run(cmd, log):
        calls.append(cmd[2])  # sf_peer.py's command: train or eval
        if cmd[2] == "eval" and calls.count("eval") == 1:
            raise peers.PeerError("eval exited 1")
        return 60.0, {"steps": 42} if cmd[2] == "train" else {"returns": [1.0, 3.0]}

    monkeypatch.setattr(peers, "_run", run)
    args = ("sample_factory", "dtc", 1.0, 2, tmp_path, tmp_path / "runs")
    with pytest.raises(peers.PeerError):
        peers.wall(*args)
    got = peers.wall(*args)
    assert calls == ["train", "eval", "eval"]
    assert got["steps"] == 42 and got["train_wall_s"] == 60.0
    assert got["native_return"]["mean"] == 2.0
    assert got["planned_from"] == "throughput" and got["first_plan"] is None


def _fake_sb3(trains: list, wall_s: float = 60.0):
    """A stand-in for ``_run`` on SB3's commands: each training writes its model file."""

    def run(cmd, log):
        out = Path(cmd[cmd.index("--out") + 1])
        if cmd[3] == "train":
            trains.append(out.parent.name)
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text("model")
            return wall_s, {"steps": int(cmd[cmd.index("--steps") + 1])}
        return 1.0, {"returns": [1.0, 3.0]}

    return run


def test_an_unfinished_training_starts_over(tmp_path, monkeypatch):
    """A stopped training's checkpoints are never resumed: the wall would time only the rest."""
    _part(tmp_path, "hgs", "sb3_our_cnn", "throughput", steps_per_s=100.0)
    stale = tmp_path / "runs" / "hgs" / "sb3_our_cnn" / "checkpoint_000001.pth"
    stale.parent.mkdir(parents=True)
    stale.write_text("from a stopped try")
    trains = []
    monkeypatch.setattr(peers, "_run", _fake_sb3(trains))
    got = peers.wall("sb3_our_cnn", "hgs", 1.0, 2, tmp_path, tmp_path / "runs")
    assert trains == ["sb3_our_cnn"] and not stale.exists()
    assert got["train_wall_s"] == 60.0 and got["steps"] == 6000


def test_redo_trains_again(tmp_path, monkeypatch):
    _part(tmp_path, "hgs", "sb3_our_cnn", "throughput", steps_per_s=100.0)
    trains = []
    monkeypatch.setattr(peers, "_run", _fake_sb3(trains))
    args = ("sb3_our_cnn", "hgs", 1.0, 2, tmp_path, tmp_path / "runs")
    peers.wall(*args)
    peers.wall(*args)  # finished: only tested again
    peers.wall(*args, redo=True)
    assert trains == ["sb3_our_cnn", "sb3_our_cnn"]


@pytest.mark.parametrize("first_wall, replanned", [(50.0, False), (70.0, False), (30.0, True)])
def test_a_training_off_its_minutes_is_planned_again(first_wall, replanned, tmp_path, monkeypatch):
    """A 1-minute part at 100 steps/s plans 6,000 steps; a training 50 % off (30 s) trains again
    for what its own speed (200 steps/s) gives in a minute, in a directory of its own; within
    20 % (50 or 70 s) it stands."""
    _part(tmp_path, "hgs", "sb3_our_cnn", "throughput", steps_per_s=100.0)
    trains, evals = [], []

    def run(cmd, log):
        if cmd[3] == "train":
            steps, out = int(cmd[cmd.index("--steps") + 1]), cmd[cmd.index("--out") + 1]
            trains.append((steps, out))
            return (first_wall if len(trains) == 1 else 55.0), {"steps": steps}
        evals.append(cmd[cmd.index("--out") + 1])
        return 1.0, {"returns": [1.0, 3.0]}

    monkeypatch.setattr(peers, "_run", run)
    got = peers.wall("sb3_our_cnn", "hgs", 1.0, 1, tmp_path, tmp_path / "runs")
    runs = tmp_path / "runs" / "hgs"
    if not replanned:
        assert trains == [(6000, str(runs / "sb3_our_cnn" / "model.zip"))]
        assert got["first_plan"] is None and got["train_wall_s"] == first_wall
        return
    again = str(runs / "sb3_our_cnn-replanned" / "model.zip")
    assert trains == [(6000, str(runs / "sb3_our_cnn" / "model.zip")), (12000, again)]
    assert evals == [again]  # the second plan's model is the one tested
    assert got["first_plan"] == {"steps": 6000, "train_wall_s": 30.0}
    assert got["steps"] == 12000 and got["train_wall_s"] == 55.0
    assert got["planned_from"] == "its first training's speed"
    trains.clear()
    assert peers.wall("sb3_our_cnn", "hgs", 1.0, 1, tmp_path, tmp_path / "runs") == got
    assert trains == []  # both trainings kept: a repeat only tests again


def test_done_parts_are_skipped(tmp_path, monkeypatch, capsys):
    _part(tmp_path, "dtc", "ours_vrbfn", "throughput", steps_per_s=1.0)
    monkeypatch.setattr(peers, "run_part", lambda *a: pytest.fail("ran a finished part"))
    args = ["--tasks", "dtc", "--peers", "ours_vrbfn", "--parts", "throughput"]
    args += ["--results", str(tmp_path)]
    assert peers.main(args) == 0
    assert "done before, skipped" in capsys.readouterr().out
    assert json.loads((tmp_path / "bench_peers.json").read_text())["tasks"]["dtc"]  # merged


@pytest.mark.parametrize(
    "argv, says",
    [
        (["--peers", "cleanrl"], "unknown peer 'cleanrl'; allowed: ours_vrbfn"),
        (["--tasks", "mwh"], "unknown task 'mwh'; allowed: dtc, hgs"),
        (["--minutes", "0"], "must be > 0"),
        (["--tolerance", "-0.1"], "--tolerance must be > 0"),
    ],
)
def test_bad_input_is_one_line(argv, says, capsys):
    with pytest.raises(SystemExit) as exc:
        peers.main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert says in err[-1]


@pytest.mark.slow
def test_ours_end_to_end(tmp_path):
    """Both parts of one peer through the real commands: a tiny throughput, then a wall part
    whose step count comes from it, its test episodes and the merged file."""
    # A 1024-step run's wall is mostly start-up, so a plan from its own speed would be noise:
    # the second plan is the fake commands' test above.
    args = ["--tasks", "dtc", "--peers", "ours_vrbfn", "--steps", "1024", "--minutes", "0.4"]
    args += ["--tolerance", "100"]
    args += ["--episodes", "2", "--results", str(tmp_path), "--runs", str(tmp_path / "runs")]
    assert peers.main(args) == 0
    tp = json.loads((tmp_path / "peers" / "dtc" / "ours_vrbfn-throughput.json").read_text())
    assert tp["steps"] == 1024 and tp["steps_per_s"] > 0 and tp["record"]["commit"]
    wall = json.loads((tmp_path / "peers" / "dtc" / "ours_vrbfn-wall.json").read_text())
    assert wall["steps"] == peers._ours_steps(peers.planned_steps(tp["steps_per_s"], 0.4))
    assert wall["native_return"]["episodes"] == 2
    merged = json.loads((tmp_path / "bench_peers.json").read_text())
    assert set(merged["tasks"]["dtc"]["ours_vrbfn"]) == {"throughput", "wall"}


def test_report_names_which_of_ours_each_ratio_uses(tmp_path):
    from experiments.reports import peers as report

    rec = {"machine": {"type": "AMD EPYC [1]"}, "date": "2026-12-23T00:00:00"}
    for peer, sps in (("ours_vrbfn", 1000.0), ("ours_cnn", 400.0), ("sample_factory", 200.0)):
        _part(tmp_path, "hgs", peer, "throughput", machine="AMD EPYC [1]", steps_per_s=sps)
    _part(tmp_path, "dtc", "ours_cnn", "throughput", steps_per_s=300.0)
    path = tmp_path / "bench_peers.json"
    merged = peers.merge(tmp_path)
    for parts in merged["tasks"]["hgs"].values():
        parts["throughput"]["record"] = rec
    merged["tasks"]["dtc"]["ours_cnn"]["throughput"]["record"] = {
        "machine": {"type": "Intel Xeon [2]"},
        "date": "2026-12-20T00:00:00",
    }
    path.write_text(json.dumps(merged))
    md = report.markdown(path)
    row = next(line for line in md.splitlines() if "Sample Factory" in line)
    assert "| 200 | 0.20x `vrbfn`, 0.50x `cnn` | no run | - |" in row
    assert "(`make bench-peers`; dtc: 2, 2026-12-20; hgs: 1, 2026-12-23)" in md
    line = report.line(path)  # each task names the machine type its ratios were taken on
    assert "on dtc (2, 2026-12-20), ours at `cnn` 300 agent steps/s." in line
    assert "on hgs (1, 2026-12-23), ours at `vrbfn` 1,000 and `cnn` 400 agent steps/s" in line
    assert "Sample Factory 0.20x `vrbfn`, 0.50x `cnn`." in line and "return" not in line
    old = tmp_path / "old.json"
    old.write_text(json.dumps({"ratio_sb3_to_ours": 2.4}))  # the layout before the parts
    assert report.markdown(old) == "" and report.line(old) == ""


def test_report_gives_the_return_ratio_once_both_walls_ran(tmp_path):
    from experiments.reports import peers as report

    for peer, sps, ret in (("ours_vrbfn", 1000.0, 10.0), ("sample_factory", 500.0, 15.0)):
        _part(tmp_path, "dtc", peer, "throughput", machine="X [1]", steps_per_s=sps)
        wall = {"native_return": {"mean": ret, "ci95": [ret - 1, ret + 1]}}
        _part(tmp_path, "dtc", peer, "wall", machine="X [1]", steps=9, train_wall_s=60, **wall)
    merged = peers.merge(tmp_path)
    for parts in merged["tasks"]["dtc"].values():
        for part in parts.values():
            part["record"]["date"] = "2026-12-24T00:00:00"
    path = tmp_path / "bench_peers.json"
    path.write_text(json.dumps(merged))
    line = report.line(path)
    assert "Sample Factory 0.50x `vrbfn` (return at equal wall time: 1.50x `vrbfn`)" in line
    assert "(`make bench-peers`): on dtc (1, 2026-12-24), ours at `vrbfn` 1,000" in line


def test_verdict_reads_the_intervals(tmp_path):
    from experiments.reports import peers as report

    walls = {  # (task, peer): steps/s and the test return's interval
        ("dtc", "ours_cnn"): (400.0, 20.0, 1.0),
        ("dtc", "sb3_our_cnn"): (300.0, 19.5, 1.0),  # overlapping: level
        ("hgs", "ours_cnn"): (400.0, 1300.0, 100.0),
        ("hgs", "sb3_our_cnn"): (300.0, 1100.0, 50.0),  # apart, below: behind
        ("hgs", "ours_vrbfn"): (1000.0, 900.0, 100.0),
        ("hgs", "sample_factory"): (900.0, 1100.0, 50.0),  # apart, above: ahead
    }
    for (task, peer), (sps, ret, half) in walls.items():
        _part(tmp_path, task, peer, "throughput", steps_per_s=sps)
        band = {"mean": ret, "ci95": [ret - half, ret + half]}
        _part(tmp_path, task, peer, "wall", steps=9, train_wall_s=60, native_return=band)
    path = tmp_path / "bench_peers.json"
    path.write_text(json.dumps(peers.merge(tmp_path)))
    got = report.verdict(path)
    assert got.startswith(
        "A peer steps at least as fast as ours: Sample Factory on hgs (against `cnn`)."
    )
    assert "Sample Factory is ahead of `vrbfn` on hgs, behind `cnn` on hgs; " in got
    assert got.endswith("SB3 with the paper's CNN is level with `cnn` on dtc, behind `cnn` on hgs.")
    assert report.verdict(tmp_path / "none.json") == ""


def test_cpu_busy_reads_proc_stat(tmp_path, monkeypatch):
    stat = tmp_path / "stat"
    lines = iter(["cpu  100 0 100 800 0 0 0 0 0 0\n", "cpu  250 0 150 900 0 0 0 0 0 0\n"])
    monkeypatch.setattr(peers.time, "sleep", lambda s: stat.write_text(next(lines)))
    stat.write_text("cpu  0 0 0 0 0 0 0 0 0 0\n")
    stat.write_text(next(lines))
    assert peers.cpu_busy(0.0, stat) == pytest.approx(200 / 300, abs=1e-3)  # 200 of 300 ticks
    assert peers.cpu_busy(0.0, tmp_path / "none") is None


def test_report_says_how_a_wall_part_was_planned():
    from experiments.reports import peers as report

    ret = {"mean": 5.0, "ci95": [4.0, 6.0]}
    base = {"native_return": ret, "steps": 2400, "planned_minutes": 30.0}
    assert report._wall_cell({**base, "train_wall_s": 1800.0}).endswith("in 30 min")
    first = {"steps": 1200, "train_wall_s": 900.0, "resumed": False}
    cell = report._wall_cell({**base, "train_wall_s": 1750.0, "first_plan": first})
    assert "(planned from its own speed: the throughput's plan, 1,200 steps, took 15 min)" in cell
    first["native_return"] = ret  # ours: its first plan's test episodes too
    cell = report._wall_cell({**base, "train_wall_s": 2300.0, "first_plan": first})
    assert cell.endswith("took 15 min and scored 5; still over 20 % off the planned 30 min)")
    old = report._wall_cell({**base, "train_wall_s": 1000.0})  # before the second plan existed
    assert old.endswith("in 17 min (over 20 % off the planned 30 min)")
    steady = {**base, "train_wall_s": 1800.0, "cpu_probe_s": {"start": 0.05, "end": 0.054}}
    assert report._wall_cell(steady).endswith("in 30 min")
    slowed = {**steady, "cpu_probe_s": {"start": 0.05, "end": 0.065}}
    assert report._wall_cell(slowed).endswith(
        "in 30 min (the host 30 % slower at its end: a fixed workload took 0.050 s at its "
        "start, 0.065 s at its end)"
    )


def test_cpu_probe_is_the_best_of_its_repeats(monkeypatch):
    clock = iter([0.0, 3.0, 10.0, 12.0, 20.0, 25.0])  # the repeats take 3, 2 and 5 s
    monkeypatch.setattr(peers.time, "perf_counter", lambda: next(clock))
    assert peers.cpu_probe(10, repeats=3) == 2.0
