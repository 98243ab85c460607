"""A committed cell whose agent was not kept, trained again for its studies
(``experiments.tools.retrain``): where the new run repeats the cell, its agent becomes the
cell's and the study's record says so; where it does not, it is another run beside the cell,
which no score table reads and whose resize and noise studies stand in for the cell's, marked."""

import json
import shutil

import pytest

from experiments.reports import tables
from experiments.studies import resize
from experiments.tools import retrain
from experiments.train import parse
from tests.conftest import SMALL, exits_2_with_one_line, fixture_run, quiet
from vrbfn_jax import evaluate as E
from vrbfn_jax import kept, record, rundir
from vrbfn_jax import train as T


@pytest.fixture(scope="module")
def trained_cell(tmp_path_factory):
    """A tiny hgs vrbfn run as a committed cell holds it: no checkpoints, no agent file."""
    root = tmp_path_factory.mktemp("cell") / "results"
    out = T.train(parse([*SMALL, "--runs", str(root)]), log=quiet, progress=False)
    for p in out.path.iterdir():
        if p.name not in retrain.KEPT_FILES or p.name == kept.FILE:
            shutil.rmtree(p) if p.is_dir() else p.unlink()
    return out.path


def _results_with(tmp_path, cell):
    results = tmp_path / "results"
    shutil.copytree(cell.parents[2], results)
    return results, results / "hgs" / "vrbfn" / "seed0"


def _args(results, tmp_path):
    flags = ["--env", "hgs", "--method", "vrbfn", "--seed", "0"]
    return [*flags, "--results", str(results), "--scratch", str(tmp_path / "scratch")]


@pytest.mark.slow
def test_a_run_that_repeats_the_cell_gives_it_its_agent(tmp_path, trained_cell, capsys):
    results, cell = _results_with(tmp_path, trained_cell)
    assert retrain.main(_args(results, tmp_path)) == 0
    assert "bit for bit" in capsys.readouterr().out
    made = json.loads((cell / rundir.RETRAINED_RECORD).read_text())
    assert made["verdict"]["same"] and made["placed"] == "the cell's own agent"
    assert made["record"]["command"] and made["machine_type"] == made["cell_machine_type"]
    assert not (results / rundir.RETRAINED).exists()
    # The agent alone repeats the cell's own test episodes, with no checkpoint.
    cfg = parse([*SMALL, "--runs", str(results)])
    assert E.verify_kept(cfg, quiet) == []
    # A study of the cell names the run, its agent file, and how that file came to be.
    assert resize.main([*SMALL, "--runs", str(results), "--", "--frames", "3"]) == 0
    study = json.loads((cell / "study_resize.json").read_text())
    assert study["run"] == str(cell.resolve()) and study["agent"] == kept.FILE  # not in ROOT
    assert study["retrained"]["repeats_the_cell"] is True
    # Once it keeps its agent, the cell needs nothing more.
    assert retrain.main(_args(results, tmp_path)) == 0
    assert "nothing to train" in capsys.readouterr().out


