"""Type-check the package with mypy (settings: pyproject.toml, `[tool.mypy]`).

mypy resolves `xpoint.explain` and `xpoint.reports` by folder, and in the repository they are the
top-level folders `explain/` and `reports/` (installed as subpackages, `package-dir`). So this
builds the installed layout as a farm of symlinks under `build/typecheck/` (`xpoint/*`, plus
`xpoint/explain -> explain`, `xpoint/reports -> reports`), runs mypy on it, and prints the errors
with the repository's paths. Exit code: mypy's.

    python tools/typecheck.py            # what `make lint` runs
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FARM = ROOT / "build" / "typecheck"
LAYERS = {"explain": "explain", "reports": "reports"}  # xpoint/<name> -> repository folder


def build_farm() -> Path:
    """`build/typecheck/xpoint`: symlinks to the package's entries and the two layer folders."""
    pkg = FARM / "xpoint"
    if pkg.exists():
        shutil.rmtree(pkg)
    pkg.mkdir(parents=True)
    for entry in sorted((ROOT / "xpoint").iterdir()):
        if entry.name != "__pycache__":
            (pkg / entry.name).symlink_to(entry)
    for name, folder in LAYERS.items():
        (pkg / name).symlink_to(ROOT / folder, target_is_directory=True)
    return FARM


def repo_path(line: str) -> str:
    """A mypy line with the farm's path turned into the repository's."""
    for name, folder in LAYERS.items():
        if line.startswith(f"xpoint/{name}/"):
            return folder + line[len(f"xpoint/{name}") :]
    return line


def main() -> int:
    farm = build_farm()
    cmd = [sys.executable, "-m", "mypy", "--config-file", str(ROOT / "pyproject.toml")]
    cmd += ["--cache-dir", str(ROOT / "build" / "mypy-cache"), "-p", "xpoint"]
    env = {**os.environ, "MYPYPATH": ""}
    out = subprocess.run(cmd, cwd=farm, env=env, capture_output=True, text=True)
    for line in (out.stdout + out.stderr).splitlines():
        print(repo_path(line))
    return out.returncode


if __name__ == "__main__":
    sys.exit(main())
