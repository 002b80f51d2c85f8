"""Space-filling-curve codes against per-point loop references and the curves' properties."""

from __future__ import annotations

import pytest
import torch

from xpoint.ops.reference import hilbert_encode_ref, z_order_encode_ref
from xpoint.ops.serialization import ORDERS, hilbert_encode, serialize, z_order_encode


def _all_cells(depth: int) -> torch.Tensor:
    axis = torch.arange(1 << depth)
    return torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)


@pytest.mark.parametrize("depth", [1, 3, 7])
def test_codes_match_the_loop_references(depth: int) -> None:
    g = torch.Generator().manual_seed(depth)
    grid = torch.randint(0, 1 << depth, (300, 3), generator=g)
    assert torch.equal(z_order_encode(grid, depth), z_order_encode_ref(grid, depth))
    assert torch.equal(hilbert_encode(grid, depth), hilbert_encode_ref(grid, depth))


def test_z_order_known_values() -> None:
    grid = torch.tensor([[0, 0, 0], [0, 0, 1], [0, 1, 0], [1, 0, 0], [1, 1, 1], [2, 0, 0]])
    assert z_order_encode(grid, 2).tolist() == [0, 1, 2, 4, 7, 32]


@pytest.mark.parametrize("depth", [1, 2, 3])
def test_hilbert_is_a_unit_step_bijection_with_contiguous_subcubes(depth: int) -> None:
    cells = _all_cells(depth)
    code = hilbert_encode(cells, depth)
    assert sorted(code.tolist()) == list(range(len(cells)))  # a bijection onto 0..8^d - 1
    path = cells[torch.argsort(code)]
    steps = (path[1:] - path[:-1]).abs().sum(1)
    assert bool((steps == 1).all())  # consecutive codes are face neighbours
    assert path[0].tolist() == [0, 0, 0]
    for level in range(1, depth + 1):  # every aligned 2^l cube is one contiguous code range
        parent = code >> (3 * level)
        cube = cells >> level
        for value in parent.unique().tolist():
            assert len(cube[parent == value].unique(dim=0)) == 1


def test_z_order_subcubes_are_contiguous_but_steps_jump() -> None:
    cells = _all_cells(2)
    code = z_order_encode(cells, 2)
    parent = code >> 3
    for value in parent.unique().tolist():
        assert len((cells >> 1)[parent == value].unique(dim=0)) == 1
    path = cells[torch.argsort(code)]
    assert int((path[1:] - path[:-1]).abs().sum(1).max()) > 1


def test_serialize_keeps_shapes_contiguous_and_transposes() -> None:
    grid = torch.tensor([[3, 1, 0], [0, 0, 0], [1, 3, 2]])
    batch = torch.tensor([1, 0, 0])
    for order in ORDERS:
        code = serialize(grid, batch, order, 2)
        assert batch[torch.argsort(code)].tolist() == [0, 0, 1]
    swapped = grid[:, [1, 0, 2]]
    assert torch.equal(serialize(grid, batch, "z-trans", 2), serialize(swapped, batch, "z", 2))
    assert torch.equal(
        serialize(grid, batch, "hilbert-trans", 2), serialize(swapped, batch, "hilbert", 2)
    )
    with pytest.raises(ValueError, match="order"):
        serialize(grid, batch, "peano", 2)
    with pytest.raises(ValueError, match=r"\[0, 2\*\*2\)"):
        z_order_encode(torch.tensor([[4, 0, 0]]), 2)
