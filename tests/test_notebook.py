"""The activation-map notebook runs headless, and its .py source and .ipynb agree."""

import os
import shutil
from pathlib import Path

import jupytext
import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = Path(__file__).resolve().parent.parent / "notebooks"


def _code_cells(nb) -> list[str]:
    return [c.source.strip() for c in nb.cells if c.cell_type == "code"]


NAMES = ["activation_maps", "trained_agent"]
ROOT = NOTEBOOKS.parent


@pytest.mark.parametrize("name", NAMES)
def test_pair_in_sync(name):
    py = jupytext.read(NOTEBOOKS / f"{name}.py")
    ipynb = nbformat.read(NOTEBOOKS / f"{name}.ipynb", as_version=4)
    assert _code_cells(py) == _code_cells(ipynb), (
        f"notebooks/{name}.ipynb is out of date: run `jupytext --sync notebooks/{name}.py`"
    )


@pytest.mark.slow
@pytest.mark.parametrize(
    "name, method",
    [
        ("activation_maps", None),
        ("trained_agent", "vrbfn"),
        ("trained_agent", "vrbfn_learned"),
        ("trained_agent", "auto"),
    ],
)
def test_notebook_runs(name, method, tmp_path, monkeypatch):
    monkeypatch.setenv("VRBFN_NOTEBOOK_SMALL", "1")
    monkeypatch.setenv("PYTHONPATH", str(ROOT))  # as make lab: experiments.* from the checkout
    if name == "trained_agent":  # a tiny trained run for it to look at
        import json

        from experiments.train import parse
        from tests.conftest import SMALL, quiet
        from tests.test_methods import TINY_AUTO
        from vrbfn_jax import train as T

        args = [*SMALL, "--runs", str(tmp_path / "runs"), "--method", method]
        args += TINY_AUTO if method == "auto" else []
        out = T.train(parse(args), log=quiet, progress=False)
        shutil.rmtree(out.path / "checkpoints")  # the kept agent and config.json are enough
        monkeypatch.setenv("VRBFN_RUN_ARGS", json.dumps(args))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    monkeypatch.chdir(tmp_path)  # vizdoom writes _vizdoom.ini into the working directory
    nb = jupytext.read(NOTEBOOKS / f"{name}.py")
    client = NotebookClient(
        nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}
    )
    client.execute(env=dict(os.environ))
    errors = [o for c in nb.cells for o in c.get("outputs", []) if o.get("output_type") == "error"]
    assert not errors, errors
    if name == "trained_agent":
        run = tmp_path / f"runs/hgs/{method}/seed0"
        assert (run / "greedy_episode.gif").read_bytes()[:3] == b"GIF"
        # The fields over training: an animation where they move.
        assert (run / "fields_over_training.gif").exists() == (method == "vrbfn_learned")
        images = [
            o for c in nb.cells for o in c.get("outputs", []) if "image/png" in o.get("data", {})
        ]
        assert images  # the activation and reliance maps were drawn
