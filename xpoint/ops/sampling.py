"""Fast, batched point-cloud ops in pure PyTorch (CPU and CUDA, no custom kernels).

Semantics follow the CUDA ops the 3D-AffordanceNet benchmark uses (Erik Wijmans'
``pointnet2_ops``): farthest point sampling starts at index 0 and is deterministic; the ball
query returns the first ``nsample`` in-radius points in index order (strictly ``d² < r²``),
padded with the first one found. Every function has a slow, obviously correct twin in
`xpoint.ops.reference` that the tests compare against.

How they are fast:

* `farthest_point_sample` is vectorised over the batch; each of the ``npoint`` steps is a
  handful of small in-place kernels on preallocated buffers, kept single-threaded on the CPU.
* `ball_query` never sorts a distance row. For a block of centres it takes the in-radius mask,
  its running count along the row (``cumsum`` in int16, which PyTorch vectorises) and finds the
  position of the 1st, 2nd, ... ``nsample``-th in-radius point with one ``searchsorted``. Several
  radii can share one distance matrix (`multi_ball_query`). Memory is bounded by blocking over
  the centres.
* `knn` takes ``topk`` of blocked distance matrices, first ruling out most candidates with
  vectorised block minima (`_smallest_k`); `gather` is one ``embedding`` lookup on the
  flattened points.

Ball query, kNN and 3-NN distances use ``|a|² - 2 a·b + |b|²`` (one batched matrix product);
FPS uses exact coordinate differences, like the CUDA op. In float32 a ball-query distance
within about 1e-6 of ``r²`` can fall on either side of the radius; use float64 inputs where
that matters. (The CUDA op also skips points with ``|p|² <= 1e-3`` in FPS; this one does not.)
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = [
    "ball_query",
    "farthest_point_sample",
    "gather",
    "knn",
    "multi_ball_query",
    "square_distance",
    "three_nn",
    "three_nn_interpolate",
]

_BLOCK_ELEMENTS = 1 << 22
"""Default bound on the elements of one blocked distance matrix (16 MiB in float32)."""


def _check_points(name: str, x: Tensor, dims: int | None = 3) -> None:
    if x.dim() != 3 or (dims is not None and x.shape[-1] != dims):
        want = f"(B, N, {dims})" if dims is not None else "(B, N, C)"
        raise ValueError(f"{name}: expected shape {want}, got {tuple(x.shape)}")


def _check_same_batch(a_name: str, a: Tensor, b_name: str, b: Tensor) -> None:
    if a.shape[0] != b.shape[0]:
        raise ValueError(
            f"{a_name} {tuple(a.shape)} and {b_name} {tuple(b.shape)} have different batch sizes"
        )
    if a.device != b.device:
        raise ValueError(f"{a_name} is on {a.device} but {b_name} is on {b.device}")


def _block_rows(block_size: int | None, batch: int, cols: int, rows: int) -> int:
    """Rows per block so that a (batch, rows, cols) block stays near `_BLOCK_ELEMENTS`."""
    if block_size is not None:
        if block_size < 1:
            raise ValueError(f"block_size must be positive, got {block_size}")
        return block_size
    return max(1, min(rows, _BLOCK_ELEMENTS // max(1, batch * cols)))


def square_distance(a: Tensor, b: Tensor) -> Tensor:
    """Squared Euclidean distances between two point sets.

    Args:
        a: (B, N, C).
        b: (B, M, C).

    Returns:
        (B, N, M): ``|a_i - b_j|²`` as ``|a_i|² - 2 a_i·b_j + |b_j|²`` (may be slightly
        negative for coincident points).
    """
    if _reduced_precision(a):  # geometry stays fp32 under mixed precision (xpoint.precision)
        with torch.autocast(a.device.type, enabled=False):
            return square_distance(a.float(), b.float())
    d = torch.baddbmm((b * b).sum(-1).unsqueeze(1), a, b.transpose(1, 2), alpha=-2.0)
    return d.add_((a * a).sum(-1).unsqueeze(-1))


def _reduced_precision(x: Tensor) -> bool:
    """True when x is fp16/bf16 or autocast is on for its device: distances would lose digits
    (and fp16 underflows 1e-8), so the neighbour searches compute in fp32."""
    if x.dtype in (torch.float16, torch.bfloat16):
        return True
    kind = x.device.type
    return kind in ("cpu", "cuda") and torch.is_autocast_enabled(kind)


_GRAIN_SIZE = 32768
"""PyTorch's CPU kernels split an op over threads only above this many elements."""


