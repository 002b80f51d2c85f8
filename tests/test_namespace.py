"""One public namespace, proven on real installs: a wheel built from this checkout and installed in
a fresh venv, and an editable install of it, each run from a directory holding folders named
`explain/` and `reports/`, give a working `import xpoint`, `python -m xpoint`, console script and
front door, while no generic top-level names (`explain`, `reports`) are installed.

The fresh venvs borrow the running interpreter's site-packages (torch, numpy, ...) through a
`.pth` line, which adds the folder to `sys.path` without running the `.pth` files in it (so the
shared editable install of xpoint there stays inactive); pip installs with `--ignore-installed`
and `--no-index`, so nothing outside the venv is touched and nothing is downloaded.
"""

from __future__ import annotations

import os
import shutil
import site
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MODEL = ROOT / "examples" / "models" / "xpointnet_pn2_synth.pt"
SHAPE = ROOT / "examples" / "shapes" / "mug.npy"

pytestmark = pytest.mark.slow

#: The session issue 9 asks for, written with the front door (tiny model and data: seconds).
FRONT_DOOR = f"""
import sys, tempfile
from pathlib import Path
import xpoint, xpoint.explain, xpoint.reports
from xpoint.explain import explain_shape
from xpoint.reports import build_report
from xpoint.testing import TINY_OVERRIDES, make_synthetic_split, make_tiny_checkpoint

expl = xpoint.Explainer(xpoint.load({str(MODEL)!r}), device="cpu").explain({str(SHAPE)!r})
assert expl.data["affordances"], "no affordance explained"
tmp = Path(tempfile.mkdtemp())
data = make_synthetic_split(tmp, n_train=4, n_val=2, num_points=128)
ckpt = xpoint.load(make_tiny_checkpoint(tmp / "tiny.pt"))
projected = xpoint.project(ckpt, data, top_k=2, device="auto").save(tmp / "projected.pt")
assert projected.projection.source_checkpoint.sha256 == ckpt.sha256
audit = xpoint.audit(projected, data, top_k=2, stability=False, faithfulness=False)
assert audit.record.counts["prototypes"] == 38
report = xpoint.build_report(projected, data / "val.h5", tmp / "report", limit=1, png=False)
assert report.rendered == 1
config = {{**TINY_OVERRIDES, "train": {{**TINY_OVERRIDES["train"], "epochs": 1}}}}
run = xpoint.train(config, data, tmp / "run", device="cpu")
assert xpoint.resume(tmp / "run", device="cpu")["epochs_done"] == 1
assert "mIoU" in xpoint.evaluate(run["checkpoints"]["best"], data)
assert xpoint.load_shape(data / "val.h5", index=1).labels is not None
from xpoint.cli import main
assert main(["info", {str(MODEL)!r}]) == 0  # the CLI of the installed package
assert "site-packages" in xpoint.__file__ or sys.argv[1] == "editable", xpoint.__file__
print(xpoint.__file__)
print(xpoint.explain.__file__)
print(xpoint.reports.__file__)
"""


def _copy_sources(dst: Path) -> Path:
    """The files a build reads, copied, so building writes nothing into the checkout."""
    dst.mkdir()
    for name in ("xpoint", "explain", "reports"):
        shutil.copytree(ROOT / name, dst / name, ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(ROOT / name, dst / name)
    return dst


def _venv(path: Path) -> Path:
    """A fresh venv without pip whose sys.path ends with this interpreter's site-packages."""
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(path)], check=True)
    python = path / "bin" / "python"
    purelib = subprocess.run(
        [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    shared = [*site.getsitepackages(), sysconfig.get_paths()["purelib"]]
    Path(purelib, "_borrowed_site_packages.pth").write_text("\n".join(dict.fromkeys(shared)) + "\n")
    return python


def _pip(python: Path, *args: str) -> None:
    subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(python), "install", "-q", "--no-deps"]
        + ["--no-index", "--no-build-isolation", "--ignore-installed", *args],
        check=True,
        env={**os.environ, "PIP_DISABLE_PIP_VERSION_CHECK": "1"},
    )


def _run(cmd: list[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}  # only what is installed
    env["OMP_NUM_THREADS"] = "1"
    return subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, env=env, timeout=300)


def _decoy_cwd(root: Path) -> Path:
    """A working directory holding folders named like the layers (a `reports/` output folder is
    common), which must not shadow them."""
    cwd = root / "work"
    for name in ("explain", "reports"):
        (cwd / name).mkdir(parents=True)
        (cwd / name / "notes.txt").write_text("not code\n")
    return cwd


def _check_install(python: Path, root: Path, kind: str) -> None:
    cwd = _decoy_cwd(root)
    session = _run([str(python), "-c", FRONT_DOOR, kind], cwd)
    assert session.returncode == 0, session.stderr
    files = session.stdout.splitlines()[-3:]
    assert all(f.endswith("__init__.py") and str(cwd) not in f for f in files), files
    for cmd in ([str(python), "-m", "xpoint", "--help"], [str(python.parent / "xpoint"), "-h"]):
        out = _run(cmd, cwd)
        assert out.returncode == 0 and "usage: xpoint" in out.stdout, (cmd, out.stderr)
        assert "explain" in out.stdout and "report" in out.stdout
    assert "projected   yes" in session.stdout  # `xpoint info` inside the session
    for generic in ("explain", "reports"):  # nothing installed under the generic names
        out = _run([str(python), "-c", f"import {generic}"], root)
        assert out.returncode == 1 and "ModuleNotFoundError" in out.stderr, (generic, out)


def test_wheel_in_a_fresh_venv(tmp_path: Path) -> None:
    src = _copy_sources(tmp_path / "src")
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation"]
        + ["--no-index", "-w", str(tmp_path / "dist"), str(src)],
        check=True,
    )
    (wheel,) = (tmp_path / "dist").glob("xpoint-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    dist_info = "-".join(wheel.name.split("-")[:2]) + ".dist-info"
    assert {n.split("/")[0] for n in names} == {"xpoint", dist_info}  # no other top-level name
    for folder, package in (
        ("xpoint", "xpoint"),
        ("explain", "xpoint/explain"),
        ("reports", "xpoint/reports"),
    ):
        for path in (ROOT / folder).rglob("*"):
            if path.suffix in (".py", ".j2", ".css", ".js") and "__pycache__" not in path.parts:
                rel = path.relative_to(ROOT / folder).as_posix()
                assert f"{package}/{rel}" in names, f"the wheel misses {folder}/{rel}"
    python = _venv(tmp_path / "venv")
    _pip(python, str(wheel))
    _check_install(python, tmp_path, "wheel")


def test_editable_install(tmp_path: Path) -> None:
    src = _copy_sources(tmp_path / "src")
    python = _venv(tmp_path / "venv")
    _pip(python, "-e", str(src))
    _check_install(python, tmp_path, "editable")


def test_checkout_without_installing(tmp_path: Path) -> None:
    """The repository itself on PYTHONPATH (how the helpers and `bench/` run it)."""
    cwd = _decoy_cwd(tmp_path)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    code = "import xpoint.explain, xpoint.reports; print(xpoint.explain.__file__)"
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=cwd, env=env, capture_output=True, text=True
    )
    assert out.returncode == 0 and out.stdout.strip() == str(ROOT / "explain" / "__init__.py")
    out = subprocess.run(
        [sys.executable, "-m", "xpoint", "--help"], cwd=cwd, env=env, capture_output=True, text=True
    )
    assert out.returncode == 0 and "usage: xpoint" in out.stdout, out.stderr
