"""The stage cache of a plan folder (``stages.json``): per stage, a key of its inputs and
digests of the files it wrote. A stage is reused when both still match.

Keys are digests of JSON: each stage's config objects (so a changed default changes the
key), the digests of the upstream files, and a digest of assemblyopt's own source (so
outputs of another build are planned again).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from assemblyopt.io import file_digest, write_json_atomic


def code_digest() -> str:
    """Digest of the package's own source files (every layer and wing)."""
    import assemblyopt

    root = Path(assemblyopt.__file__).parent
    from assemblyopt import formulations, solvers

    folders = [root, *sorted(p for p in root.iterdir() if (p / "__init__.py").is_file())]
    folders += [Path(formulations.__file__).parent, Path(solvers.__file__).parent]
    h = hashlib.sha256()
    for folder in folders:
        for f in sorted(folder.glob("*.py")):
            h.update(f.name.encode())
            h.update(f.read_bytes())
    return h.hexdigest()[:16]


class StageCache:
    """``stages.json`` of one output folder, read once, written after every stage."""

    def __init__(self, out: Path) -> None:
        self.out = out
        self.path = out / "stages.json"
        try:
            self.records: dict[str, Any] = json.loads(self.path.read_text())
        except (OSError, json.JSONDecodeError):
            self.records = {}

    def digests(self, files: Sequence[str]) -> dict[str, str]:
        return {f: file_digest(self.out / f) for f in files}

    def fresh(self, name: str, key: str, files: Sequence[str]) -> bool:
        """True if stage ``name`` was last made with ``key`` and its files are untouched."""
        rec = self.records.get(name, {})
        return (
            rec.get("key") == key
            and all((self.out / f).is_file() for f in files)
            and all(rec.get("files", {}).get(f) == file_digest(self.out / f) for f in files)
        )

    def forget(self, name: str) -> None:
        self.records.pop(name, None)

    def record(self, name: str, key: str, files: Sequence[str]) -> None:
        self.records[name] = {"key": key, "files": self.digests(files)}

    def refresh_files(self, name: str, files: Sequence[str]) -> None:
        """New digests for files a later stage rewrote (its key stays)."""
        self.records[name]["files"] = self.digests(files)

    def save(self) -> None:
        write_json_atomic(self.path, self.records)
