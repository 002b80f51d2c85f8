"""`xpoint report` under `torchrun --nproc_per_node=N`: each rank explains and renders a shard.

The scan (in the order `scan_shapes` lists it) is cut into the batches one process explains
(`batch_size` consecutive shapes) and batch b goes to rank b % W, so every shape is explained in
the same batch as in one process and comes out bit-identical. Rank 0 alone opens the report
folder (its marker and its lock, `ReportFolder.open`) and writes the shared assets, before any
other rank writes; the others write their shapes' files through an unlocked `ReportFolder`, as
the rendering workers do (the manifest takes their lines with O_APPEND). When every rank is
done, rank 0 gathers each shape's row and metrics, the failures and the counts, and writes the
gallery, `index.html` and `report.json` alone. So the report is the one a single process
writes, apart from what differs between any two runs (the timings, creation times) and
report.json's `run.world_size`.
Without a process group (or with one rank) nothing here changes anything.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator, Sequence
from typing import Any

from xpoint.errors import UsageError
from xpoint.reports.report_folder import ReportFolder


def _ranks() -> tuple[int, int]:
    """(rank, world size); (0, 1) without a process group."""
    from xpoint.distributed import context

    ctx = context()
    return (ctx.rank, ctx.world_size) if ctx.enabled else (0, 1)


def is_main() -> bool:
    """True on rank 0 (and in a single process)."""
    return _ranks()[0] == 0


def world_size() -> int:
    return _ranks()[1]


def my_shapes(shapes: Sequence[Any], batch_size: int) -> list[Any]:
    """This rank's shard of the scan (all of it when single): the batches ``rank, rank + W,
    ...`` of `batch_size` consecutive shapes, so each shape is explained in the batch one
    process explains it in (`xpoint.distributed.shard`)."""
    from xpoint.distributed import shard

    return [shapes[i] for i in shard(len(shapes), batch_size)]


@contextlib.contextmanager
def open_folder(out: str | os.PathLike[str], command: str) -> Iterator[ReportFolder]:
    """`ReportFolder.open(out)` on rank 0; on the other ranks, once rank 0 holds the folder,
    an unlocked `ReportFolder(out)` (and rank 0's refusal, one line, when it could not open
    it). Closed (rank 0: the manifest compacted, the lock released) on leaving."""
    from xpoint.distributed import all_gather_objects

    rank, world = _ranks()
    folder: ReportFolder | None = None
    failure: BaseException | None = None
    if rank == 0:
        try:
            folder = ReportFolder.open(out, command=command)
        except Exception as exc:
            failure = exc
    if world > 1:
        refusal = all_gather_objects(None if failure is None else str(failure))[0]
        if refusal is not None and rank != 0:
            raise UsageError(refusal)
    if failure is not None:
        raise failure
    if folder is None:
        folder = ReportFolder(out)
    try:
        yield folder
    finally:
        folder.close()  # unlocked folders: a no-op


def gather_run(run: Any, scan_keys: Sequence[str]) -> None:
    """Merge every rank's outcome into `run` on rank 0 (rows, metrics, failures, counts,
    seconds), the failures in scan order (a single process's too). Every rank must call it."""
    from xpoint.distributed import all_gather_objects

    order = {key: i for i, key in enumerate(scan_keys)}

    def in_scan_order(failed: list[dict[str, str]]) -> None:
        failed.sort(key=lambda f: order.get(f.get("key", ""), len(order)))

    if world_size() == 1:
        in_scan_order(run.failed)
        return
    mine = {
        "rows": run.rows,
        "metrics": run.metrics,
        "failed": run.failed,
        "rendered": run.rendered,
        "skipped": run.skipped,
        "explain_s": run.explain_s,
    }
    parts = all_gather_objects(mine)
    if not is_main():
        return
    run.rows, run.metrics, run.failed = {}, {}, []
    run.rendered = run.skipped = 0
    run.explain_s = 0.0
    for part in parts:
        run.rows.update(part["rows"])
        run.metrics.update(part["metrics"])
        run.failed += part["failed"]
        run.rendered += part["rendered"]
        run.skipped += part["skipped"]
        run.explain_s += part["explain_s"]
    in_scan_order(run.failed)


__all__ = ["gather_run", "is_main", "my_shapes", "open_folder", "world_size"]
