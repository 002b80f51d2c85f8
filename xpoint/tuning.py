"""Process-wide speed settings: the glibc allocator, the OpenMP wait policy, NumPy's BLAS threads
and torch's thread count.

The CLI calls `apply` once, before any command imports torch, so every command runs in the
configuration `bench/` measures (`bench/bench_models.py`, `bench/bench_train.py`):

* **Allocator** (glibc Linux only): ``mallopt(M_MMAP_MAX=0, M_TRIM_THRESHOLD=2 GiB)``. By
  default glibc gives every allocation above 32 MB fresh ``mmap`` pages and returns them on
  free; in a VM each first touch of a 4 KiB page then costs microseconds, and a training step
  that allocates gigabytes spends much of its time in page faults. With these settings large
  tensors come from the heap and freed memory is kept for reuse (the price: a higher peak RSS,
  freed memory stays in the process).
* **OpenMP wait policy**: ``OMP_WAIT_POLICY=PASSIVE`` unless the environment sets one. With
  the default policy idle OpenMP threads spin between parallel regions; when other processes
  hold the cores, every region then waits for a descheduled spinner. It is read when OpenMP
  starts (on ``import torch``), so it only takes effect when `apply` runs first.
* **NumPy's and SciPy's BLAS** (OpenBLAS): one thread (``OPENBLAS_NUM_THREADS=1``) unless
  the environment sets it. Their BLAS calls in xpoint are tiny (the L-BFGS-B of the refits, 3x3
  covariances): with two threads every call woke and waited for the second, and the 57 refit
  fits of a projection took 1.9-3.0 CPU s instead of 0.1 (`bench/README.md`). torch's own
  threads are the next setting. Read when the library loads, so it takes effect only when
  `apply` runs before NumPy is imported.
* **Threads**: ``--threads N`` when given, else ``OMP_NUM_THREADS`` when set, else the
  per-command default in `DEFAULT_THREADS` (what the benchmark found fastest on a 2-core
  machine: one shape at a time does not pay for waking a second thread).

* **Side threads** (`side_threads`): where torch runs one thread, work made of many small
  independent products (the familiarity bank search) is handed out to up to two Python
  threads instead, each product on one thread as before (so the same numbers). An explicit
  ``--threads 1`` (or ``OMP_NUM_THREADS=1``) keeps it to one (`thread_limit`).

``XPOINT_TUNING=0`` in the environment turns all of it off (torch's defaults), which is how
the benchmark measures the difference.
"""

from __future__ import annotations

import ctypes
import os
import platform
import sys
from dataclasses import dataclass

__all__ = [
    "DEFAULT_THREADS",
    "Settings",
    "apply",
    "default_render_workers",
    "default_threads",
    "side_threads",
    "thread_limit",
    "tune_glibc_allocator",
    "usable_cores",
]

#: Threads per command when neither ``--threads`` nor ``OMP_NUM_THREADS`` says otherwise;
#: None means "torch's choice" (all cores). From bench/README.md: training epochs are faster
#: with 2 threads than 1 (bench/bench_train.py); a one-shape `explain` takes the same wall time
#: with 1 or 2 threads under the passive policy (bench/bench_threads.py), so the one-shape
#: commands use 1 and leave the other core free (report's worker processes inherit it).
DEFAULT_THREADS: dict[str, int | None] = {
    "train": None,
    "evaluate": None,
    "project": None,
    "explain": 1,
    "report": 1,
    "audit": 1,
    "data": None,
    "info": 1,
}

_M_TRIM_THRESHOLD, _M_MMAP_MAX = -1, -4

_LIMIT: int | None = None
"""The thread count the user asked for (``--threads`` or ``OMP_NUM_THREADS`` set before
`apply`), None when it is a default of `DEFAULT_THREADS` or torch's own."""


@dataclass(frozen=True)
class Settings:
    """What `apply` did: None where it left torch's default in place."""

    threads: int | None
    omp_wait_policy: str | None
    allocator_tuned: bool


