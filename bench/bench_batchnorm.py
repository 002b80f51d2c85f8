"""BatchNorm + ReLU in training: PyTorch's kernels against two fused forms (why none is used).

    .venv/bin/python bench/bench_batchnorm.py                 # 1 thread, SA1's (131072, 64)
    .venv/bin/python bench/bench_batchnorm.py --threads 2 --channels 128 --compile

BatchNorm forward + backward is about a quarter of a PointNet++ / DGCNN training step
(`bench_models.py --profile`). This times, on one (rows, C) tensor of the size of SA1's grouped
features at B=8 (8 x 512 x 32 rows), forward and forward + backward of

* ``eager``: ``F.relu_(F.batch_norm(y, ..., training=True))``, what `PointwiseLayer` runs;
* ``fused``: one autograd Function in plain PyTorch ops with the fewest passes over memory
  that eager ops allow (column sums as matrix-vector products, the centred second moment and
  the normalise + ReLU in cache-sized chunks, one saved output, a hand-written backward);
* ``compiled`` (``--compile``): ``torch.compile`` of the same function (inductor's C++ on the
  CPU; the first call compiles, which is timed apart).

Each is the best of ``--repeat`` calls, in thread CPU time (``time.thread_time``, steadier than
wall time on a shared machine) at one thread, in wall time otherwise; ``y * 1.0`` forward +
backward (the cost of making a fresh input) is timed alone and subtracted. The three are checked
against each other in float64 first.
"""

from __future__ import annotations

import argparse
import sys
import time

import torch
import torch.nn.functional as F
from torch import Tensor


class _FusedBatchNormReLU(torch.autograd.Function):
    """``relu(batch_norm(y))`` with batch statistics; y (R, C) contiguous."""

    chunk = 8192

    @staticmethod
    def forward(ctx, y: Tensor, weight: Tensor, bias: Tensor, eps: float) -> Tensor:  # type: ignore[override]
        rows, chunk = y.shape[0], _FusedBatchNormReLU.chunk
        ones = y.new_ones(rows)
        mean = (ones @ y) / rows
        second = y.new_zeros(y.shape[1])
        for part in y.split(chunk):
            centred = part - mean
            second += ones[: part.shape[0]] @ centred.mul_(centred)
        invstd = torch.rsqrt(second / rows + eps)
        scale = weight * invstd
        shift = bias - mean * scale
        out = torch.empty_like(y)
        for part, dst in zip(y.split(chunk), out.split(chunk)):
            torch.addcmul(shift, part, scale, out=dst).relu_()
        ctx.save_for_backward(y, out, mean, invstd, scale)
        return out

    @staticmethod
    def backward(ctx, grad: Tensor):  # type: ignore[override]
        y, out, mean, invstd, scale = ctx.saved_tensors
        rows, chunk = y.shape[0], _FusedBatchNormReLU.chunk
        ones = y.new_ones(rows)
        grad_y = torch.empty_like(y)
        sum_g = y.new_zeros(y.shape[1])
        sum_gy = y.new_zeros(y.shape[1])
        parts = zip(grad.split(chunk), out.split(chunk), y.split(chunk), grad_y.split(chunk))
        for g, o, part, dst in parts:
            torch.mul(g, o > 0, out=dst)
            first = ones[: dst.shape[0]]
            sum_g += first @ dst
            sum_gy += first @ (part - mean).mul_(dst)
        slope = -scale * invstd * invstd * sum_gy / rows
        const = -scale * sum_g / rows - slope * mean
        for part, dst in zip(y.split(chunk), grad_y.split(chunk)):
            dst.mul_(scale).addcmul_(part, slope).add_(const)
        return grad_y, invstd * sum_gy, sum_g, None


def eager(y: Tensor, weight: Tensor, bias: Tensor, eps: float) -> Tensor:
    return F.relu_(F.batch_norm(y, None, None, weight, bias, True, 0.1, eps))


def fused(y: Tensor, weight: Tensor, bias: Tensor, eps: float) -> Tensor:
    return _FusedBatchNormReLU.apply(y, weight, bias, eps)


