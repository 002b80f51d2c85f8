"""The probe's corpus walked through the command line (issue 11, item 7).

Each case runs `python -m xpoint ...` in a child process (with a timeout) inside a sandbox folder
and asserts: the documented exit code, no crash signal, exactly one line on stderr that starts
with `xpoint: error:` and names the hostile file, nothing from outside the file in any output,
and no file created or changed anywhere in the sandbox (every case fails before writing).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import hostile_corpus as hc
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
TIMEOUT = 90


@pytest.fixture(scope="module")
def sandbox(tmp_path_factory) -> Path:
    import torch

    from xpoint.testing import make_tiny_checkpoint

    root = tmp_path_factory.mktemp("sandbox")
    hc.write_pickles(root / "pkl")
    hc.write_h5_attacks(root / "h5")
    model = make_tiny_checkpoint(root / "tiny.pt")
    ckpt = torch.load(model, weights_only=True)
    for tensor in ckpt["state_dict"].values():
        if tensor.is_floating_point():
            tensor.fill_(float("nan"))
    torch.save(ckpt, root / "nan_weights.pt")
    ckpt = torch.load(model, weights_only=True)
    ckpt["config"]["model"]["feature_dim"] = 10**7
    torch.save(ckpt, root / "absurd_config.pt")
    ckpt = torch.load(model, weights_only=True)
    ckpt["config"]["model"]["feature_dim"] = "x" * 100_000
    torch.save(ckpt, root / "huge_string_config.pt")
    hc.write_deep_checkpoint(root / "deep_tuple.pt", model)
    hc.write_yaml_bomb(root / "bomb.yaml")
    hc.write_yaml_deep(root / "deep.yaml")
    hc.write_yaml_huge_value(root / "huge_value.yaml")
    hc.make_fifo(root / "fifo.xyz")
    (root / "zero.xyz").symlink_to("/dev/zero")
    points = np.ones((64, 3))
    points[5] = 1e300
    hc.write_points(root / "huge_coords.xyz", points)
    hc.write_points(root / "all_nan.xyz", np.full((64, 3), np.nan))
    hc.write_valid_h5(root / "ok.h5")
    hc.write_truncated_ply(root / "truncated.ply")
    hc.write_malformed_ascii_ply(root / "malformed.ply")
    return root


def _tree(root: Path) -> dict[str, tuple[int, int]]:
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames + filenames:
            path = Path(dirpath) / name
            info = path.lstat()
            out[str(path.relative_to(root))] = (info.st_mtime_ns, info.st_size)
    return out


PICKLES = sorted(hc.pickle_payloads())
H5 = [
    "external_link_abs",
    "external_link_rel",
    "soft_link_out",
    "virtual_dataset",
    "external_raw",
    "huge_declaration",
    "unstored_shapes",
    "huge_chunks",
    "nan_labels",
    "labels_out_of_range",
]
H5_DATA = ["nan_coords", "huge_coords"]  # coordinates: read by the commands that load shapes

CASES: list[tuple[str, list[str], int, str]] = (
    [(f"convert-{n}", ["data", "convert", f"pkl/full_shape_{n}.pkl", "out.h5"], 1,
      f"full_shape_{n}.pkl") for n in PICKLES]
    + [(f"info-{n}", ["data", "info", f"h5/{n}.h5"], 1, f"{n}.h5") for n in H5]
    + [(f"explain-{n}", ["explain", "tiny.pt", f"h5/{n}.h5#1", "--out", "ex"], 1, f"{n}.h5")
       for n in ("external_link_abs", "virtual_dataset", "nan_labels")]
    + [(f"evaluate-{n}", ["evaluate", "tiny.pt", "--data", f"h5/{n}.h5"], 1, f"{n}.h5")
       for n in ("soft_link_out", "huge_declaration", "nan_coords")]
    + [(f"train-{n}", ["train", "--data", f"h5/{n}.h5", "--out", "run", "--epochs", "1"], 1,
        f"{n}.h5") for n in ("external_link_rel", "huge_coords")]
    + [(f"project-{n}", ["project", "tiny.pt", "--data", f"h5/{n}.h5", "--out", "p.pt"], 1,
        f"{n}.h5") for n in ("external_raw",)]
    + [(f"audit-{n}", ["audit", "tiny.pt", "--data", f"h5/{n}.h5", "--out", "au"], 1, f"{n}.h5")
       for n in ("virtual_dataset",)]
    + [
        ("explain-truncated-ply", ["explain", "tiny.pt", "truncated.ply", "--out", "ex"], 1,
         "truncated.ply"),
        ("explain-malformed-ply", ["explain", "tiny.pt", "malformed.ply", "--out", "ex"], 1,
         "malformed.ply"),
        ("explain-fifo", ["explain", "tiny.pt", "fifo.xyz", "--out", "ex"], 1, "fifo.xyz"),
        ("explain-dev-zero", ["explain", "tiny.pt", "zero.xyz", "--out", "ex"], 1, "zero.xyz"),
        ("explain-huge-coords", ["explain", "tiny.pt", "huge_coords.xyz", "--out", "ex"], 1,
         "huge_coords.xyz"),
        ("explain-all-nan", ["explain", "tiny.pt", "all_nan.xyz", "--out", "ex"], 1,
         "all_nan.xyz"),
        ("explain-nan-weights", ["explain", "nan_weights.pt", "ok.h5#0", "--out", "ex"], 1,
         "nan_weights.pt"),
        ("explain-absurd-config", ["explain", "absurd_config.pt", "ok.h5#0", "--out", "ex"], 1,
         "absurd_config.pt"),
        ("info-deep-tuple-checkpoint", ["info", "deep_tuple.pt"], 1, "deep_tuple.pt"),
        ("explain-deep-tuple-checkpoint", ["explain", "deep_tuple.pt", "ok.h5#0", "--out", "ex"],
         1, "deep_tuple.pt"),
        ("info-huge-string-config", ["info", "huge_string_config.pt"], 1,
         "huge_string_config.pt"),
        ("explain-out-dot", ["explain", "tiny.pt", "ok.h5#0", "--out", ".", "--overwrite"], 2,
         "."),
        ("train-yaml-bomb", ["train", "--config", "bomb.yaml", "--data", "ok.h5", "--out", "r"], 2,
         "bomb.yaml"),
        ("train-yaml-deep", ["train", "--config", "deep.yaml", "--data", "ok.h5", "--out", "r"], 2,
         "deep.yaml"),
        ("train-yaml-huge-value", ["train", "--config", "huge_value.yaml", "--data", "ok.h5",
                                   "--out", "r"], 2, "huge_value.yaml"),
        ("report-external-link", ["report", "tiny.pt", "--data", "h5/external_link_abs.h5",
                                  "--out", "rep"], 1, "external_link_abs.h5"),
    ]
)  # fmt: skip
_OUTPUTS = ("out.h5", "ex", "run", "p.pt", "au", "r", "rep")
_SLOW = ("train-", "evaluate-", "project-", "audit-", "report-", "explain-nan", "explain-absurd")
"""Cases that load a model or data loaders in the child (a few seconds each)."""


def _params():
    for case_id, argv, code, name in CASES:
        marks = [pytest.mark.slow] if case_id.startswith(_SLOW) else []
        yield pytest.param(argv, code, name, id=case_id, marks=marks)


@pytest.mark.parametrize(("argv", "code", "name"), list(_params()))
def test_hostile_input_fails_in_one_line_naming_the_file(sandbox, argv, code, name) -> None:
    before = _tree(sandbox)
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    proc = subprocess.run(
        [sys.executable, "-m", "xpoint", "--help" if not argv else argv[0], *argv[1:], "-q",
         "--device", "cpu"],
        cwd=sandbox, capture_output=True, text=True, timeout=TIMEOUT, env=env,
    )  # fmt: skip
    assert proc.returncode >= 0, f"killed by signal {-proc.returncode}"
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr[-2000:]
    line = lines[0]
    assert proc.returncode == code, line
    assert line.startswith("xpoint: error: ") and name in line, line
    assert len(line) <= 700 and "x" * 100 not in line
    assert hc.SECRET not in proc.stdout + proc.stderr
    for kind in ("Traceback", "KeyError", "MemoryError"):
        assert kind not in line
    after = _tree(sandbox)
    changed = {k for k in set(before) | set(after) if before.get(k) != after.get(k)}
    leftovers = {k for k in changed if k.split("/")[0] not in _OUTPUTS}
    assert not leftovers, f"files outside --out touched: {sorted(leftovers)}"
    if argv[0] == "train":  # the run folder may hold its config.yaml; a re-run in place works
        changed -= {"run", "run/config.yaml"}
    assert not changed, f"a failed command left outputs behind: {sorted(changed)}"


def _run(sandbox: Path, *argv: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    return subprocess.run(
        [sys.executable, "-W", "error", "-m", "xpoint", *argv, "-q", "--device", "cpu"],
        cwd=sandbox, capture_output=True, text=True, timeout=TIMEOUT, env=env,
    )  # fmt: skip


@pytest.mark.slow
def test_mathtext_names_and_nonfinite_points_explain_fine(sandbox) -> None:
    """F5, F6: `$...$` in the file name and --name, NaN / Inf points: exit 0, every file."""
    points = np.random.default_rng(0).normal(size=(200, 3))
    points[[3, 50]] = np.nan
    points[7, 1] = np.inf
    name = "$\\frac{a$_points.xyz"
    hc.write_points(sandbox / name, points)
    proc = _run(sandbox, "explain", "tiny.pt", name, "--name", "$\\alpha^{$", "--out", "math")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert {p.name for p in (sandbox / "math").iterdir()} >= {"explanation.png", "explanation.json"}


@pytest.mark.slow
def test_explain_overwrite_onto_a_planted_symlink_stays_in_place(sandbox) -> None:
    """F8/F11: --overwrite replaces the link itself; the folder it pointed to is untouched."""
    outside = sandbox / "outside"
    outside.mkdir()
    (outside / "keep.png").write_text("precious")
    (sandbox / "linked").symlink_to(outside, target_is_directory=True)
    for _ in range(2):
        proc = _run(sandbox, "explain", "tiny.pt", "ok.h5#0", "--out", "linked", "--overwrite")
        assert proc.returncode == 0, proc.stderr[-2000:]
    assert not (sandbox / "linked").is_symlink()
    assert [p.name for p in outside.iterdir()] == ["keep.png"]
    assert not [p for p in sandbox.iterdir() if p.name.startswith(".linked")]
