"""Which shapes a report covers: every shape of an `.h5` split, or every shape file of a folder
(optionally its subfolders), each with a file-safe id; every file passed over is listed with why.

    scan = scan_shapes("scans/", recursive=True)
    scan.shapes      # [ShapeSource(key="mug", label="mug.ply", path=...), ...]
    scan.skipped     # [{"file": "notes.md", "reason": "not a shape file (.md)"}, ...]
"""

from __future__ import annotations

import os
import re
import stat
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from xpoint.errors import DataError, UsageError, XPointError

if TYPE_CHECKING:  # pragma: no cover
    from xpoint.data.shapes import OpenSplits

_SAFE = re.compile(r"[^A-Za-z0-9._-]+")
_H5 = (".h5", ".hdf5")


@dataclass(frozen=True)
class ShapeSource:
    """One shape to report on: where it comes from, and its id in the report.

    key: the file-safe id (page `shapes/<key>.html`), unique within the report.
    label: what the pages call it ("Mug 1a2b", or the file's path inside the data folder).
    path: the file; index: the shape inside an `.h5` file (None otherwise).
    """

    key: str
    label: str
    path: Path
    index: int | None = None

    def describe(self) -> str:
        """`path` or `path#index`: recorded in done.json to detect a changed source."""
        return f"{self.path}#{self.index}" if self.index is not None else str(self.path)


@dataclass
class ShapeScan:
    """The shapes found, and the files passed over: {"file", "reason"} each."""

    shapes: list[ShapeSource] = field(default_factory=list)
    skipped: list[dict[str, str]] = field(default_factory=list)


def safe_id(text: str, max_len: int = 80) -> str:
    """A file-name-safe id from any text: [A-Za-z0-9._-] only, never empty or hidden."""
    out = _SAFE.sub("-", str(text)).strip("-.")[:max_len].strip("-.")
    return out or "shape"


def _unique(key: str, used: set[str]) -> str:
    cand, n = key, 2
    while cand.lower() in used:  # case-insensitive: some file systems are
        cand, n = f"{key}-{n}", n + 1
    used.add(cand.lower())
    return cand


def _h5_sources(path: Path, used: set[str], prefix: str = "") -> list[ShapeSource]:
    from xpoint.data.h5 import open_checked

    with open_checked(path) as f:
        count = int(f["coords"].shape[0])
        ids = [str(x) for x in f["shape_id"].asstr()[:]]
        cats = [str(x) for x in f["category"].asstr()[:]]
    return [
        ShapeSource(
            _unique(safe_id(f"{prefix}{i:05d}-{cats[i]}-{ids[i]}"), used),
            f"{cats[i]} {ids[i]}",
            path,
            i,
        )
        for i in range(count)
    ]


def _walk(root: Path, recursive: bool, skipped: list[dict[str, str]]) -> list[Path]:
    """The regular files under `root` (sorted by relative path); the rest goes to `skipped`."""
    files: list[Path] = []
    stack = [root]
    while stack:
        folder = stack.pop()
        try:
            entries = sorted(os.scandir(folder), key=lambda e: e.name)
        except OSError as exc:
            skipped.append({"file": _rel(Path(folder), root), "reason": f"unreadable ({exc})"})
            continue
        for entry in entries:
            path = Path(entry.path)
            rel = _rel(path, root)
            if entry.name.startswith("."):
                skipped.append({"file": rel, "reason": "hidden"})
            elif entry.is_dir(follow_symlinks=False):
                if recursive:
                    stack.append(path)
                else:
                    skipped.append({"file": rel + "/", "reason": "a folder (pass --recursive)"})
            elif entry.is_symlink() and path.is_dir():
                skipped.append({"file": rel + "/", "reason": "a link to a folder (not followed)"})
            elif _is_regular(path):
                files.append(path)
            else:
                skipped.append({"file": rel, "reason": "not a regular file"})
    return sorted(files, key=lambda p: _rel(p, root).lower())


def _is_regular(path: Path) -> bool:
    try:
        return stat.S_ISREG(path.stat().st_mode)  # a link to a regular file is read
    except OSError:
        return False


def _rel(path: Path, root: Path) -> str:
    return path.relative_to(root).as_posix() if path != root else path.name


def _folder_sources(root: Path, recursive: bool) -> ShapeScan:
    from xpoint.data.shapes import SUPPORTED_EXTENSIONS

    scan = ShapeScan()
    files = []
    for path in _walk(root, recursive, scan.skipped):
        if path.suffix.lower() in SUPPORTED_EXTENSIONS:
            files.append(path)
        else:
            reason = f"not a shape file ({path.suffix or 'no extension'})"
            scan.skipped.append({"file": _rel(path, root), "reason": reason})
    names = [_rel(p, root).rsplit(".", 1)[0].lower() for p in files]
    used: set[str] = set()
    for path in files:
        rel = _rel(path, root)
        stem = rel.rsplit(".", 1)[0]
        if path.suffix.lower() in _H5:
            try:
                scan.shapes += _h5_sources(path, used, prefix=f"{safe_id(stem)}-")
            except (XPointError, OSError, KeyError, ValueError) as exc:
                scan.skipped.append({"file": rel, "reason": f"unreadable .h5 ({_one_line(exc)})"})
            continue
        base = stem if names.count(stem.lower()) == 1 else rel
        scan.shapes.append(ShapeSource(_unique(safe_id(base), used), rel, path))
    if not scan.shapes:
        raise DataError(f"{root}: holds no shape files ({' '.join(SUPPORTED_EXTENSIONS)})")
    scan.skipped.sort(key=lambda s: s["file"].lower())
    return scan


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text[:300]


def scan_shapes(
    data: str | os.PathLike[str], limit: int | None = None, recursive: bool = False
) -> ShapeScan:
    """The shapes of an `.h5` split, or of every supported file in a folder (sorted by path;
    `.h5` files in it contribute all their shapes; `recursive`: subfolders too, links to folders
    are not followed), and the files passed over with the reason.

    Raises:
        DataError: a missing path, a folder without shape files, an unreadable `.h5` split.
        UsageError: `limit` < 1.
    """
    if limit is not None and limit < 1:
        raise UsageError(f"limit must be >= 1, got {limit}")
    path = Path(data)
    if not path.exists():
        raise DataError(f"{path}: no such file or folder")
    if path.is_file():
        if path.suffix.lower() not in _H5:
            raise DataError(f"{path}: the data must be an .h5 split or a folder of shape files")
        scan = ShapeScan(_h5_sources(path, set()))
    else:
        scan = _folder_sources(path, recursive)
    if limit is not None:
        scan.shapes = scan.shapes[:limit]
    return scan


def list_shapes(
    data: str | os.PathLike[str], limit: int | None = None, recursive: bool = False
) -> list[ShapeSource]:
    """`scan_shapes(...).shapes`."""
    return scan_shapes(data, limit, recursive).shapes


def load_source(src: ShapeSource, splits: OpenSplits | None = None) -> Any:
    """The `LoadedShape` of a source (labels, category and shape id for `.h5` shapes);
    `splits`: the `.h5` files kept open between calls."""
    from xpoint.data.shapes import load_shape

    return load_shape(src.path, index=src.index, splits=splits)
