"""The report's rendering processes: `workers` spawned processes beside the model's process, or
the calling process itself for `workers=0`.

    with RenderPool(2) as pool:
        fut = pool.submit(render_shape, job)     # a concurrent.futures.Future
        pool.capacity                            # shapes worth keeping in flight (2 per worker)

Processes are spawned, not forked (the parent holds torch threads). They ignore Ctrl-C (the
report's process handles it and cancels what is queued) and, on Linux, are sent SIGTERM when the
report's process dies, so a `kill -9` of the report leaves no renderer running. A renderer that
dies (a crash, the OOM killer) fails the shapes it had; the pool is started afresh for the rest.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import signal
from collections.abc import Callable
from concurrent.futures.process import BrokenProcessPool
from typing import Any

_PR_SET_PDEATHSIG = 1


def _init_worker(warm: tuple[Callable[..., Any], Any] | None) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):  # not Linux: the worker ends when its queue closes
        pass
    if warm is not None:
        warm[0](warm[1])


class InlineExecutor(cf.Executor):
    """An executor that runs each call at once in the calling process (`workers=0`)."""

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> cf.Future[Any]:
        fut: cf.Future[Any] = cf.Future()
        try:
            fut.set_result(fn(*args, **kwargs))
        except Exception as exc:  # KeyboardInterrupt and SystemExit go through
            fut.set_exception(exc)
        return fut


class RenderPool:
    """`workers` rendering processes (see the module docstring)."""

    def __init__(self, workers: int, warm: tuple[Callable[..., Any], Any] | None = None):
        """`warm`: (fn, arg) run once in each process as it starts (imports, while the caller
        does something else)."""
        self.workers = int(workers)
        self.warm = warm
        self.executor: cf.Executor = self._start()

    @property
    def capacity(self) -> int:
        """Shapes to keep in flight: two per process (one rendering, one queued)."""
        return max(1, 2 * self.workers)

    def _start(self) -> cf.Executor:
        if self.workers <= 0:
            return InlineExecutor()
        executor = cf.ProcessPoolExecutor(
            max_workers=self.workers,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_init_worker,
            initargs=(self.warm,),
        )
        for _ in range(self.workers):  # each submit starts one more process: start them all now
            executor.submit(int)
        return executor

    def submit(self, fn: Callable[..., Any], *args: Any) -> cf.Future[Any]:
        """`fn(*args)` in a rendering process; a broken pool is started again first."""
        try:
            return self.executor.submit(fn, *args)
        except BrokenProcessPool:
            self.executor.shutdown(wait=False, cancel_futures=True)
            self.executor = self._start()
            return self.executor.submit(fn, *args)

    def close(self, cancel: bool = False) -> None:
        """Wait for the processes to finish (`cancel`: drop what has not started)."""
        self.executor.shutdown(wait=True, cancel_futures=cancel)

    def __enter__(self) -> RenderPool:
        return self

    def __exit__(self, exc_type: Any, *rest: Any) -> None:
        self.close(cancel=exc_type is not None)
