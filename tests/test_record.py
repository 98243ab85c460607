"""Every result's record (``vrbfn_jax.record``): the machine type, the dirty flag, the command."""

import json
import subprocess
from pathlib import Path

import pytest

from experiments.bench import common as _bench
from vrbfn_jax import record

CPUINFO = """processor\t: 0
model name\t: Test CPU @ 2.00GHz
flags\t\t: fpu sse2 avx avx2 fma bmi2 avx512f avx512bw avx512_vnni amx_tile amx_int8 sha_ni
"""


def test_the_flags_xla_compiles_for_make_the_machine_type():
    assert record.cpu_model(CPUINFO) == "Test CPU @ 2.00GHz"
    assert record.isa_flags(CPUINFO) == [
        "amx_int8",
        "amx_tile",
        "avx",
        "avx2",
        "avx512_vnni",
        "avx512bw",
        "avx512f",
        "fma",
    ]
    base = {"cpu": "Intel(R) Xeon(R) CPU @ 2.00GHz", "isa": ["avx", "avx2", "fma"]}
    wider = {**base, "isa": [*base["isa"], "avx512f"]}
    assert record.machine_type(base) == record.machine_type({**base, "isa": base["isa"][::-1]})
    assert record.machine_type(base) != record.machine_type(wider)  # same name, other type
    assert "avx512f" in record.machine_type(wider)
    assert record.machine_type({"cpu": "x86_64"}) == "x86_64 [flags unknown]"
    here = record.machine()
    assert here["isa"] == record.isa_flags() and here["type"] == record.machine_type(here)
    assert {"jax", "jaxlib", "vizdoom", "pybullet"} <= set(here["versions"])
    assert here["versions"]["jax"] and here["cpu_count"] >= 1


def _git(repo: Path, *args: str) -> None:
    subprocess.run(
        ["git", "-c", "user.email=t@t", "-c", "user.name=t", *args],
        cwd=repo,
        check=True,
        capture_output=True,
    )


def test_a_dirty_tree_is_marked_and_results_do_not_count(tmp_path, monkeypatch):
    repo = tmp_path / "repo"
    (repo / "results").mkdir(parents=True)
    (repo / "code.py").write_text("x = 1\n")
    (repo / "results" / "r.json").write_text("{}\n")
    _git(repo, "init", "-q")
    _git(repo, "add", ".")
    _git(repo, "commit", "-q", "-m", "c")
    monkeypatch.setattr(record, "ROOT", repo)
    commit, dirty = record.code_version()
    assert len(commit) == 40 and dirty is False
    (repo / "results" / "r.json").write_text('{"new": 1}\n')  # a result, not code
    (repo / "results" / "new.json").write_text("{}\n")
    assert record.code_version() == (commit, False)
    (repo / "code.py").write_text("x = 2\n")
    assert record.code_version() == (commit, True)
    (repo / "code.py").write_text("x = 1\n")
    (repo / "untracked.py").write_text("y = 1\n")  # new code that git does not ignore
    assert record.code_version() == (commit, True)
    stamp = record.begin()
    assert (stamp.commit, stamp.dirty) == (commit, True)
    monkeypatch.setattr(record, "ROOT", tmp_path / "not-a-checkout")
    (tmp_path / "not-a-checkout").mkdir()
    assert record.code_version() == ("unknown", None)


def test_the_command_as_typed_comes_from_make(monkeypatch):
    monkeypatch.setattr(record, "_invocation", None)
    monkeypatch.setenv("MAKELEVEL", "1")
    monkeypatch.setenv(record.COMMAND_ENV, "make exp SEED=3 ENV=mwh")
    record.invoked("experiments.train", ["--env", "mwh", "--seed", "3", "--label", "a b"])
    inv = record.invocation()
    assert inv.command == "make exp SEED=3 ENV=mwh"
    assert inv.python == "python -m experiments.train --env mwh --seed 3 --label 'a b'"
    monkeypatch.delenv("MAKELEVEL")  # a python command typed by hand is its own command
    record.invoked("experiments.evaluate", ["--env", "hgs"])
    assert record.invocation().command == "python -m experiments.evaluate --env hgs"


def test_a_result_is_written_whole_with_its_record(tmp_path):
    out = tmp_path / "r.json"
    stamp = record.begin()
    record.write_json(out, {"score": 1.5}, stamp)
    made = json.loads(out.read_text())
    assert made["score"] == 1.5 and made["record"]["date"] == stamp.date
    assert {"command", "python", "commit", "dirty", "wall_s", "machine"} <= set(made["record"])
    with pytest.raises(ValueError, match="record"):
        record.write_json(out, {"record": {}}, stamp)
    with pytest.raises(TypeError):  # fails while writing: the old file stays whole
        record.write_json(out, {"score": object()}, stamp)
    assert json.loads(out.read_text()) == made
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.json"]  # no temporary left


def test_a_benchmark_writes_its_record(tmp_path, monkeypatch):
    monkeypatch.setattr(_bench, "RESULTS", tmp_path)
    path = _bench.write_result("bench_x", {"ratio": 2.0}, "python -m experiments.bench_x --n 3")
    made = json.loads(path.read_text())
    assert made["ratio"] == 2.0
    assert made["record"]["python"] == "python -m experiments.bench_x --n 3"
    assert made["record"]["machine"]["isa"] == record.isa_flags()
    assert made["record"]["wall_s"] >= 0 and made["record"]["commit"]
