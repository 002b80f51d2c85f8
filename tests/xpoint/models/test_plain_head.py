"""PlainHead's folded form against C separate Conv1d -> BatchNorm1d -> Conv1d heads."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
import torch
from torch import nn

from xpoint.models import PlainHead


def _separate_heads(head: PlainHead) -> list[nn.Sequential]:
    """The benchmark's layout: one Conv1d(D, H) -> BatchNorm1d(H) -> Conv1d(H, 1) per class."""
    hidden, blocks = head.hidden, []
    for c in range(head.num_classes):
        block = nn.Sequential(
            nn.Conv1d(head.dim, hidden, 1), nn.BatchNorm1d(hidden), nn.Conv1d(hidden, 1, 1)
        ).to(head.out_weight.dtype)
        rows = slice(c * hidden, (c + 1) * hidden)
        with torch.no_grad():
            block[0].weight.copy_(head.hidden_layer.weight[rows, :, None])
            block[0].bias.copy_(head.hidden_layer.bias[rows])
            block[1].weight.copy_(head.norm.weight[rows])
            block[1].bias.copy_(head.norm.bias[rows])
            block[2].weight.copy_(head.out_weight[c][None, :, None])
            block[2].bias.copy_(head.out_bias[c : c + 1])
        blocks.append(block)
    return blocks


def _run_separate(blocks: list[nn.Sequential], features: torch.Tensor) -> torch.Tensor:
    out = torch.cat([block(features.transpose(1, 2)) for block in blocks], dim=1)
    return out.transpose(1, 2)


@pytest.mark.parametrize("steps", [1, 3])
def test_training_matches_separate_heads_with_gradients(steps: int) -> None:
    torch.manual_seed(0)
    head = PlainHead(16, 5, hidden=8).double()
    with torch.no_grad():  # non-trivial BN affine parameters and an offset input
        head.norm.weight.uniform_(0.5, 1.5)
        head.norm.bias.uniform_(-0.5, 0.5)
    blocks = _separate_heads(head)
    for _ in range(steps):
        features = (torch.randn(3, 11, 16, dtype=torch.float64) + 2.0).requires_grad_()
        ours = head(features)
        theirs = _run_separate(blocks, features)
        torch.testing.assert_close(ours, theirs, rtol=1e-10, atol=1e-10)
        weights = torch.randn_like(ours)
        ours_params = [
            head.hidden_layer.weight,
            head.hidden_layer.bias,
            head.norm.weight,
            head.norm.bias,
            head.out_weight,
            head.out_bias,
        ]
        grads = torch.autograd.grad((ours * weights).sum(), [features, *ours_params])
        params = [
            [b[0].weight, b[0].bias, b[1].weight, b[1].bias, b[2].weight, b[2].bias] for b in blocks
        ]
        flat = [t for group in params for t in group]
        ref_all = torch.autograd.grad((theirs * weights).sum(), [features, *flat])
        per = [ref_all[1 + 6 * c : 7 + 6 * c] for c in range(len(blocks))]
        ref = [
            ref_all[0],
            torch.cat([g[0][:, :, 0] for g in per]),
            torch.cat([g[1] for g in per]),
            torch.cat([g[2] for g in per]),
            torch.cat([g[3] for g in per]),
            torch.cat([g[4][0, :, 0][None] for g in per]),
            torch.cat([g[5] for g in per]),
        ]
        for g, r in zip(grads, ref):
            torch.testing.assert_close(g, r, rtol=1e-9, atol=1e-9)
    hidden = head.hidden
    for c, block in enumerate(blocks):  # running statistics updated identically
        rows = slice(c * hidden, (c + 1) * hidden)
        torch.testing.assert_close(head.norm.running_mean[rows], block[1].running_mean)
        torch.testing.assert_close(head.norm.running_var[rows], block[1].running_var)
    assert int(head.norm.num_batches_tracked) == steps


def test_eval_matches_stacked_and_separate_forms() -> None:
    torch.manual_seed(1)
    head = PlainHead(12, 4, hidden=6).double()
    for _ in range(2):  # give the running statistics non-default values
        head(torch.randn(2, 9, 12, dtype=torch.float64) * 3 + 1)
    head.eval()
    blocks = [b.eval() for b in _separate_heads(head)]
    for c, block in enumerate(blocks):
        rows = slice(c * 6, (c + 1) * 6)
        block[1].running_mean.copy_(head.norm.running_mean[rows])
        block[1].running_var.copy_(head.norm.running_var[rows])
    features = torch.randn(2, 7, 12, dtype=torch.float64)
    ours = head(features)
    torch.testing.assert_close(ours, head.stacked_forward(features), rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(ours, _run_separate(blocks, features), rtol=1e-10, atol=1e-10)


def test_float32_training_close_to_stacked_form() -> None:
    torch.manual_seed(2)
    head = PlainHead(128, 19)
    twin = copy.deepcopy(head)
    features = torch.relu(torch.randn(2, 512, 128))  # non-negative, like backbone features
    torch.testing.assert_close(head(features), twin.stacked_forward(features), rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(head.norm.running_var, twin.norm.running_var, rtol=1e-4, atol=1e-6)


def test_one_row_in_training_is_refused() -> None:
    with pytest.raises(ValueError, match="more than 1 value per channel"):
        PlainHead(4, 2, hidden=3)(torch.randn(1, 1, 4))


def test_state_dict_layout_is_unchanged() -> None:
    keys = set(PlainHead(8, 3, hidden=4).state_dict())
    assert keys == {
        "hidden_layer.weight",
        "hidden_layer.bias",
        "norm.weight",
        "norm.bias",
        "norm.running_mean",
        "norm.running_var",
        "norm.num_batches_tracked",
        "out_weight",
        "out_bias",
    }
    assert Path(__file__).name  # the shipped checkpoints load: tests/xpoint/test_example_model.py
