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
