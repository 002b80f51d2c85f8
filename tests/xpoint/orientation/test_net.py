"""The up scorer's EdgeConv layer against a slow oracle: the neighbours, the factorised maximum
over edges and its gradient, and the network's invariances."""

from __future__ import annotations

import torch

from xpoint.orientation.net import UpScorer, neighbour_indices, neighbour_max


def _oracle_neighbours(points: torch.Tensor, k: int) -> list[list[set[int]]]:
    out = []
    for shape in points:
        rows = []
        for i, p in enumerate(shape):
            d = [(float((p - q).norm()), j) for j, q in enumerate(shape) if j != i]
            rows.append({j for _, j in sorted(d)[:k]})
        out.append(rows)
    return out


def test_neighbours_are_the_k_nearest_other_points() -> None:
    torch.manual_seed(0)
    pts = torch.randn(2, 30, 3, dtype=torch.float64)
    idx = neighbour_indices(pts, 5)
    want = _oracle_neighbours(pts, 5)
    assert idx.shape == (2, 30, 5)
    assert all(set(idx[b, i].tolist()) == want[b][i] for b in range(2) for i in range(30))


def test_neighbour_max_and_its_gradient_match_the_explicit_edges() -> None:
    torch.manual_seed(1)
    values = torch.randn(2, 6, 40, 8, dtype=torch.float64, requires_grad=True)
    idx = neighbour_indices(torch.randn(2, 40, 3, dtype=torch.float64), 7)
    explicit = torch.stack(
        [torch.stack([values[b, v][idx[b]].amax(dim=1) for v in range(6)]) for b in range(2)]
    )  # (2, 6, 40, 8): per point, the max over its gathered neighbours
    fast = neighbour_max(values, idx)
    assert torch.equal(fast, explicit)
    g = torch.randn_like(explicit)
    (want,) = torch.autograd.grad((explicit * g).sum(), values)
    (got,) = torch.autograd.grad((fast * g).sum(), values)
    assert torch.allclose(got, want)  # random values: no ties


def test_edge_layer_equals_the_unfactorised_edge_mlp() -> None:
    torch.manual_seed(2)
    net = UpScorer((8, 16), 8, edge_k=5, edge_width=6).double().eval()
    views = torch.randn(1, 6, 25, 3, dtype=torch.float64)
    x = torch.cat([views, views[..., [0, 2]].norm(dim=-1, keepdim=True)], dim=-1)
    idx = neighbour_indices(views[:, 0], 5)
    a, w = net.edge_centre, net.edge_offset
    edges = []  # ReLU(A (p_i, r_i) + W (p_j - p_i)), max over the edges, point by point
    for v in range(6):
        rows = [
            torch.relu(a(x[0, v, i]) + w(views[0, v, idx[0, i]] - views[0, v, i])).amax(0)
            for i in range(25)
        ]
        edges.append(torch.stack(rows))
    local = torch.stack(edges).unsqueeze(0)
    wp = w(views)
    fast = torch.relu(a(x) + neighbour_max(wp, idx) - wp)
    assert torch.allclose(fast, local, atol=1e-12)


def test_edge_scorer_is_batch_independent_and_ignores_point_order() -> None:
    torch.manual_seed(3)
    net = UpScorer((8, 16), 8, edge_k=6, edge_width=4).eval()
    x = torch.randn(3, 6, 50, 3)
    out = net(x)
    assert out.shape == (3, 6)
    assert torch.allclose(net(x[1:2]), out[1:2], atol=1e-6)
    perm = torch.randperm(50)
    assert torch.allclose(net(x[:, :, perm]), out, atol=1e-5)


def test_neighbour_max_without_autograd_is_the_same() -> None:
    torch.manual_seed(4)
    values = torch.randn(2, 6, 30, 5, requires_grad=True)
    idx = neighbour_indices(torch.randn(2, 30, 3), 4)
    with torch.no_grad():
        fast = neighbour_max(values, idx)
    assert torch.equal(fast, neighbour_max(values, idx).detach())
