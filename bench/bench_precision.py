"""bf16 (and fp16) against fp32: training and inference throughput of full XPointNet models.

For every backbone, precision and (mode, batch) this builds the prototypical XPointNet
(`xpoint.models.build_model`, P_a 3, multi-class, D 128), sets `xpoint.precision.set_precision`
(the backbone under ``torch.autocast``; prototypes, losses stay fp32) and measures shapes/s:

* ``train``: the real training loss (`xpoint.losses.total_loss`: CE + Dice + cluster +
  separation) + backward + AdamW step, in train mode (fp16 with the GradScaler);
* ``infer``: the forward pass in eval mode under ``torch.inference_mode``.

Every configuration runs in a fresh subprocess, fp32 and bf16 of one configuration one after the
other, so both see the same machine load; each row reports the best and the median of the timed
iterations. ``ptv3`` is PointTransformerV3 at the size Pointcept defines (the ``ptv3`` preset),
``ptv3-cpu-small`` the ``ptv3-cpu-small`` preset's layout (at the same N here).

The forward FLOPs per shape (``torch.utils.flop_counter.FlopCounterMode``, fp32, eval mode)
are printed once per backbone.

``--rounds N`` repeats every row's jobs N times, interleaved, and keeps each cell's best (the
machine is shared); ``--baseline-tree DIR`` also times the checkout at DIR (``PYTHONPATH=DIR``,
this file's worker), interleaved with this tree: before/after in one sitting. These tables add
the CPU seconds (getrusage user + system) per iteration.

Examples::

    .venv/bin/python bench/bench_precision.py --markdown
    .venv/bin/python bench/bench_precision.py --backbones ptv3-cpu-small --seconds 3
    git worktree add --detach /tmp/before main
    PYTHONPATH=$PWD .venv/bin/python bench/bench_precision.py --runs train:8 --rounds 3 \
        --baseline-tree /tmp/before --markdown
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from typing import Any

DEFAULT_BACKBONES = ("pointnet2_msg", "dgcnn", "ptv3", "ptv3-cpu-small")
DEFAULT_RUNS = ("train:8", "infer:1", "infer:8")


def _config(backbone: str):
    from xpoint.config import resolve_config

    if backbone.startswith("ptv3"):
        preset = "ptv3-cpu-small" if backbone == "ptv3-cpu-small" else "ptv3"
        cfg = resolve_config(preset, None, ["model.feature_dim=128"])
    else:
        cfg = resolve_config(None, None, [f"model.backbone={backbone}"])
    return cfg


def run_job(job: dict[str, Any]) -> dict[str, Any]:
    """Measure one (backbone, precision, mode, batch) in this process."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from xpoint.losses import total_loss
    from xpoint.models import build_model
    from xpoint.precision import grad_scaler, optimizer_step, set_precision

    if job["threads"]:
        torch.set_num_threads(job["threads"])
    torch.manual_seed(0)
    cfg = _config(job["backbone"])
    model = set_precision(build_model(cfg.model), job["precision"])
    g = torch.Generator().manual_seed(0)
    b, n = job["batch"], job["points"]
    xyz = torch.nn.functional.normalize(torch.randn(b, n, 3, generator=g), dim=-1)
    xyz = xyz * torch.rand(b, n, 1, generator=g) ** (1 / 3)
    labels = (torch.rand(b, n, 18, generator=g) > 0.8).float()
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3)
    scaler = grad_scaler(job["precision"], "cpu")
    training = job["mode"] == "train"
    model.train(training)

    def step() -> None:
        if training:
            optimizer.zero_grad(set_to_none=True)
            loss = total_loss(model(xyz), labels, model, cfg.loss)["loss"]
            optimizer_step(loss, optimizer, model.parameters(), scaler, None)
        else:
            with torch.inference_mode():
                model(xyz)

    try:
        step()
    except ValueError as exc:
        return {"error": str(exc)}
    times: list[float] = []
    usage = resource.getrusage(resource.RUSAGE_SELF)
    cpu0 = usage.ru_utime + usage.ru_stime
    start = time.perf_counter()
    while time.perf_counter() - start < job["seconds"] or len(times) < job["min_iters"]:
        t = time.perf_counter()
        step()
        times.append(time.perf_counter() - t)
    usage = resource.getrusage(resource.RUSAGE_SELF)
    cpu_s = usage.ru_utime + usage.ru_stime - cpu0
    times.sort()
    out: dict[str, Any] = {
        "best_s": times[0],
        "median_s": times[len(times) // 2],
        "iterations": len(times),
        "threads": torch.get_num_threads(),
        "cpu_s_per_iter": cpu_s / len(times),
    }
    if job.get("flops"):
        model.eval()
        set_precision(model, "fp32")
        one = xyz[:1]
        counter = FlopCounterMode(display=False)
        with counter, torch.inference_mode():
            model(one)
        out["gflop_per_shape"] = counter.get_total_flops() / 1e9
        out["parameters"] = sum(p.numel() for p in model.backbone.parameters())
    return out


def sdpa_rows(patches: int = 60, length: int = 128, repeats: int = 5) -> list[list[str]]:
    """Forward and backward ms of `F.scaled_dot_product_attention` in fp32 and bf16 (best of
    `repeats`), on ptv3-cpu-small-like patches: (patches, heads, length, head dim)."""
    import torch
    import torch.nn.functional as F

    rows = []
    for heads, dim in ((2, 8), (4, 16)):
        for dtype in (torch.float32, torch.bfloat16):
            q, k, v = (
                torch.randn(patches, heads, length, dim, dtype=dtype, requires_grad=True)
                for _ in range(3)
            )
            fwd = bwd = float("inf")
            for _ in range(repeats):
                t0 = time.perf_counter()
                out = F.scaled_dot_product_attention(q, k, v)
                t1 = time.perf_counter()
                out.sum().backward()
                fwd, bwd = min(fwd, t1 - t0), min(bwd, time.perf_counter() - t1)
            name = str(dtype).replace("torch.", "")
            shape = f"{patches}x{heads}x{length}x{dim}"
            rows.append([shape, name, f"{fwd * 1e3:.1f}", f"{bwd * 1e3:.1f}"])
    return rows


def _spawn(job: dict[str, Any], omp_wait_policy: str, tree: str | None = None) -> dict[str, Any]:
    """Run `job` in a fresh process with this file's worker, importing xpoint from the checkout
    at `tree` when given (``PYTHONPATH=tree``: the same harness timing that tree's code)."""
    env = dict(os.environ)
    if omp_wait_policy != "default":
        env["OMP_WAIT_POLICY"] = omp_wait_policy.upper()
    if tree is not None:
        env["PYTHONPATH"] = os.path.abspath(tree)
    cmd = [sys.executable, os.path.abspath(__file__), "--worker", json.dumps(job)]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["no output"]
        return {"error": f"worker failed ({proc.returncode}): {tail[0]}"}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _table(rows: list[list[str]], header: list[str], markdown: bool) -> None:
    if markdown:
        print("| " + " | ".join(header) + " |")
        print("|" + "|".join("---" for _ in header) + "|")
        for r in rows:
            print("| " + " | ".join(r) + " |")
        return
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
    print("  ".join(h.rjust(w) for h, w in zip(header, widths)))
    for r in rows:
        print("  ".join(c.rjust(w) for c, w in zip(r, widths)))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--worker", help=argparse.SUPPRESS)
    p.add_argument("--backbones", default=",".join(DEFAULT_BACKBONES))
    p.add_argument("--runs", default=",".join(DEFAULT_RUNS), help="mode:batch list")
    p.add_argument("--precisions", default="fp32,bf16", help="compared against the first")
    p.add_argument("--points", type=int, default=2048)
    p.add_argument("--seconds", type=float, default=5.0, help="timed seconds per row")
    p.add_argument("--min-iters", type=int, default=3)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--omp-wait-policy", choices=("default", "passive", "active"), default="passive")
    p.add_argument("--markdown", action="store_true")
    p.add_argument(
        "--baseline-tree",
        help="also run every job with the checkout at this path (e.g. a `git worktree` of the "
        "commit before a change), interleaved with this tree's: before/after in one sitting",
    )
    p.add_argument(
        "--rounds",
        type=int,
        default=1,
        help="repeat each row's jobs this many times, interleaved, and keep the best (a shared "
        "machine's load moves single runs)",
    )
    p.add_argument(
        "--sdpa", action="store_true", help="only time scaled_dot_product_attention fp32 vs bf16"
    )
    args = p.parse_args(argv)
    if args.worker:
        print(json.dumps(run_job(json.loads(args.worker))))
        return 0
    if args.sdpa:
        if args.threads:
            import torch

            torch.set_num_threads(args.threads)
        header = ["q/k/v shape", "dtype", "forward ms", "backward ms"]
        _table(sdpa_rows(), header, args.markdown)
        print(f"# load average {os.getloadavg()[0]:.2f}")
        return 0
    precisions = [s for s in args.precisions.split(",") if s]
    runs = [(r.split(":")[0], int(r.split(":")[1])) for r in args.runs.split(",") if r]
    if args.baseline_tree or args.rounds > 1:
        return _compare_trees(args, precisions, runs)
    print(
        f"# {time.strftime('%Y-%m-%d %H:%M:%S')}  load average {os.getloadavg()[0]:.2f}  "
        f"N={args.points}  command: {' '.join([sys.argv[0], *(argv or sys.argv[1:])])}"
    )
    header = ["backbone", "mode", "B"]
    for prec in precisions:
        header += [f"{prec} shapes/s", f"{prec} median ms"]
    header += [f"{prec}/{precisions[0]}" for prec in precisions[1:]]
    rows, flops = [], []
    for backbone in [s for s in args.backbones.split(",") if s]:
        for i, (mode, batch) in enumerate(runs):
            row, rates = [backbone, mode, str(batch)], []
            for prec in precisions:
                job = _job(args, backbone, prec, mode, batch, i == 0 and prec == precisions[0])
                r = _spawn(job, args.omp_wait_policy)
                if "error" in r:
                    row += ["n/a", "n/a"]
                    rates.append(None)
                    print(f"# {backbone} {prec} {mode} B={batch}: {r['error']}", file=sys.stderr)
                    continue
                if "gflop_per_shape" in r:
                    flops.append((backbone, r["gflop_per_shape"], r["parameters"]))
                rates.append(batch / r["best_s"])
                row += [f"{rates[-1]:.2f}", f"{r['median_s'] * 1e3:.0f}"]
            for rate in rates[1:]:
                ok = rate is not None and rates[0] is not None
                row.append(f"{rate / rates[0]:.2f}x" if ok else "n/a")
            rows.append(row)
            print("# " + "  ".join(row), file=sys.stderr, flush=True)
    _table(rows, header, args.markdown)
    print()
    _table(
        [[b, f"{f:.2f}", f"{n / 1e6:.2f}"] for b, f, n in flops],
        ["backbone", "forward GFLOP/shape (fp32)", "backbone params (M)"],
        args.markdown,
    )
    print(f"# finished {time.strftime('%H:%M:%S')}  load average {os.getloadavg()[0]:.2f}")
    return 0


def _job(
    args: argparse.Namespace, backbone: str, prec: str, mode: str, batch: int, flops: bool
) -> dict[str, Any]:
    """One measurement's description, as `_spawn` passes it to the child process."""
    return {
        "backbone": backbone,
        "precision": prec,
        "mode": mode,
        "batch": batch,
        "points": args.points,
        "seconds": args.seconds,
        "min_iters": args.min_iters,
        "threads": args.threads,
        "flops": flops,
    }


def _compare_trees(
    args: argparse.Namespace, precisions: list[str], runs: list[tuple[str, int]]
) -> int:
    """Before (``--baseline-tree``) against after (this tree), every precision, `args.rounds`
    interleaved rounds per row (before fp32, before bf16, after fp32, after bf16, ...); each
    cell is the best iteration over the rounds, CPU s = getrusage user + system per iteration
    of the round with that best. Without a baseline tree: this tree's precisions only."""
    trees: list[tuple[str, str | None]] = (
        [("before", args.baseline_tree), ("after", None)] if args.baseline_tree else [("", None)]
    )
    print(
        f"# {time.strftime('%Y-%m-%d %H:%M:%S')}  load average "
        f"{' '.join(f'{v:.2f}' for v in os.getloadavg())}  N={args.points}  command: "
        f"{' '.join([sys.argv[0], *sys.argv[1:]])}"
    )
    header = ["backbone", "mode", "B"]
    for name, _ in trees:
        for prec in precisions:
            header += [f"{name} {prec} shapes/s".strip(), f"{name} {prec} CPU s".strip()]
        header += [f"{name} {prec}/{precisions[0]}".strip() for prec in precisions[1:]]
    if args.baseline_tree:
        header += [f"after/before {prec}" for prec in precisions]
    rows, loads = [], []
    for backbone in [s for s in args.backbones.split(",") if s]:
        for mode, batch in runs:
            best: dict[tuple[str, str], dict[str, Any]] = {}
            for _ in range(max(1, args.rounds)):
                for name, tree in trees:
                    for prec in precisions:
                        job = _job(args, backbone, prec, mode, batch, flops=False)
                        r = _spawn(job, args.omp_wait_policy, tree)
                        loads.append(os.getloadavg()[0])
                        if "error" in r:
                            print(
                                f"# {name} {backbone} {prec} {mode}: {r['error']}", file=sys.stderr
                            )
                            continue
                        key = (name, prec)
                        if key not in best or r["best_s"] < best[key]["best_s"]:
                            best[key] = r
            row = [backbone, mode, str(batch)]
            rate: dict[tuple[str, str], float | None] = {}
            for name, _ in trees:
                for prec in precisions:
                    r = best.get((name, prec))
                    rate[name, prec] = batch / r["best_s"] if r else None
                    cpu = r.get("cpu_s_per_iter") if r else None
                    row += [
                        f"{rate[name, prec]:.2f}" if r else "n/a",
                        f"{cpu:.2f}" if cpu is not None else "n/a",
                    ]
                for prec in precisions[1:]:
                    a, b = rate[name, prec], rate[name, precisions[0]]
                    row.append(f"{a / b:.2f}x" if a and b else "n/a")
            for prec in precisions if args.baseline_tree else []:
                a, b = rate["after", prec], rate["before", prec]
                row.append(f"{a / b:.2f}x" if a and b else "n/a")
            rows.append(row)
            print("# " + "  ".join(row), file=sys.stderr, flush=True)
    _table(rows, header, args.markdown)
    print(
        f"# finished {time.strftime('%H:%M:%S')}  load average during the jobs "
        f"{min(loads):.2f}-{max(loads):.2f}, now {os.getloadavg()[0]:.2f}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
