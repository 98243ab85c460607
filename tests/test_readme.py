"""The README's Python example runs as written."""

import re
from pathlib import Path

README = Path(__file__).resolve().parent.parent / "README.md"


def test_readme_example_runs(capsys):
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    assert blocks, "README.md has no ```python example"
    namespace: dict = {}  # later examples build on earlier ones, as a reader's session would
    for code in blocks:
        exec(compile(code, str(README), "exec"), namespace)
    assert "(8, 1002)" in capsys.readouterr().out


def _cog(*args: str) -> int:
    from cogapp import Cog

    return Cog().main(["cog", "-I", str(README.parent), *args])


def test_readme_result_blocks_match_the_committed_results(capsys):
    # Each block is what experiments/reports/readme.py writes from results/: `make tables`
    # rewrites them; a figure typed by hand, or a table committed without them, fails here.
    assert _cog("--check", str(README)) == 0, (
        "README.md's result blocks are stale: run `make tables` (or `cog -I . -r README.md`)"
    )


def test_a_stale_block_is_caught(tmp_path):
    text = README.read_text()
    start = text.index("readme.glance()")
    row = text.index("| VRBFN |", start)
    stale = text[:row] + "| VRBFN | 99.9 (typed by hand) |\n" + text[row:]
    copy = tmp_path / "README.md"
    copy.write_text(stale)
    assert _cog("--check", str(copy)) != 0