def tune_glibc_allocator() -> bool:
    """Serve large allocations from the heap and keep freed memory (glibc only).

    Returns whether both settings took effect (False on other platforms and C libraries).
    """
    if platform.system() != "Linux":
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    return bool(mallopt(_M_MMAP_MAX, 0)) and bool(mallopt(_M_TRIM_THRESHOLD, 2**31 - 1))


def default_threads(command: str | None) -> int | None:
    """The benchmark's thread count for `command` (None: torch's default)."""
    return DEFAULT_THREADS.get(command or "", None)


def default_render_workers() -> int:
    """`xpoint report`'s rendering processes when `--workers` is not given: 2, or the CPU count
    when it is smaller. Drawing a shape's files costs about twice as much CPU as explaining it
    (bench/bench_report.py: 52 s of 70 CPU s for 200 shapes, 17.5 of them explaining), so two
    renderers keep up with one model process. On this project's 2-core machine, interleaved
    (bench/bench_report_workers.py, 3 rounds each, two sittings): with PNGs two workers were
    faster in 3 of 3 both times (medians 6.03 against 4.64 and 5.39 against 3.60 shapes/s);
    without PNGs, where the renderers have little to do, in 2 of 3 and 1 of 3 (13.27 against
    13.01 and 9.56 against 9.88)."""
    return max(1, min(2, os.cpu_count() or 1))


def usable_cores() -> int:
    """CPU cores this process may run on (its affinity mask where the OS has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # not Linux
        return max(1, os.cpu_count() or 1)


def thread_limit() -> int | None:
    """The thread count the user set (``--threads N``, or ``OMP_NUM_THREADS`` in the
    environment before `apply`); None when the count in force is a default."""
    return _LIMIT


def side_threads(most: int = 2) -> int:
    """Threads for work that torch's intra-op pool would split badly (many small products one
    after another: `xpoint.explain.familiarity.kth_bank_distance`): up to `most`, the usable
    cores and the user's `thread_limit`; 1 when torch already runs several threads (its own
    pool splits every product then).

    The commands that explain a shape at a time run torch with one thread (`DEFAULT_THREADS`),
    which leaves the second core of a 2-core machine idle while the model's process works
    through the familiarity bank search; `bench/bench_report_stages.py` measures the gain."""
    import torch

    if torch.get_num_threads() > 1:
        return 1
    return max(1, min(most, usable_cores(), _LIMIT or most))


def _disabled() -> bool:
    return os.environ.get("XPOINT_TUNING", "1").strip().lower() in ("0", "false", "no", "off")


def apply(command: str | None, threads: int | None = None) -> Settings:
    """Tune this process for `command`; call before torch is imported.

    Args:
        command: the subcommand (a key of `DEFAULT_THREADS`), or None.
        threads: ``--threads``; None picks ``OMP_NUM_THREADS`` or the command's default.

    Returns:
        The settings applied. With ``XPOINT_TUNING=0`` only an explicit `threads` is applied.
    """
    global _LIMIT
    if threads is not None and threads < 1:
        raise ValueError(f"--threads must be at least 1, got {threads}")
    _LIMIT = threads if threads is not None else _env_threads()
    if _disabled():
        if threads is not None:
            _set_threads(threads)
        return Settings(threads, None, False)
    if threads is None and not os.environ.get("OMP_NUM_THREADS"):
        threads = default_threads(command)
    if threads is not None:
        _set_threads(threads)
    policy = None
    if "torch" not in sys.modules and not os.environ.get("OMP_WAIT_POLICY"):
        policy = os.environ["OMP_WAIT_POLICY"] = "PASSIVE"
    if "numpy" not in sys.modules and not os.environ.get("OPENBLAS_NUM_THREADS"):
        os.environ["OPENBLAS_NUM_THREADS"] = "1"
    return Settings(threads, policy, tune_glibc_allocator())


def _env_threads() -> int | None:
    try:
        value = int(os.environ.get("OMP_NUM_THREADS", ""))
    except ValueError:
        return None
    return value if value >= 1 else None


def _set_threads(threads: int) -> None:
    """Before ``import torch`` through the environment (children inherit it), else directly."""
    os.environ["OMP_NUM_THREADS"] = str(threads)
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(threads)