def plain(y: Tensor, weight: Tensor, bias: Tensor, eps: float) -> Tensor:
    """The function torch.compile gets (no in-place ops)."""
    var, mean = torch.var_mean(y, 0, correction=0)
    return torch.relu((y - mean) * (torch.rsqrt(var + eps) * weight) + bias)


def _check(variants: dict) -> None:
    torch.manual_seed(0)
    y = torch.randn(4096, 16, dtype=torch.float64) + 2
    w = torch.rand(16, dtype=torch.float64) + 0.5
    b = torch.randn(16, dtype=torch.float64)
    g = torch.randn(4096, 16, dtype=torch.float64)
    ref = None
    for name, fn in variants.items():
        inputs = [t.clone().requires_grad_() for t in (y, w, b)]
        out = fn(inputs[0] * 1.0, inputs[1], inputs[2], 1e-5)
        grads = torch.autograd.grad(out, inputs, g)
        if ref is None:
            ref = (out, grads)
            continue
        torch.testing.assert_close(out, ref[0], rtol=1e-8, atol=1e-8, msg=f"{name} forward")
        for a, r in zip(grads, ref[1]):
            torch.testing.assert_close(a, r, rtol=1e-7, atol=1e-7, msg=f"{name} backward")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--rows", type=int, default=8 * 512 * 32)
    p.add_argument("--channels", type=int, default=64)
    p.add_argument("--repeat", type=int, default=9)
    p.add_argument("--compile", action="store_true", help="also time torch.compile")
    args = p.parse_args(argv)
    try:  # the allocator the CLI uses
        from xpoint.tuning import tune_glibc_allocator

        tune_glibc_allocator()
    except ImportError:
        pass
    torch.set_num_threads(args.threads)
    clock = time.thread_time if args.threads == 1 else time.perf_counter
    variants = {"eager": eager, "fused": fused}
    compile_s = None
    if args.compile:
        compiled = torch.compile(plain, dynamic=False)
        tic = time.perf_counter()
        _check({"eager": eager, "compiled": compiled})  # compiles the float64 check shapes
        variants["compiled"] = compiled
    _check(variants)
    x = torch.randn(args.rows, args.channels).add_(1.0).requires_grad_()
    w = torch.rand(args.channels).add_(0.5).requires_grad_()
    b = torch.randn(args.channels).requires_grad_()
    g = torch.randn(args.rows, args.channels)
    if args.compile:
        variants["compiled"](x * 1.0, w, b, 1e-5).backward(g)
        compile_s = time.perf_counter() - tic

    def best(fn) -> float:
        fn()
        times = []
        for _ in range(args.repeat):
            tic = clock()
            fn()
            times.append(clock() - tic)
        return min(times) * 1e3

    def fwd_bwd(fn):
        return lambda: fn(x * 1.0, w, b, 1e-5).backward(g)

    def fwd(fn):
        def run() -> None:
            with torch.no_grad():
                fn(x * 1.0, w, b, 1e-5)

        return run

    base_fb = best(lambda: (x * 1.0).backward(g))
    with torch.no_grad():
        base_f = best(lambda: x * 1.0)
    unit = "thread CPU ms" if args.threads == 1 else "wall ms"
    print(
        f"# torch {torch.__version__}, {args.threads} thread(s), ({args.rows}, {args.channels}) "
        f"float32, best of {args.repeat}, {unit}, the input copy subtracted"
        + (f"; torch.compile took {compile_s:.1f} s" if compile_s is not None else "")
    )
    print("| variant | forward | forward + backward |")
    print("|---|---|---|")
    for name, fn in variants.items():
        print(f"| {name} | {best(fwd(fn)) - base_f:.1f} | {best(fwd_bwd(fn)) - base_fb:.1f} |")
    print("# command: bench/bench_batchnorm.py " + " ".join(sys.argv[1:] if argv is None else argv))
    return 0


if __name__ == "__main__":
    sys.exit(main())
