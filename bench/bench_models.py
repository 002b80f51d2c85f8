"""Throughput, memory and FLOP efficiency of the xpoint backbones (and full models).

For each backbone, batch size and mode (``infer``: forward only in eval mode under
``torch.inference_mode``; ``train``: forward + backward + AdamW step in train mode) this prints
shapes/s, ms per iteration, FLOPs per shape (``torch.utils.flop_counter.FlopCounterMode``: the
matmuls the implementation really runs, forward and backward), the achieved FLOP rate as a
fraction of this machine's float32 matmul throughput (a large ``torch.mm`` timed in the same
run), and peak memory.

Every configuration runs in a fresh subprocess, so peak memory is that process's own: on the
CPU the growth of its peak RSS (``getrusage`` max RSS) from just before the first iteration to
the end; on CUDA ``torch.cuda.max_memory_allocated``.

When ``xpoint.models.build_model`` is importable, ``--models`` may also name ``proto`` and
``baseline``: the full XPointNet with prototypes and its plain-head baseline on the same
backbone (the training loss is then the mean logit, a stand-in for the real loss: it exercises
every parameter of the model).

Allocator: on glibc Linux, PyTorch's large CPU tensors come from fresh ``mmap`` pages, and in
a VM each first touch of a 4 KiB page costs microseconds, so a step that allocates gigabytes
spends much of its time in page faults. ``--allocator tuned`` (the default) makes glibc serve
every allocation from its heap and keep freed memory for reuse
(``mallopt(M_MMAP_MAX=0, M_TRIM_THRESHOLD=2 GiB)``, set in the worker before torch is
imported): faster, at the price of a higher peak RSS (freed memory is not returned and the
heap fragments). ``--allocator system`` leaves glibc alone.

Threads: with the default ``OMP_WAIT_POLICY`` OpenMP threads spin between parallel regions;
when other processes hold the cores, every region then waits for a descheduled thread. On a
shared machine ``--omp-wait-policy passive`` (or ``--threads 1``) is often several times
faster; on an idle one the default is best.

Examples::

    .venv/bin/python bench/bench_models.py --markdown
    .venv/bin/python bench/bench_models.py --backbones pointnet2_ssg --batch-sizes 8 \\
        --modes train --seconds 10 --repeat 2
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import platform
import resource
import subprocess
import sys
import time
from dataclasses import dataclass
from typing import Any

DEFAULT_BACKBONES = ("pointnet2_msg", "pointnet2_ssg", "dgcnn")


# ----------------------------------------------------------------- allocator


def tune_glibc_allocator() -> bool:
    """Keep freed heap memory for reuse instead of returning it to the OS (glibc only).

    The same call as `xpoint.tuning.tune_glibc_allocator`, which the CLI makes (used when the
    tree under test has it; the copy below is for older trees). Returns whether both settings
    took effect.
    """
    try:
        from xpoint.tuning import tune_glibc_allocator as from_xpoint
    except ImportError:
        pass
    else:
        return from_xpoint()
    if platform.system() != "Linux":
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return False
    m_trim_threshold, m_mmap_max = -1, -4
    return bool(libc.mallopt(m_mmap_max, 0)) and bool(libc.mallopt(m_trim_threshold, 2**31 - 1))


# ----------------------------------------------------------------- worker (one configuration)


@dataclass(frozen=True)
class Job:
    """One measurement: a model, a batch size and a mode."""

    backbone: str
    model: str  # backbone | proto | baseline
    batch: int
    mode: str  # infer | train
    points: int
    seconds: float
    device: str
    threads: int | None
    width: float
    knn: int
    feature_dim: int
    seed: int = 0
    profile: int = 0


def _build(job: Job):
    from xpoint.config import ModelConfig
    from xpoint.models.registry import create_backbone

    cfg = ModelConfig(
        backbone=job.backbone,
        width=job.width,
        knn=job.knn,
        feature_dim=job.feature_dim,
        prototypes=job.model == "proto",
    )
    if job.model == "backbone":
        return create_backbone(cfg)
    from xpoint.models import build_model

    return build_model(cfg)


def _loss(out: Any):
    """A scalar that depends on every output of a backbone or model."""
    logits = getattr(out, "logits", out)
    return logits.float().mean()


def run_job(job: Job) -> dict[str, Any]:
    """Measure one configuration in this process (call it in a fresh one)."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from xpoint.runtime import resolve_device

    if job.threads:
        torch.set_num_threads(job.threads)
    torch.manual_seed(job.seed)
    device = resolve_device(job.device)
    model = _build(job).to(device)
    g = torch.Generator().manual_seed(job.seed)
    direction = torch.nn.functional.normalize(
        torch.randn(job.batch, job.points, 3, generator=g), dim=-1
    )
    xyz = (direction * torch.rand(job.batch, job.points, 1, generator=g) ** (1 / 3)).to(device)
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3)
    training = job.mode == "train"
    model.train(training)

    def sync() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    def step() -> None:
        if training:
            optimizer.zero_grad(set_to_none=True)
            _loss(model(xyz)).backward()
            optimizer.step()
        else:
            with torch.inference_mode():
                model(xyz)
        sync()

    result: dict[str, Any] = {"threads": torch.get_num_threads(), "device": str(device)}
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    try:
        step()
        step()
    except ValueError as exc:  # e.g. DGCNN's batch-1 training
        return {**result, "error": str(exc)}
    times = []
    start = time.perf_counter()
    while time.perf_counter() - start < job.seconds or len(times) < 3:
        t = time.perf_counter()
        step()
        times.append(time.perf_counter() - t)
    if device.type == "cuda":
        peak_mb = torch.cuda.max_memory_allocated(device) / 2**20
    else:  # ru_maxrss is in KiB on Linux
        peak_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss_before) / 1024
    counter = FlopCounterMode(display=False)
    with counter:
        if training:
            optimizer.zero_grad(set_to_none=True)
            _loss(model(xyz)).backward()
        else:
            with torch.inference_mode():
                model(xyz)
    if job.profile:
        from torch.profiler import ProfilerActivity, profile

        activities = [ProfilerActivity.CPU] + (
            [ProfilerActivity.CUDA] if device.type == "cuda" else []
        )
        with profile(activities=activities) as prof:
            step()
        sort = "self_cuda_time_total" if device.type == "cuda" else "self_cpu_time_total"
        result["profile"] = prof.key_averages().table(sort_by=sort, row_limit=job.profile)
    times.sort()
    result.update(
        {
            "iterations": len(times),
            "best_s": times[0],
            "median_s": times[len(times) // 2],
            "flops_per_shape": counter.get_total_flops() / job.batch,
            "peak_mb": peak_mb,
            "parameters": sum(p.numel() for p in model.parameters()),
        }
    )
    return result


# ----------------------------------------------------------------- matmul peak


def matmul_gflops(
    seconds: float, threads: int | None, device_spec: str, size: int = 2048, chunk: float = 0.25
) -> float:
    """The best float32 ``torch.mm`` rate (GFLOP/s) over chunks of `chunk` seconds."""
    import torch

    from xpoint.runtime import resolve_device

    if threads:
        torch.set_num_threads(threads)
    device = resolve_device(device_spec)
    a = torch.randn(size, size, device=device)
    b = torch.randn(size, size, device=device)
    c = torch.empty(size, size, device=device)

    def sync() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    for _ in range(3):
        torch.mm(a, b, out=c)
    sync()
    best = 0.0
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        t, reps = time.perf_counter(), 0
        while time.perf_counter() - t < chunk:
            torch.mm(a, b, out=c)
            reps += 1
            if device.type == "cuda" and reps % 10 == 0:
                sync()
        sync()
        best = max(best, 2 * size**3 * reps / (time.perf_counter() - t) / 1e9)
    return best


# ----------------------------------------------------------------- driver


def _spawn(job: Job, allocator: str, omp_wait_policy: str, src: str | None) -> dict[str, Any]:
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    if omp_wait_policy != "default":
        env["OMP_WAIT_POLICY"] = omp_wait_policy.upper()
    # The xpoint tree to measure: `src`, else the checkout this script is in (not whatever
    # xpoint the interpreter would import, e.g. another checkout installed in editable mode).
    env["PYTHONPATH"] = src or os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    payload = json.dumps(job.__dict__)
    cmd = [sys.executable, os.path.abspath(__file__), "--worker", payload, "--allocator", allocator]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["no output"]
        return {"error": f"worker failed ({proc.returncode}): {tail[0]}"}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _build_model_available() -> bool:
    try:
        from xpoint.models import build_model  # noqa: F401
    except ImportError:
        return False
    return True


def _rows(
    results: list[tuple[Job, str, dict[str, Any]]], peaks: dict[int, float]
) -> list[list[str]]:
    rows = []
    for job, tree, r in results:
        head = [job.backbone, job.model, str(job.batch), job.mode, tree, str(r.get("threads", ""))]
        if "error" in r:
            rows.append(head + ["n/a"] * (len(_HEADER) - len(head)))
            continue
        rate = job.batch / r["best_s"]
        gflop = r["flops_per_shape"] / 1e9
        achieved = gflop * rate
        peak = peaks.get(r["threads"]) or max(peaks.values())
        rows.append(
            head
            + [
                f"{rate:.2f}",
                f"{r['best_s'] * 1e3:.0f}",
                f"{r['median_s'] * 1e3:.0f}",
                f"{gflop:.2f}",
                f"{achieved:.1f}",
                f"{100 * achieved / peak:.1f}",
                f"{r['peak_mb']:.0f}",
            ]
        )
    return rows


_HEADER = [
    "backbone",
    "model",
    "B",
    "mode",
    "tree",
    "threads",
    "shapes/s",
    "best ms",
    "median ms",
    "GFLOP/shape",
    "GFLOP/s",
    "% mm peak",
    "peak MB",
]


def _print_table(rows: list[list[str]], markdown: bool) -> None:
    if markdown:
        print("| " + " | ".join(_HEADER) + " |")
        print("|" + "|".join("---" for _ in _HEADER) + "|")
        for r in rows:
            print("| " + " | ".join(r) + " |")
        return
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(_HEADER)]
    print("  ".join(h.rjust(w) for h, w in zip(_HEADER, widths)))
    for r in rows:
        print("  ".join(c.rjust(w) for c, w in zip(r, widths)))


