"""Where the cells of a sweep run: a local pool of processes, or a Ray cluster.

Both take the cells still to run and report each one as it ends through ``on_end(cell,
record, attempts)``; ``record`` is the cell's ``cell.json`` record, or ``{"error": …}`` when
it raised (after its retries). A cell whose worker process dies (killed, out of memory) is
run again, up to ``retries`` times; the stage cache makes the re-run start where the dead
worker's last finished stage left off.
"""

from __future__ import annotations

import multiprocessing as mp
import tempfile
import traceback
from collections.abc import Callable
from multiprocessing.connection import Connection, wait
from pathlib import Path
from typing import Any

from assemblyopt.errors import ConfigError
from assemblyopt.sweep.cell import pack_folder, run_cell, unpack_folder
from assemblyopt.sweep.spec import Cell

OnEnd = Callable[[Cell, dict[str, Any], int], None]


# --- local pool --------------------------------------------------------------------------


def _local_worker(cell_json: dict[str, Any], folder: str, conn: Connection) -> None:
    try:
        record = run_cell(Cell.from_json(cell_json), Path(folder))
        conn.send(record)
    except BaseException:  # reported to the parent, which decides
        conn.send({"error": traceback.format_exc(limit=8)})
    finally:
        conn.close()


def run_local(cells: list[Cell], out: Path, jobs: int, retries: int, on_end: OnEnd) -> None:
    """Each cell in a fresh spawned process (nothing carried over between cells), at most
    ``jobs`` CPUs busy (a cell takes ``cell.cpus``)."""
    ctx = mp.get_context("spawn")
    queue = list(cells)
    attempts: dict[str, int] = {}
    running: dict[Any, tuple[Cell, Any, Connection]] = {}
    busy = 0
    while queue or running:
        while queue and (not running or busy + queue[0].cpus <= jobs):
            cell = queue.pop(0)
            attempts[cell.key] = attempts.get(cell.key, 0) + 1
            parent, child = ctx.Pipe(duplex=False)
            proc = ctx.Process(
                target=_local_worker,
                args=(cell.to_json(), str(out / cell.key), child),
                name=f"assemblyopt-sweep {cell.key}",
            )
            proc.start()
            child.close()
            running[proc.sentinel] = (cell, proc, parent)
            busy += cell.cpus
        for sentinel in wait(list(running)):
            cell, proc, conn = running.pop(sentinel)
            busy -= cell.cpus
            record = None
            if conn.poll():
                try:
                    record = conn.recv()
                except (EOFError, OSError):
                    record = None
            conn.close()
            proc.join()
            if record is None:  # the worker died before it could answer
                if attempts[cell.key] <= retries:
                    queue.insert(0, cell)
                    continue
                record = {
                    "error": f"the worker died (exit code {proc.exitcode}) "
                    f"{attempts[cell.key]} time(s)"
                }
            on_end(cell, record, attempts[cell.key])


# --- Ray ---------------------------------------------------------------------------------


def _ray_task(cell_json: dict[str, Any], packed: bytes) -> tuple[dict[str, Any], bytes]:
    """On a Ray worker: the cell's folder arrives packed, runs in a temporary folder of the
    worker's machine, and goes back packed (no shared file system needed)."""
    with tempfile.TemporaryDirectory(prefix="assemblyopt-cell-") as tmp:
        folder = Path(tmp) / "cell"
        unpack_folder(packed, folder)
        try:
            record = run_cell(Cell.from_json(cell_json), folder)
        except Exception:
            record = {"error": traceback.format_exc(limit=8)}
        return record, pack_folder(folder)


def ray_available() -> bool:
    try:
        import ray  # noqa: F401
    except ImportError:
        return False
    return True


def run_ray(
    cells: list[Cell],
    out: Path,
    address: str,
    jobs: int,
    retries: int,
    on_end: OnEnd,
) -> None:
    """The cells as Ray tasks (``num_cpus = cell.cpus``, ``max_retries = retries`` for a
    dead worker), gathered as they finish. ``address``: ``auto`` or ``HOST:PORT`` of a
    running cluster, or ``local`` (a Ray instance on this machine with ``jobs`` CPUs). An
    already initialised Ray (``ray.init`` by the caller) is used as it is."""
    try:
        import ray
    except ImportError as exc:
        raise ConfigError(
            "--address needs Ray, which is not installed.",
            "pip install 'assemblyopt[cluster]', or leave --address out for the local pool.",
        ) from exc
    started = False
    if not ray.is_initialized():
        kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
        if address == "local":
            kwargs.update(num_cpus=jobs, object_store_memory=256 * 2**20)
        else:
            kwargs["address"] = address
        try:
            ray.init(**kwargs)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            raise ConfigError(
                f"cannot reach a Ray cluster at {address!r} ({exc}).",
                "Start one (ray start --head) or give its HOST:PORT; 'local' starts one here.",
            ) from exc
        started = True
    try:
        task = ray.remote(_ray_task)
        pending: dict[Any, Cell] = {}
        for cell in cells:
            ref = task.options(
                num_cpus=cell.cpus, max_retries=retries, name=f"cell {cell.key}"
            ).remote(cell.to_json(), pack_folder(out / cell.key))
            pending[ref] = cell
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            cell = pending.pop(done[0])
            try:
                record, packed = ray.get(done[0])
            except ray.exceptions.RayError as exc:  # retries used up, or the task was lost
                on_end(cell, {"error": f"{type(exc).__name__}: {exc}"}, retries + 1)
                continue
            unpack_folder(packed, out / cell.key)
            on_end(cell, record, 1)
    finally:
        if started:
            ray.shutdown()
