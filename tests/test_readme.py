"""The README's Python examples run as written (a new user's first steps)."""

import re
import shutil
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_python_blocks_run(tmp_path, monkeypatch, planned):
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)
    assert len(blocks) >= 4
    code = "\n".join(blocks)
    if "../shared/assemblies" in code and not (README.parent / "../shared/assemblies").is_dir():
        pytest.skip("the README's first example reads ../shared/assemblies (absent here)")
    monkeypatch.chdir(README.parent)
    # the end-to-end example plans bundled:peg_beam as the session's `planned` fixture
    # does: its stage cache is that plan (the run then re-validates it and redraws it)
    target = README.parent / "out" / "readme_plan"
    if not (target / "plan.json").is_file():
        shutil.rmtree(target, ignore_errors=True)
        shutil.copytree(planned, target)
    namespace: dict = {}
    exec(compile(code, str(README), "exec"), namespace)  # our own README
    assert namespace["plan"].order  # the last example produced a sequence
