"""Read ahead of the model: an iterable's next items prepared on a background thread.

    for batch in prefetch(loader, depth=2):    # the same items, in the same order
        model(batch["points"])

Reading a shape costs about as much as running the model on it on a CPU (the farthest point
sampling of `ShapeDataset` is a Python loop over numpy), so a pass over a dataset that reads
and runs in turn leaves the second core idle. `prefetch` reads on a thread while the caller
computes: the items, their order and everything the reads cache (a dataset's resampling
indices) are what a plain loop gives, because it is the same loop, one thread away. While the
reader is behind, the caller may do other work of its own (`idle`: a projection runs the
familiarity calibration's extra forward passes there). Errors in
the reader are raised in the caller, at the item where they happened; a caller that stops
early (break, an exception, a closed generator) stops the reader.

A thread, not a process: the dataset's caches stay in this process, nothing is pickled, and
torch's and numpy's kernels release the GIL. `depth` bounds the items held (memory: depth
batches). With `depth=0`, or where `XPOINT_PREFETCH=0`, nothing runs in the background.
"""

from __future__ import annotations

import os
import queue
import threading
from collections.abc import Callable, Iterable, Iterator
from typing import Any, TypeVar

T = TypeVar("T")

_DONE = object()


class _Failed:
    def __init__(self, error: BaseException) -> None:
        self.error = error


def enabled() -> bool:
    """False where the environment turns read-ahead off (`XPOINT_PREFETCH=0`)."""
    return os.environ.get("XPOINT_PREFETCH", "1").strip() not in ("0", "false", "no", "off")


def prefetch(
    items: Iterable[T], depth: int = 2, idle: Callable[[], bool] | None = None
) -> Iterator[T]:
    """The items of `items`, in order, read up to `depth` ahead on a background thread.

    `idle`: called in the caller's thread, between items, while the next item is not read yet;
    it does one unit of other work and returns True, or returns False when it has none ready
    (then the caller waits for the reader)."""
    if depth <= 0 or not enabled():
        yield from items
        return
    slots: queue.Queue[Any] = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def put(value: Any) -> bool:
        while not stop.is_set():
            try:
                slots.put(value, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def read() -> None:
        try:
            for item in items:
                if not put(item):
                    return
        except BaseException as error:  # handed to the caller, raised there
            put(_Failed(error))
            return
        put(_DONE)

    reader = threading.Thread(target=read, name="xpoint-prefetch", daemon=True)
    reader.start()
    try:
        while True:
            try:
                value = slots.get_nowait()
            except queue.Empty:
                if idle is not None and idle():
                    continue
                value = slots.get()
            if value is _DONE:
                return
            if isinstance(value, _Failed):
                raise value.error
            yield value
    finally:
        stop.set()
        reader.join()


__all__ = ["enabled", "prefetch"]
