"""The README's Python example, run exactly as written (a documented command that fails is a bug)."""

from __future__ import annotations

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_the_readme_use_example_runs_as_written(tmp_path, monkeypatch):
    block = re.search(r"## Use\n\n```python\n(.*?)```", README.read_text(encoding="utf-8"), re.S)
    assert block, "README.md has no Python example under '## Use'"
    monkeypatch.chdir(tmp_path)  # the example writes "out/"
    namespace: dict = {}
    exec(compile(block.group(1), str(README), "exec"), namespace)
    shape = re.search(r'batch\["pointmap"\]\.shape\s+# \(([\d, ]+)\)', block.group(1))
    assert shape, "the example states the point map batch's shape in a comment"
    assert tuple(namespace["batch"]["pointmap"].shape) == tuple(int(v) for v in shape.group(1).split(","))
