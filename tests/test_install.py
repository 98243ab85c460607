"""The light core: what importing the library pulls in, what a missing extra says, and the
bounds of pyproject.toml. (``make check-wheel`` installs the wheel itself, in CI.)"""

import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from tests import wheel_check

ROOT = Path(__file__).resolve().parents[1]
CORE = ("vrbfn_jax.extract", "vrbfn_jax.ppo", "vrbfn_jax.losses", "vrbfn_jax.networks")


def _fresh(code: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120
    )


def test_core_modules_import_no_extra():
    heavy = wheel_check.HEAVY
    out = _fresh(
        f"import sys\nimport {', '.join(CORE)}\nprint([m for m in {heavy!r} if m in sys.modules])"
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]", f"the core imported {out.stdout.strip()}"


@pytest.mark.parametrize(
    "missing, module, extra",
    [
        ("vizdoom", "vrbfn_jax.envs.doom", "envs"),
        ("pybullet", "vrbfn_jax.envs.bullet", "envs"),
        ("gymnasium", "vrbfn_jax.envs", "envs"),
        ("orbax", "vrbfn_jax.rundir", "train"),
    ],
)
def test_a_missing_extra_is_named_in_one_line(missing, module, extra):
    # None in sys.modules is how Python spells "not installed" to the next import.
    out = _fresh(f"import sys\nsys.modules[{missing!r}] = None\nimport {module}")
    assert out.returncode == 1
    last = out.stderr.strip().splitlines()[-1]
    assert last.startswith("vrbfn_jax.extras.MissingExtra: vrbfn_jax."), last
    assert f"needs {missing}" in last and f"pip install 'vrbfn_jax[{extra}]'" in last, last


def test_the_core_depends_on_the_library_alone_and_bounds_say_why():
    text = (ROOT / "pyproject.toml").read_text()
    project = tomllib.loads(text)["project"]
    assert project["requires-python"] == ">=3.11"
    names = {re.split(r"[<>=\[ ]", d, maxsplit=1)[0] for d in project["dependencies"]}
    assert names == {"jax", "flax", "optax", "numpy", "safetensors"}
    assert "jax>=0.10" in project["dependencies"]  # from below only
    # An upper bound's reason is the comment above it (or above the run of bounded lines).
    lines = text.splitlines()
    bounded = [bool(re.search(r'^\s+"[^"#]*(<|==)[^"]*",?$', line)) for line in lines]
    for i, line in enumerate(lines):
        if bounded[i]:
            j = i - 1
            while bounded[j]:
                j -= 1
            assert lines[j].strip().startswith("#"), f"pyproject.toml:{i + 1}: {line.strip()}"


def test_wheel_check_finds_the_readme_examples():
    blocks = wheel_check.examples((ROOT / "README.md").read_text())
    assert len(blocks) >= 2 and "extract.extract(" in blocks[0]
