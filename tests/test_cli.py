import json
import subprocess
import sys
from importlib.resources import files

import jsonschema
import pytest

from assemblyopt.cli import main


def test_inspect_bundled_writes_schema_valid_assembly_json(tmp_path, capsys):
    assert main(["inspect", "bundled:peg_beam", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "5 parts" in out and "post_left" in out and "contact pairs (6)" in out
    data = json.loads((tmp_path / "assembly.json").read_text())
    schema = json.loads(files("assemblyopt").joinpath("schemas/assembly.schema.json").read_text())
    jsonschema.validate(data, schema)
    assert data["parts"]["beam"]["extent_m"] == pytest.approx([0.15, 0.024, 0.015])
    # deterministic: a second run writes the same bytes
    first = (tmp_path / "assembly.json").read_bytes()
    assert main(["inspect", "bundled:peg_beam", "--out", str(tmp_path)]) == 0
    assert (tmp_path / "assembly.json").read_bytes() == first
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_errors_are_one_line_and_exit_non_zero(tmp_path, capsys):
    assert main(["inspect", str(tmp_path / "missing"), "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: assembly folder") and "\n" not in err
    assert not (tmp_path / "o").exists()
    assert main(["workcells", "dual_kuka"]) == 1
    err = capsys.readouterr().err.strip()
    assert "dual_panda" in err and "\n" not in err
    assert main(["inspect", "bundled:nope"]) == 1
    assert "shelf_frame" in capsys.readouterr().err


def test_workcells_and_bundled_listing(tmp_path, capsys):
    assert main(["workcells"]) == 0
    out = capsys.readouterr().out
    assert all(name in out for name in ("dual_panda", "dual_ur5", "dual_xarm"))
    assert main(["bundled"]) == 0
    assert "bundled:shelf_frame" in capsys.readouterr().out
    assert main(["bundled", "shelf_frame", "--out", str(tmp_path / "sf")]) == 0
    assert len(list((tmp_path / "sf").glob("*.obj"))) == 7


def test_console_script_exit_code():
    proc = subprocess.run(
        [sys.executable, "-m", "assemblyopt.cli", "inspect", "/definitely/not/here"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert proc.returncode == 1
    assert proc.stderr.count("\n") == 1 and proc.stderr.startswith("error:")
