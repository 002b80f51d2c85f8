"""The house rules, checked by import-linter (contracts in pyproject.toml, `[tool.importlinter]`):
imports run cli -> api -> reports -> explain -> core and never back, and no import cycle exists
between the modules and packages of any package. Every import counts, also those inside
functions; only `if TYPE_CHECKING:` imports do not.

import-linter finds a package's modules below its folder, so the contracts are checked on the
installed layout (explain/ and reports/ copied into xpoint/, as the wheel has them).
"""

from __future__ import annotations

import ast
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

pytest.importorskip("importlinter")


def _lint_imports(root: Path) -> subprocess.CompletedProcess[str]:
    """`lint-imports` in `root` (which holds pyproject.toml and the package)."""
    return subprocess.run(
        [sys.executable, "-c", "from importlinter.cli import lint_imports_command as c; c()"],
        cwd=root,
        env={"PYTHONPATH": str(root), "PATH": "/usr/bin:/bin"},
        capture_output=True,
        text=True,
        timeout=120,
    )


def _installed_layout(dst: Path) -> Path:
    ignore = shutil.ignore_patterns("__pycache__", "static", "templates")
    shutil.copytree(ROOT / "xpoint", dst / "xpoint", ignore=ignore)
    shutil.copytree(ROOT / "explain", dst / "xpoint" / "explain", ignore=ignore)
    shutil.copytree(ROOT / "reports", dst / "xpoint" / "reports", ignore=ignore)
    shutil.copy2(ROOT / "pyproject.toml", dst / "pyproject.toml")
    return dst


def test_import_contracts_hold(tmp_path: Path) -> None:
    out = _lint_imports(_installed_layout(tmp_path))
    report = out.stdout[out.stdout.find("Contracts") :] + out.stderr
    assert out.returncode == 0, report
    assert "0 broken" in out.stdout


def test_the_contracts_catch_a_cycle_hidden_in_a_function(tmp_path: Path) -> None:
    """The checker sees function-local imports: a cycle through one breaks the contract."""
    pkg = tmp_path / "xpoint"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("import xpoint.b\n")
    (pkg / "b.py").write_text("def f():\n    from xpoint import a\n    return a\n")
    (tmp_path / "pyproject.toml").write_text(
        '[tool.importlinter]\nroot_package = "xpoint"\n\n'
        '[[tool.importlinter.contracts]]\nname = "acyclic"\ntype = "acyclic_siblings"\n'
        'ancestors = ["xpoint"]\n'
    )
    out = _lint_imports(tmp_path)
    assert out.returncode != 0 and "BROKEN" in out.stdout, out.stdout + out.stderr


def test_scikit_learn_is_only_a_dev_dependency() -> None:
    """The metrics' test oracle: a dev extra, never imported by the package."""
    text = (ROOT / "pyproject.toml").read_text(encoding="utf-8")
    runtime = text.split("[project.optional-dependencies]")[0]
    assert "scikit-learn" not in runtime and "scikit-learn" in text
    for folder in ("xpoint", "explain", "reports"):
        for path in (ROOT / folder).rglob("*.py"):
            tree = ast.parse(path.read_text(encoding="utf-8"))
            names = [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
            names += [n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
            assert not [n for n in names if n.split(".")[0] == "sklearn"], path


MAX_FUNCTION_LINES = 80
"""Lines of a function's body without its docstring (the quality bar: no function over ~80)."""


def _body_lines(node: ast.FunctionDef | ast.AsyncFunctionDef) -> int:
    first = node.body[0]
    docstring = isinstance(first, ast.Expr) and isinstance(
        getattr(first, "value", None), ast.Constant
    )
    start = first.end_lineno + 1 if docstring and len(node.body) > 1 else first.lineno
    return (node.end_lineno or start) - start + 1


def test_no_long_functions() -> None:
    too_long = []
    for folder in ("xpoint", "explain", "reports"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            tree = ast.parse(path.read_text(encoding="utf-8"))
            for node in ast.walk(tree):
                if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    key = f"{path.relative_to(ROOT).as_posix()}::{node.name}"
                    lines = _body_lines(node)
                    if lines > MAX_FUNCTION_LINES:
                        too_long.append(f"{key}:{node.lineno} has {lines} lines")
    assert not too_long, "split these by concept:\n" + "\n".join(too_long)


def test_no_generic_top_level_names() -> None:
    text = (ROOT / "pyproject.toml").read_text(encoding="utf-8")
    for name in ("explain", "reports"):
        assert f'"xpoint.{name}" = "{name}"' in text


def test_the_three_packages_have_docstrings() -> None:
    import xpoint
    import xpoint.explain
    import xpoint.reports

    for module in (xpoint, xpoint.explain, xpoint.reports):
        assert module.__doc__ and module.__doc__.strip()
