"""RunningTopK.merge: top-k's of disjoint shards combine into exactly the one-pass top-k."""

from __future__ import annotations

import math

import pytest
import torch

from xpoint.models.topk import RunningTopK

S, N, P, D, K = 13, 7, 4, 3, 5


def _data(seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Scores rounded to a few levels (many ties between shapes and inside shapes), some
    prototypes with no or few candidate shapes (empty slots), maps and vectors."""
    g = torch.Generator().manual_seed(seed)
    scores = (torch.rand(S, N, P, generator=g) * 4).floor().double()
    scores[torch.rand(S, N, P, generator=g) < 0.3] = -math.inf
    scores[:, :, 0] = -math.inf  # prototype 0: no candidates anywhere
    scores[2:, :, 1] = -math.inf  # prototype 1: two candidate shapes (< K)
    maps = torch.rand(S, N, P, generator=g)
    vectors = torch.rand(S, N, D, generator=g, dtype=torch.float64)
    return scores, maps, vectors


def _stream(shapes: list[int], data: tuple, batch: int) -> RunningTopK:
    scores, maps, vectors = data
    top = RunningTopK(P, K, map_points=N, vector_dim=D, extras=("act",))
    for i in range(0, len(shapes), batch):
        idx = torch.tensor(shapes[i : i + batch], dtype=torch.long)
        top.update(
            scores[idx], idx, maps=maps[idx], vectors=vectors[idx], extras={"act": maps[idx] * 2}
        )
    return top


def _fields(top: RunningTopK) -> dict[str, torch.Tensor]:
    return {
        "value": top.value,
        "shape": top.shape,
        "point": top.point,
        "maps": top.kept_maps(),
        "vectors": top.kept_vectors(),
        "act": top.extras["act"],
    }


@pytest.mark.parametrize("world", [2, 3, 5])
@pytest.mark.parametrize("seed", [0, 1])
def test_merged_shards_equal_one_pass_bit_for_bit(world: int, seed: int) -> None:
    data = _data(seed)
    single = _fields(_stream(list(range(S)), data, batch=4))
    parts = [_stream(list(range(r, S, world)), data, batch=2) for r in range(world)]
    parts[1].merge([parts[0], *parts[2:]])  # the order of the parts does not matter
    merged = _fields(parts[1])
    for key, value in single.items():
        assert torch.equal(torch.nan_to_num(value), torch.nan_to_num(merged[key])), key
    assert bool((single["shape"][0] == -1).all())  # no candidates: every slot empty
    assert int((single["shape"][1] >= 0).sum()) == 2  # two shapes, then empty slots


def test_merge_refuses_different_fields() -> None:
    a = RunningTopK(P, K, map_points=N)
    with pytest.raises(ValueError, match="different"):
        a.merge([RunningTopK(P, K)])
    with pytest.raises(ValueError, match="different"):
        a.merge([RunningTopK(P, K + 1, map_points=N)])


def test_all_gather_merge_is_a_no_op_in_one_process() -> None:
    data = _data(0)
    top = _stream(list(range(S)), data, batch=3)
    before = {k: v.clone() for k, v in _fields(top).items()}
    top.all_gather_merge()
    for key, value in _fields(top).items():
        assert torch.equal(torch.nan_to_num(value), torch.nan_to_num(before[key])), key


def _reference_update(top: RunningTopK, scores, index, maps, vectors, extras) -> None:
    """`RunningTopK.update` as it was: everything in float64, the maps through one cat."""
    scores = scores.double()
    scores = scores.masked_fill(torch.isnan(scores), -math.inf)
    b, _, p = scores.shape
    best, arg = scores.max(dim=1)
    valid = best > -math.inf
    cand_shape = torch.where(valid.T, index.view(1, b).expand(p, b), torch.full_like(arg.T, -1))
    cand_point = torch.where(valid.T, arg.T, torch.full_like(arg.T, -1))
    all_value = torch.cat([top.value, best.T], dim=1)
    order = torch.sort(all_value, dim=1, descending=True, stable=True).indices[:, : top.k]
    top.value = all_value.gather(1, order)
    top.shape = torch.cat([top.shape, cand_shape], 1).gather(1, order)
    top.point = torch.cat([top.point, cand_point], 1).gather(1, order)
    safe = arg.clamp(min=0)
    all_maps = torch.cat([top.maps, maps.permute(2, 0, 1).to(top.maps.dtype)], dim=1)
    top.maps = all_maps.gather(1, order.unsqueeze(-1).expand(-1, -1, all_maps.shape[-1]))
    picked = vectors.gather(1, safe.unsqueeze(-1).expand(-1, -1, vectors.shape[-1]))
    all_vec = torch.cat([top.vectors, picked.permute(1, 0, 2).to(top.vectors.dtype)], dim=1)
    top.vectors = all_vec.gather(1, order.unsqueeze(-1).expand(-1, -1, all_vec.shape[-1]))
    for name in top.extras:
        got = extras[name].gather(1, safe.unsqueeze(1)).squeeze(1)
        top.extras[name] = torch.cat([top.extras[name], got.T.double()], 1).gather(1, order)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.float16])
def test_update_equals_the_float64_reference(dtype: torch.dtype) -> None:
    """Reducing in the scores' dtype (NaN, -inf and ties included) and picking the maps without
    the cat keep exactly what the float64 code kept."""
    scores, maps, vectors = _data(3)
    scores = (scores + torch.rand(scores.shape, dtype=torch.float64) * 1e-3 * (scores > 1)).to(
        dtype
    )
    scores[0, 3, 2] = math.nan
    new = RunningTopK(P, K, map_points=N, vector_dim=D, extras=("act",))
    ref = RunningTopK(P, K, map_points=N, vector_dim=D, extras=("act",))
    for start in range(0, S, 4):
        rows = slice(start, start + 4)
        index = torch.arange(S)[rows]
        extras = {"act": maps[rows] * 2}
        new.update(scores[rows], index, maps=maps[rows], vectors=vectors[rows], extras=extras)
        _reference_update(ref, scores[rows], index, maps[rows], vectors[rows], extras)
    for name in ("value", "shape", "point", "maps", "vectors"):
        assert torch.equal(getattr(new, name), getattr(ref, name)), name
    assert torch.equal(new.extras["act"].nan_to_num(-7), ref.extras["act"].nan_to_num(-7))