@pytest.mark.slow
def test_a_run_that_does_not_repeat_the_cell_is_another_run_beside_it(
    tmp_path, trained_cell, capsys
):
    results, cell = _results_with(tmp_path, trained_cell)
    # The cell as another machine type made it: one logged loss differs in its last digits.
    rows = (cell / "metrics.csv").read_text().splitlines()
    head, first = rows[0].split(","), rows[1].split(",")
    i = head.index("approx_kl")
    first[i] = repr(float(first[i]) + 1e-9)
    (cell / "metrics.csv").write_text("\n".join([rows[0], ",".join(first), *rows[2:]]) + "\n")
    before = {p: p.read_bytes() for p in cell.iterdir()}

    assert retrain.main(_args(results, tmp_path)) == 0
    assert "another run than" in capsys.readouterr().out
    assert {p: p.read_bytes() for p in cell.iterdir()} == before  # the cell untouched
    here = record.machine_type(record.machine()).rsplit("[", 1)[1].rstrip("]")
    other = results / rundir.RETRAINED / here / "hgs" / "vrbfn" / "seed0"
    made = json.loads((other / rundir.RETRAINED_RECORD).read_text())
    assert not made["verdict"]["same"] and made["placed"] == "another run, beside the cell"
    assert "approx_kl" in made["verdict"]["first_differences"][0]
    assert (other / kept.FILE).exists() and not (other / "checkpoints").exists()
    # No table of scores reads it: the cell is found once, at its own place.
    assert [r.path for r in tables.find_runs([results])] == [cell]
    # Its study runs where it lies, and stands in for the cell's, marked.
    stand_in_root = results / rundir.RETRAINED / here
    assert resize.main([*SMALL, "--runs", str(stand_in_root), "--", "--frames", "3"]) == 0
    study = json.loads((other / "study_resize.json").read_text())
    assert study["retrained"]["repeats_the_cell"] is False
    t3 = tables.table3(tables.find_runs([results]), steps=None)
    c = t3.cells["vrbfn"]["hgs"]
    assert c["stand_ins"] == [f"{rundir.RETRAINED}/{here}/hgs/vrbfn/seed0"]
    assert t3.text["vrbfn"]["hgs"].endswith(tables.STAND_IN)
    assert any(n.startswith(f"{tables.STAND_IN}: 1 study") for n in t3.notes)


def test_stand_in_studies_fill_only_cells_without_their_own(tmp_path):
    """A cell's own study wins; a stand-in fills a cell without one (resize and noise only:
    the studies that carry their own clean score), and says where it came from."""
    root = tmp_path / "results"
    own = fixture_run(root, "dtc", "cnn", 0, [10.0, 20.0])
    bare = fixture_run(root, "dtc", "cnn", 1, [30.0, 30.0])
    twin = root / rundir.RETRAINED / "abcd1234" / "dtc" / "cnn"
    study = lambda lo, hi: {  # noqa: E731
        "evals": {
            "320x240": {"episodes": 2, "native_return": {"mean": lo, "std": 0.0}},
            "160x120": {"episodes": 2, "native_return": {"mean": hi, "std": 0.0}},
        },
        "image_mse": 0.01,
        "feature_mse": 0.002,
    }
    for path, s in ((own, study(5.0, 15.0)), (twin / "seed0", study(1.0, 1.0))):
        path.mkdir(parents=True, exist_ok=True)
        (path / "study_resize.json").write_text(json.dumps(s))
    (twin / "seed1").mkdir(parents=True)
    (twin / "seed1" / "study_resize.json").write_text(json.dumps(study(7.0, 29.0)))
    (twin / "seed1" / "study_sparsity.json").write_text("{}")

    runs = tables.find_runs([root])
    assert [r.path for r in runs] == [own, bare]
    assert "stand_in" not in tables.study_of(runs[0], "resize")
    assert tables.study_of(runs[1], "resize")["stand_in"] == "retrained/abcd1234/dtc/cnn/seed1"
    assert tables.study_of(runs[1], "sparsity") is None
    c = tables.table3(runs, steps=None).cells["cnn"]["dtc"]
    assert c["mean"] == 6.0 and c["trained_resolution_mean"] == 22.0
    assert c["stand_ins"] == ["retrained/abcd1234/dtc/cnn/seed1"]


def test_bad_input_is_one_line(tmp_path, capsys):
    results = tmp_path / "results"
    args = ["--env", "dtc", "--method", "cnn", "--seed", "0", "--results", str(results)]
    exits_2_with_one_line(args, "no cell in", capsys, main=retrain.main)
    fixture_run(results, "dtc", "random", 0, [0.0])
    random = ["--env", "dtc", "--method", "random", "--seed", "0", "--results", str(results)]
    exits_2_with_one_line(random, "no agent to train", capsys, main=retrain.main)
    exits_2_with_one_line([*args, "--sed", "1"], "sed", capsys, main=retrain.main)


def test_a_study_names_a_committed_run_by_its_place_in_the_checkout():
    from experiments.studies.common import acted_with

    got = acted_with(record.ROOT / "results" / "loc" / "vrbfn" / "seed0")
    assert got == {"run": "results/loc/vrbfn/seed0", "agent": kept.FILE}
