"""The one-off tools: the bit-identity check of two trees of runs, the curves' tail, and what
the arm-visibility count looks at."""

from __future__ import annotations

import csv
import json

from experiments.tools import compare_runs
from vrbfn_jax import config as C
from vrbfn_jax import rundir
from vrbfn_jax.record import begin


def _run(root, rows, ev=None):
    cfg = C.validate(C.TrainConfig(env="hgs", runs=str(root)))
    path = rundir.run_path(cfg)
    rundir.write_config(path, cfg, begin())
    with (path / "metrics.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=rundir.CSV_FIELDS)
        w.writeheader()
        w.writerows({k: r.get(k, "") for k in rundir.CSV_FIELDS} for r in rows)
    if ev is not None:
        (path / "eval.json").write_text(json.dumps(ev))
    return path


def test_compare_runs_ignores_the_timing_columns_and_finds_a_changed_loss(tmp_path, capsys):
    stat = {"mean": 1.0, "std": 0.0}
    ev = {"policy": "greedy", "episodes": 2, "native_return": stat, "wall_s": 3.0}
    row = {"update": 1, "env_steps": 1024, "loss": 0.5, "steps_per_s": 700.0}
    _run(tmp_path / "old", [row], ev)
    _run(tmp_path / "new", [{**row, "steps_per_s": 650.0}], {**ev, "wall_s": 4.0})
    _run(tmp_path / "bad", [{**row, "loss": 0.50001}], ev)
    out = tmp_path / "verdict.json"
    assert compare_runs.main([str(tmp_path / "old"), str(tmp_path / "new"), "--out", str(out)]) == 0
    verdict = json.loads(out.read_text())
    assert verdict["all_same"] and "record" in verdict
    (run,) = verdict["runs"].values()
    assert run["same"] and run["eval_same"] and run["rows"] == [1, 1]
    assert compare_runs.main([str(tmp_path / "old"), str(tmp_path / "bad")]) == 1
    assert "DIFFERENT" in capsys.readouterr().out
    assert compare_runs.main([str(tmp_path / "old"), str(tmp_path / "missing")]) == 1


def test_curves_gives_the_tail_mean_of_the_training_returns(tmp_path, capsys):
    from experiments.tools import curves

    rows = [
        {"update": u, "env_steps": 64 * u, "native_return_mean": v, "return_mean": v / 10}
        for u, v in enumerate([1.0, 2.0, float("nan"), 4.0, 6.0, 8.0, 10.0, 12.0], start=1)
    ]
    _run(tmp_path / "runs", rows)
    out = tmp_path / "out"
    assert curves.main([str(tmp_path / "runs"), "--out", str(out)]) == 0
    got = json.loads((out / "curves.json").read_text())
    (run,) = got["runs"]
    assert run["tail_updates"] == 2 and run["tail_native_return_mean"] == 11.0  # 10 and 12
    assert run["tail_return_mean"] == 1.1 and "record" in got
    assert (out / "curves.png").exists()
    assert curves.main([str(tmp_path / "runs"), "--out", str(out), "--tail", "0"]) == 2
    assert curves.main([str(tmp_path / "none"), "--out", str(out)]) == 2
    assert "no run directory" in capsys.readouterr().err


def test_arm_visibility_sees_the_frames_gather_frames_keeps():
    import numpy as np

    from experiments.tools import arm_visibility
    from vrbfn_jax import pretrain

    seen: list[tuple[bool, int]] = []

    def look(v, envs):
        for i in envs:
            u = v._block.envs[i].unwrapped
            drawn = not np.array_equal(u._obs, u._layers[u._key][0])  # differs from scenery
            seen.append((drawn, arm_visibility.arm_pixels(u)))

    plain = pretrain.gather_frames("reach", {}, 48, 10, seed=0, num_envs=8)
    looked = pretrain.gather_frames("reach", {}, 48, 10, seed=0, num_envs=8, on_kept=look)
    np.testing.assert_array_equal(plain, looked)  # looking changes no frame
    assert len(seen) == 48 and all(0 <= px <= 64 * 64 for _, px in seen)
    # The mask finds the arm exactly where the frame differs from the scenery drawn without it.
    assert all(drawn == (px > 0) for drawn, px in seen), seen
    assert {px > 0 for _, px in seen} == {True, False}, seen  # both kinds of frame met