@torch.no_grad()
def farthest_point_sample(xyz: Tensor, npoint: int) -> Tensor:
    """Iterative farthest point sampling, starting at index 0 (deterministic).

    Each step picks the point whose squared distance to the already chosen set is largest (the
    first such index on ties).

    On the CPU the batch is processed in chunks small enough that each of the ~5 kernels of a
    step stays single-threaded: a step is a few microseconds of work, and waking a second
    thread for it costs more, up to milliseconds per kernel when other processes hold the
    cores.

    Args:
        xyz: (B, N, 3) points (any number of coordinates works).
        npoint: S, how many to pick (1 <= S <= N).

    Returns:
        (B, S) int64 indices into N.
    """
    if xyz.dim() != 3:
        raise ValueError(f"xyz: expected shape (B, N, 3), got {tuple(xyz.shape)}")
    batch, n, dims = xyz.shape
    if not 1 <= npoint <= n:
        raise ValueError(f"npoint must be in [1, {n}] for {n} points, got {npoint}")
    xyz = xyz.detach()
    if xyz.device.type == "cpu":
        per_chunk = max(1, (_GRAIN_SIZE - 1) // (dims * n))
        if batch > per_chunk:
            return torch.cat(
                [_farthest_point_sample(chunk, npoint) for chunk in xyz.split(per_chunk)]
            )
    return _farthest_point_sample(xyz, npoint)


def _farthest_point_sample(xyz: Tensor, npoint: int) -> Tensor:
    batch, n, dims = xyz.shape
    device = xyz.device
    coords = xyz.transpose(1, 2).contiguous()  # (B, C, N): each step reads rows
    flat = xyz.reshape(batch * n, dims)
    offsets = torch.arange(batch, device=device) * n
    min_dist = torch.full((batch, n), float("inf"), dtype=xyz.dtype, device=device)
    diff = torch.empty_like(coords)
    dist = torch.empty_like(min_dist)
    farthest = torch.zeros(batch, dtype=torch.long, device=device)
    chosen = [farthest]
    for _ in range(npoint - 1):
        centre = flat.index_select(0, farthest + offsets if batch > 1 else farthest)  # (B, C)
        torch.sub(coords, centre.unsqueeze(-1), out=diff)
        diff.square_()
        torch.sum(diff, dim=1, out=dist)
        torch.minimum(min_dist, dist, out=min_dist)
        farthest = min_dist.argmax(dim=-1)
        chosen.append(farthest)
    return torch.stack(chosen, dim=1)


def _first_in_radius(mask: Tensor, nsample: int) -> Tensor:
    """Indices of the first `nsample` True entries of each row, padded with the first one.

    Args:
        mask: (R, N) bool.

    Returns:
        (R, nsample) int64; rows without any True entry are all 0.
    """
    rows, n = mask.shape
    count_dtype = torch.int16 if n < 2**15 else torch.int32
    rank = mask.cumsum(dim=-1, dtype=count_dtype)  # rank[i, j] = True entries in row i up to j
    targets = torch.arange(1, nsample + 1, dtype=count_dtype, device=mask.device)
    # The position of the t-th True entry is the first j with rank[j] >= t.
    idx = torch.searchsorted(rank, targets.expand(rows, nsample).contiguous())
    found = rank[:, -1:].to(torch.long)  # (R, 1)
    slots = torch.arange(nsample, device=mask.device)
    first = torch.where(found > 0, idx[:, :1], torch.zeros_like(idx[:, :1]))
    return torch.where(slots < found, idx, first)


def multi_ball_query(
    radii: Sequence[float],
    nsamples: Sequence[int],
    xyz: Tensor,
    new_xyz: Tensor,
    *,
    block_size: int | None = None,
) -> list[Tensor]:
    """`ball_query` for several (radius, nsample) pairs sharing one distance matrix.

    Args:
        radii: one radius per scale.
        nsamples: K per scale.
        xyz: (B, N, 3) points to search.
        new_xyz: (B, S, 3) ball centres.
        block_size: centres per block (default: keep a block near 4M distances).

    Returns:
        One (B, S, K) int64 tensor per scale.
    """
    _check_points("xyz", xyz)
    _check_points("new_xyz", new_xyz)
    _check_same_batch("xyz", xyz, "new_xyz", new_xyz)
    if len(radii) != len(nsamples) or not radii:
        raise ValueError(
            f"need one nsample per radius, got radii {list(radii)} and nsamples {list(nsamples)}"
        )
    if any(k < 1 for k in nsamples):
        raise ValueError(f"nsample must be positive, got {list(nsamples)}")
    batch, n, _ = xyz.shape
    s = new_xyz.shape[1]
    xyz, new_xyz = xyz.detach(), new_xyz.detach()
    step = _block_rows(block_size, batch, n, s)
    outs: list[list[Tensor]] = [[] for _ in radii]
    for start in range(0, s, step):
        d2 = square_distance(new_xyz[:, start : start + step], xyz)  # (B, s', N)
        rows = d2.shape[0] * d2.shape[1]
        for scale, (radius, k) in enumerate(zip(radii, nsamples)):
            mask = (d2 < float(radius) ** 2).view(rows, n)
            outs[scale].append(_first_in_radius(mask, k).view(batch, -1, k))
    return [torch.cat(parts, dim=1) if len(parts) > 1 else parts[0] for parts in outs]


def ball_query(
    radius: float, nsample: int, xyz: Tensor, new_xyz: Tensor, *, block_size: int | None = None
) -> Tensor:
    """The first `nsample` points within `radius` of each centre, in index order.

    Strictly ``d² < radius²``; a ball with fewer points is padded with the first one found; a
    ball with none (only possible when the centre is not one of `xyz`) is all index 0, as the
    benchmark's CUDA op leaves it.

    Args:
        radius: ball radius.
        nsample: K.
        xyz: (B, N, 3) points to search.
        new_xyz: (B, S, 3) ball centres.
        block_size: centres per block (default: keep a block near 4M distances).

    Returns:
        (B, S, K) int64 indices into N.
    """
    return multi_ball_query([radius], [nsample], xyz, new_xyz, block_size=block_size)[0]


@torch.no_grad()
def knn(x: Tensor, k: int, query: Tensor | None = None, *, block_size: int | None = None) -> Tensor:
    """The `k` nearest points of `x` to each query point, nearest first.

    With ``query=None`` the queries are `x` itself, so each point's own index is among its
    neighbours (first, unless it has duplicates).

    Args:
        x: (B, N, C) points (or features).
        k: K <= N.
        query: (B, M, C), default `x`.
        block_size: query rows per block (default: keep a block near 4M distances).

    Returns:
        (B, M, K) int64 indices into N.
    """
    _check_points("x", x, dims=None)
    query = x if query is None else query
    _check_points("query", query, dims=x.shape[-1])
    _check_same_batch("x", x, "query", query)
    batch, n, _ = x.shape
    if not 1 <= k <= n:
        raise ValueError(f"k must be in [1, {n}] for {n} points, got {k}")
    m = query.shape[1]
    x, query = x.detach(), query.detach()
    if _reduced_precision(x):  # rank neighbours in fp32 under mixed precision
        with torch.autocast(x.device.type, enabled=False):
            return knn(x.float(), k, query.float(), block_size=block_size)
    step = _block_rows(block_size, batch, n, m)
    # One GEMM per block on augmented coordinates: [x, |x|²/2] . [-q, 1] = (|x - q|² - |q|²) / 2,
    # which ranks the points like the distance (|q|² is constant per query).
    keys = torch.cat([x, (x * x).sum(-1, keepdim=True) * 0.5], dim=-1).transpose(1, 2)
    queries = torch.cat([-query, torch.ones_like(query[..., :1])], dim=-1)
    parts = []
    for start in range(0, m, step):
        d = torch.bmm(queries[:, start : start + step], keys)
        parts.append(_smallest_k(d.view(-1, n), k).view(batch, -1, k))
    return torch.cat(parts, dim=1) if len(parts) > 1 else parts[0]


_KNN_STRIDE_BLOCK = 8
"""Elements per strided block in `_smallest_k`."""


def _smallest_k(d: Tensor, k: int) -> Tensor:
    """Column indices of the `k` smallest entries of each row, smallest first.

    Same result as ``d.topk(k, largest=False).indices`` up to the order of equal values, but
    faster for k >= 16: ``topk`` on a CPU costs ~4 ns per element for k <= 32 and ~9 ns
    beyond, so most entries are ruled out first with vectorised minima. Split each row into
    ``nb = n / 8`` strided blocks (block b holds columns b, b + nb, b + 2 nb, ...). The k
    smallest entries lie in the k blocks with the smallest minima (each of them is at most the
    k-th smallest block minimum, and so is the minimum of its block), so ``topk`` runs on the
    n / 8 block minima and then on the 8 k candidates.

    Args:
        d: (R, n).
        k: K <= n.

    Returns:
        (R, K) int64.
    """
    rows, n = d.shape
    block = _KNN_STRIDE_BLOCK
    if k < 16 or n % block or n // block < 4 * k:
        return d.topk(k, dim=-1, largest=False, sorted=True).indices
    nb = n // block
    strided = d.view(rows, block, nb)  # strided[r, t, b] = d[r, t * nb + b]
    minima = strided.amin(dim=1)  # (R, nb): elementwise minima of `block` contiguous rows
    blocks = minima.topk(k, dim=-1, largest=False, sorted=False).indices  # (R, K)
    cand = strided.gather(2, blocks.unsqueeze(1).expand(rows, block, k)).view(rows, block * k)
    pos = cand.topk(k, dim=-1, largest=False, sorted=True).indices  # t * K + j
    return torch.div(pos, k, rounding_mode="floor") * nb + blocks.gather(1, pos % k)


def gather(points: Tensor, idx: Tensor) -> Tensor:
    """Rows of `points` picked per batch element by `idx` (differentiable in `points`).

    Args:
        points: (B, N, C); a view with a unit stride in C (e.g. a column slice) is not copied.
        idx: (B, ...) integer indices into N.

    Returns:
        (B, ..., C) with ``out[b, ...] = points[b, idx[b, ...]]``.
    """
    if points.dim() != 3:
        raise ValueError(f"points: expected shape (B, N, C), got {tuple(points.shape)}")
    if idx.dim() < 1 or idx.shape[0] != points.shape[0]:
        raise ValueError(
            f"idx {tuple(idx.shape)} must start with the batch size of points {tuple(points.shape)}"
        )
    batch, n, c = points.shape
    if batch == 1:
        flat_idx = idx.reshape(-1)
    else:
        offsets = torch.arange(batch, device=idx.device, dtype=idx.dtype) * n
        flat_idx = (idx.reshape(batch, -1) + offsets.unsqueeze(1)).reshape(-1)
    # embedding == index_select + view inside one op, so the result is not an autograd view
    # and callers may modify it in place without a CopySlices copy in the backward.
    return F.embedding(flat_idx.view(idx.shape), points.reshape(batch * n, c))


@torch.no_grad()
def three_nn(
    xyz: Tensor, known_xyz: Tensor, *, block_size: int | None = None
) -> tuple[Tensor, Tensor]:
    """The 3 nearest known points of each point (fewer when there are fewer known points).

    Args:
        xyz: (B, N, 3) query points.
        known_xyz: (B, S, 3).

    Returns:
        ``(d2, idx)``: (B, N, k) squared distances (clamped at 0) and int64 indices into S,
        nearest first, ``k = min(3, S)``.
    """
    _check_points("xyz", xyz)
    _check_points("known_xyz", known_xyz)
    _check_same_batch("xyz", xyz, "known_xyz", known_xyz)
    batch, n, _ = xyz.shape
    s = known_xyz.shape[1]
    k = min(3, s)
    step = _block_rows(block_size, batch, s, n)
    d_parts, i_parts = [], []
    for start in range(0, n, step):
        d = square_distance(xyz[:, start : start + step].detach(), known_xyz.detach())
        top = d.topk(k, dim=-1, largest=False, sorted=True)
        d_parts.append(top.values.clamp_min_(0.0))
        i_parts.append(top.indices)
    if len(d_parts) == 1:
        return d_parts[0], i_parts[0]
    return torch.cat(d_parts, dim=1), torch.cat(i_parts, dim=1)


def three_nn_interpolate(
    xyz: Tensor, known_xyz: Tensor, known_feats: Tensor, *, block_size: int | None = None
) -> Tensor:
    """Inverse squared-distance interpolation from the 3 nearest known points.

    Weights ``1 / (d² + 1e-8)`` normalised to sum to 1 (PointNet++'s feature propagation);
    with a single known point its features are repeated.

    Args:
        xyz: (B, N, 3) points to interpolate at.
        known_xyz: (B, S, 3).
        known_feats: (B, S, C) (differentiable).

    Returns:
        (B, N, C).
    """
    _check_points("known_feats", known_feats, dims=None)
    if known_feats.shape[:2] != known_xyz.shape[:2]:
        raise ValueError(
            f"known_feats {tuple(known_feats.shape)} does not match "
            f"known_xyz {tuple(known_xyz.shape)}"
        )
    batch, n = xyz.shape[:2]
    if known_xyz.shape[1] == 1:
        _check_points("xyz", xyz)
        return known_feats.expand(batch, n, known_feats.shape[-1])
    d2, idx = three_nn(xyz, known_xyz, block_size=block_size)
    weight = (d2 + 1e-8).reciprocal_()
    weight = (weight / weight.sum(-1, keepdim=True)).to(known_feats.dtype)
    return _weighted_rows(known_feats, idx, weight)


def _weighted_rows(feats: Tensor, idx: Tensor, weight: Tensor) -> Tensor:
    """``sum_k weight[..., k] * feats[b, idx[..., k]]``: feats (B, S, C), idx/weight (B, N, k)."""
    rows = gather(feats, idx)  # (B, N, k, C)
    out = rows[:, :, 0] * weight[:, :, 0:1]
    for j in range(1, idx.shape[-1]):
        out = out.addcmul_(rows[:, :, j], weight[:, :, j : j + 1])
    return out
