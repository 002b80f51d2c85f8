"""Damaged checkpoints (issue 11, F12): every top-level entry deleted or replaced by a value of
the wrong type, config sections removed, weights of the wrong kind. `xpoint info` and
`xpoint explain` either work or fail with one line naming the file (never the catch-all)."""

from __future__ import annotations

import copy
from pathlib import Path

import hostile_corpus as hc
import pytest

from xpoint.cli import main

_REPLACEMENTS = {"none": None, "str": "x", "dict": {}, "list": [], "int": 5}


def _variants(base: dict) -> dict[str, dict]:
    out = {}
    for key in base:
        c = copy.deepcopy(base)
        del c[key]
        out[f"{key}-deleted"] = c
        for label, value in _REPLACEMENTS.items():
            c = copy.deepcopy(base)
            c[key] = copy.deepcopy(value)
            out[f"{key}-{label}"] = c
    for section in ("model", "data", "train"):
        for label, value in (("deleted", None), ("str", "x")):
            c = copy.deepcopy(base)
            if value is None:
                del c["config"][section]
            else:
                c["config"][section] = value
            out[f"config.{section}-{label}"] = c
    name = next(iter(base["state_dict"]))
    for label, value in (("str", "x"), ("wrong-shape", "zeros")):
        c = copy.deepcopy(base)
        c["state_dict"][name] = value if value != "zeros" else c["state_dict"][name].new_zeros(3)
        out[f"state_dict-entry-{label}"] = c
    for label, change in (
        ("class_names-ints", lambda c: c.update(class_names=[1, 2])),
        ("backbone-unknown", lambda c: c["config"]["model"].update(backbone="nope")),
        ("task-mismatch", lambda c: c["config"]["model"].update(task="multilabel")),
    ):
        c = copy.deepcopy(base)
        change(c)
        out[label] = c
    return out


@pytest.mark.slow
def test_damaged_checkpoints_fail_in_one_line_naming_the_file(tmp_path, capsys) -> None:
    import torch

    from xpoint.testing import make_tiny_checkpoint

    base = torch.load(make_tiny_checkpoint(tmp_path / "tiny.pt"), weights_only=True)
    shape = hc.write_valid_h5(tmp_path / "ok.h5")
    failures = []
    for name, ckpt in _variants(base).items():
        path = tmp_path / f"{name}.pt"
        torch.save(ckpt, path)
        for argv in (["info", str(path)], ["explain", str(path), f"{shape}#0", "--json", "-q"]):
            code = main(argv)
            lines = capsys.readouterr().err.strip().splitlines()
            if code == 0:
                continue
            ok = (
                code in (1, 2)
                and len(lines) == 1
                and str(path) in lines[0]
                and "unexpectedly" not in lines[0]
            )
            if not ok:
                failures.append(f"{name} {argv[0]}: rc {code}: {lines[-1:] or 'no message'}")
    assert not failures, "\n".join(failures)
    assert Path(tmp_path / "tiny.pt").exists()
