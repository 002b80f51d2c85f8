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