def _csv(text: str, cast=str) -> list:
    return [cast(t) for t in text.split(",") if t.strip()]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--backbones",
        default=",".join(DEFAULT_BACKBONES),
        help="comma-separated backbone names (default: %(default)s)",
    )
    p.add_argument(
        "--models",
        default=None,
        help="comma-separated of backbone, proto, baseline (default: all three "
        "when xpoint.models.build_model exists, else backbone)",
    )
    p.add_argument("--batch-sizes", default="1,8,16", help="default: %(default)s")
    p.add_argument("--modes", default="infer,train", help="default: %(default)s")
    p.add_argument("--points", type=int, default=2048, help="N (default: %(default)s)")
    p.add_argument(
        "--seconds",
        type=float,
        default=5.0,
        help="timed seconds per measurement, after 2 warm-up steps (at least 3 "
        "iterations; default: %(default)s)",
    )
    p.add_argument(
        "--repeat",
        type=int,
        default=1,
        help="fresh-process runs per configuration, the best is kept (default: %(default)s)",
    )
    p.add_argument("--device", default="auto", help="auto, cpu, cuda[:i] (default: auto)")
    p.add_argument(
        "--threads",
        default=None,
        help="comma-separated torch thread counts, each measured (default: torch's choice, "
        "which is what `xpoint train` uses)",
    )
    p.add_argument(
        "--before",
        default=None,
        metavar="DIR",
        help="also measure the xpoint tree in DIR (e.g. a `git archive` of an older commit), "
        "interleaved with this one: each repeat runs every variant once",
    )
    p.add_argument("--width", type=float, default=1.0, help="model.width (default: 1.0)")
    p.add_argument("--knn", type=int, default=20, help="DGCNN's k (default: 20)")
    p.add_argument("--feature-dim", type=int, default=128, help="D (default: 128)")
    p.add_argument(
        "--allocator",
        choices=("tuned", "system"),
        default="tuned",
        help="see the module docstring (default: tuned)",
    )
    p.add_argument(
        "--omp-wait-policy",
        choices=("default", "passive", "active"),
        default="passive",
        help="OMP_WAIT_POLICY of the workers: passive threads sleep between "
        "parallel regions instead of spinning, which is much faster when "
        "other processes share the cores (default: passive, what the CLI sets; "
        "`default` leaves it unset)",
    )
    p.add_argument(
        "--mm-seconds",
        type=float,
        default=3.0,
        help="seconds of matmul timing, before and after the runs (default: 3)",
    )
    p.add_argument(
        "--profile",
        type=int,
        default=0,
        metavar="ROWS",
        help="also profile one step of each configuration (torch.profiler) and "
        "print its top ROWS operators by self time",
    )
    p.add_argument("--markdown", action="store_true", help="print a Markdown table")
    p.add_argument("--json", default=None, help="also write the raw results to this file")
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)

    if args.worker is not None:
        if args.allocator == "tuned":
            tune_glibc_allocator()
        print(json.dumps(run_job(Job(**json.loads(args.worker)))))
        return 0

    import torch

    models = (
        _csv(args.models)
        if args.models
        else (["backbone", "proto", "baseline"] if _build_model_available() else ["backbone"])
    )
    unknown = sorted(set(models) - {"backbone", "proto", "baseline"})
    if unknown:
        p.error(f"--models: unknown {', '.join(unknown)}")
    if any(m != "backbone" for m in models) and not _build_model_available():
        p.error("--models proto/baseline need xpoint.models.build_model")
    thread_counts = _csv(args.threads, int) if args.threads else [None]
    groups = [  # the variants of one configuration (thread counts, trees) run interleaved
        [
            Job(
                backbone=b,
                model=m,
                batch=bs,
                mode=mode,
                points=args.points,
                seconds=args.seconds,
                device=args.device,
                threads=t,
                width=args.width,
                knn=args.knn,
                feature_dim=args.feature_dim,
                profile=args.profile,
            )
            for t in thread_counts
        ]
        for b in _csv(args.backbones)
        for m in models
        for bs in _csv(args.batch_sizes, int)
        for mode in _csv(args.modes)
    ]
    trees = [("before", os.path.abspath(args.before))] if args.before else []
    trees.append(("this", None))

    started = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    peaks_before = {t: matmul_gflops(args.mm_seconds, t, args.device) for t in thread_counts}
    results: list[tuple[Job, str, dict[str, Any]]] = []
    for group in groups:
        best: dict[tuple[int, str], dict[str, Any]] = {}
        for _ in range(max(1, args.repeat)):  # interleaved: every variant once per repeat
            for i, job in enumerate(group):
                for tree, src in trees:
                    r = _spawn(job, args.allocator, args.omp_wait_policy, src)
                    old = best.get((i, tree))
                    if old is None or (
                        "error" not in r and ("error" in old or r["best_s"] < old["best_s"])
                    ):
                        best[(i, tree)] = r
        for i, job in enumerate(group):
            for tree, _ in trees:
                r = best[(i, tree)]
                results.append((job, tree, r))
                shown = r.get("error") or f"{job.batch / r['best_s']:.2f} shapes/s"
                print(
                    f"# {job.backbone} {job.model} B={job.batch} {job.mode} {tree} "
                    f"threads={job.threads}: {shown}",
                    file=sys.stderr,
                    flush=True,
                )
    peaks_after = {t: matmul_gflops(args.mm_seconds, t, args.device) for t in thread_counts}
    peaks = {}
    for t in thread_counts:
        actual = t or torch.get_num_threads()
        peaks[actual] = max(peaks_before[t], peaks_after[t])

    device = next((r["device"] for _, _, r in results if "device" in r), args.device)
    print(
        f"# {started}: torch {torch.__version__}, device {device}, allocator {args.allocator}, "
        f"OMP_WAIT_POLICY {args.omp_wait_policy}, N={args.points}, width {args.width}, "
        f"k {args.knn}, D {args.feature_dim}, best of {args.repeat} fresh processes"
        + (f", interleaved with {args.before}" if args.before else "")
    )
    for t in thread_counts:
        actual = t or torch.get_num_threads()
        print(
            f"# float32 matmul (2048x2048 torch.mm) at {actual} threads: "
            f"{peaks_before[t]:.0f} GFLOP/s before, {peaks_after[t]:.0f} after the runs; "
            f"the % column uses {peaks[actual]:.0f}"
        )
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    if load:
        print(
            f"# load average at the end: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} "
            f"on {os.cpu_count()} CPUs (a machine shared with other jobs)"
        )
    print("# command: bench/bench_models.py " + " ".join(sys.argv[1:] if argv is None else argv))
    _print_table(_rows(results, peaks), args.markdown)
    errors = sorted({r["error"] for _, _, r in results if "error" in r})
    for message in errors:
        print(f"# n/a: {message}")
    for job, tree, r in results:
        if r.get("profile"):
            print(
                f"\n## profile: {job.backbone} {job.model} B={job.batch} {job.mode} {tree} "
                f"threads {r.get('threads')}\n"
            )
            print(r["profile"])
    if args.json:
        from xpoint.io import write_json

        write_json(
            args.json,
            {
                "matmul_gflops": {str(t): v for t, v in peaks.items()},
                "allocator": args.allocator,
                "omp_wait_policy": args.omp_wait_policy,
                "results": [{**job.__dict__, "tree": tree, **r} for job, tree, r in results],
            },
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
