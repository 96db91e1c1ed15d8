"""The layers of the README's "Where things are" table are the layers of the imports.

Every ``import`` in the package (module level and inside functions) is mapped to the
layer of the importing file and the layer of the imported module; an arrow that the
README's "may import" column does not allow fails the test, naming file, line and module.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def readme_layers() -> dict[str, dict[str, object]]:
    """Rows of the README's layer table: layer -> {folder, module, may}."""
    text = (ROOT / "README.md").read_text()
    section = text.split("## Where things are", 1)[1].split("\n## ", 1)[0]
    rows = {}
    for line in section.splitlines():
        cells = [c.strip().strip("`") for c in line.strip().strip("|").split("|")]
        if len(cells) != 4 or cells[0] in ("layer", "") or set(cells[0]) <= {"-"}:
            continue
        layer, folder, module, may = cells
        rows[layer] = {
            "folder": folder,
            "module": module,
            "may": {m.strip() for m in re.split(r",\s*", may)},
        }
    return rows


def layer_of_file(path: Path, layers: dict[str, dict[str, object]]) -> str:
    rel = path.relative_to(ROOT).as_posix()
    best = ""
    for layer, row in layers.items():
        folder = str(row["folder"])
        pattern = folder.replace("*.py", "[^/]*\\.py").rstrip("/")
        inside = re.fullmatch(pattern, rel) or rel.startswith(folder.rstrip("/") + "/")
        # the most specific folder wins (assemblyopt/report/ over assemblyopt/*.py)
        if inside and len(folder) > len(str(layers.get(best, {}).get("folder", ""))):
            best = layer
    assert best, f"{rel} is in no layer of the README's table"
    return best


def layer_of_module(name: str, layers: dict[str, dict[str, object]]) -> str:
    best, best_len = "", -1
    for layer, row in layers.items():
        module = str(row["module"])
        if (name == module or name.startswith(module + ".")) and len(module) > best_len:
            best, best_len = layer, len(module)
    return best


def imported_modules(tree: ast.AST) -> list[tuple[int, str]]:
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            # `from assemblyopt import solvers` imports the subpackage
            out += [(node.lineno, f"{node.module}.{a.name}") for a in node.names]
    return [(n, m) for n, m in out if m == "assemblyopt" or m.startswith("assemblyopt.")]


def package_files() -> list[Path]:
    return sorted(
        p
        for folder in ("assemblyopt", "formulations", "solvers")
        for p in (ROOT / folder).rglob("*.py")
    )


def upward_imports(path: Path, source: str, layers: dict[str, dict[str, object]]) -> list[str]:
    """Imports of ``source`` (the text of ``path``) that the layer table does not allow."""
    here = layer_of_file(path, layers)
    allowed = layers[here]["may"]
    wrong = []
    for line, module in imported_modules(ast.parse(source)):
        there = layer_of_module(module, layers)
        if "everything" not in allowed and there not in allowed:  # type: ignore[operator]
            wrong.append(f"{path.relative_to(ROOT)}:{line} ({here}) imports {module} ({there})")
    return wrong


def test_readme_lists_every_layer_with_what_it_may_import():
    layers = readme_layers()
    assert {"domain", "formulations", "solvers", "report", "pipeline", "cli"} <= set(layers)
    for layer, row in layers.items():
        assert row["may"] <= set(layers) | {"everything"}, layer


def test_no_import_runs_up_a_layer():
    layers = readme_layers()
    wrong = [w for p in package_files() for w in upward_imports(p, p.read_text(), layers)]
    assert not wrong, "imports that run up a layer:\n" + "\n".join(wrong)


def test_the_layer_check_catches_an_upward_import():
    """The checker itself, on planted sources: a domain module importing a solver inside a
    function, and the report importing the pipeline, are reported; the pipeline importing
    the report is not."""
    layers = readme_layers()
    validate = ROOT / "assemblyopt" / "validate.py"
    planted = "import numpy\n\ndef f():\n    from assemblyopt.solvers.plan import MotionPlanner\n"
    assert upward_imports(validate, planted, layers) == [
        "assemblyopt/validate.py:4 (domain) imports assemblyopt.solvers.plan.MotionPlanner "
        "(solvers)"
    ]
    viewer = ROOT / "assemblyopt" / "report" / "viewer.py"
    assert upward_imports(viewer, "from assemblyopt.pipeline import run_plan\n", layers)
    run = ROOT / "assemblyopt" / "pipeline" / "run.py"
    assert not upward_imports(run, "from assemblyopt.report.viewer import write_viewer\n", layers)
