"""The layering the design card asks for: cli -> reports -> explain -> core, never back."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: folder -> (the package it installs as, the packages it must not import)
LAYERS = {
    "xpoint": ("xpoint", ("xpoint.cli", "xpoint.reports", "xpoint.explain")),
    "explain": ("xpoint.explain", ("xpoint.cli", "xpoint.reports")),
    "reports": ("xpoint.reports", ("xpoint.cli",)),
}
#: the top layer inside the xpoint folder: the CLI and `python -m xpoint`
TOP = ("cli", "__main__.py")


def _imported_modules(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module)
            names.update(f"{node.module}.{alias.name}" for alias in node.names)
    return names


def _under(name: str, package: str) -> bool:
    return name == package or name.startswith(package + ".")


@pytest.mark.parametrize("folder", sorted(LAYERS))
def test_imports_run_one_way(folder: str) -> None:
    _, forbidden = LAYERS[folder]
    offenders = []
    for path in sorted((ROOT / folder).rglob("*.py")):
        if folder == "xpoint" and path.relative_to(ROOT / folder).parts[0] in TOP:
            continue  # the CLI is the top layer
        bad = {n for n in _imported_modules(path) if any(_under(n, f) for f in forbidden)}
        if bad:
            offenders.append(f"{path.relative_to(ROOT)} imports {', '.join(sorted(bad))}")
    assert not offenders, "imports must run cli -> reports -> explain -> core:\n" + "\n".join(
        offenders
    )


def test_no_generic_top_level_names() -> None:
    for name in ("explain", "reports"):
        text = (ROOT / "pyproject.toml").read_text(encoding="utf-8")
        assert f'"xpoint.{name}" = "{name}"' in text


def test_the_three_packages_have_docstrings() -> None:
    import xpoint.explain
    import xpoint.reports

    import xpoint

    for module in (xpoint, xpoint.explain, xpoint.reports):
        assert module.__doc__ and module.__doc__.strip()
