"""Child process that runs one CoACD decomposition (see :mod:`assemblyopt.sim.decompose`).

``python -m assemblyopt.sim.coacd_worker IN.npz OUT.npz``: IN holds ``V`` (n, 3), ``F``
(m, 3) and ``kwargs`` (JSON of :func:`coacd.run_coacd` keywords); OUT gets ``count`` and
``v{i}``/``f{i}`` per piece. CoACD's progress log goes to stdout, which the parent reads to
stop a decomposition that exceeds its work budget (CoACD has no limit of its own).
"""

from __future__ import annotations

import json
import sys

import numpy as np


def main(argv: list[str]) -> int:
    import coacd

    src, dst = argv
    with np.load(src) as z:
        V, F, kwargs = z["V"], z["F"], json.loads(str(z["kwargs"]))
    coacd.set_log_level("info")
    raw = coacd.run_coacd(coacd.Mesh(V, F), **kwargs)
    arrays = {f"v{i}": np.asarray(v, float) for i, (v, _) in enumerate(raw)}
    arrays |= {f"f{i}": np.asarray(f, np.int64) for i, (_, f) in enumerate(raw)}
    with open(dst, "wb") as fh:
        np.savez(fh, count=len(raw), **arrays)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
