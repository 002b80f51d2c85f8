"""Atomic file and folder writes: nothing half-written is ever left behind.

    with atomic_path("out/model.pt") as tmp:
        torch.save(obj, tmp)          # written to out/.model.pt.<pid>-<random>.tmp
    # renamed onto out/model.pt only if the block finished

`atomic_dir` does the same for a whole output folder.

Symlinks: the final rename replaces a symlink at the destination by the new file or folder; it
never writes through the link. Replacing an existing folder (`overwrite=True`) removes only the
old entry itself (a link is unlinked, never followed). Temporary names carry the writer's
process id, so the next write to the same destination removes the temporaries of writers that
died (SIGKILL, power loss) without touching those of a live one. `ensure_inside(root, path)`
refuses a write below an output folder that would escape it (`..`, or a symlink planted in a
sub-folder); `remove_entry` removes a link itself, never what it points to.

Inputs: `require_regular_file` refuses FIFOs, devices and sockets before anything opens them
(a FIFO blocks `open`, `/dev/zero` never ends).
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import stat
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

STALE_AFTER_S = 24 * 3600
"""A temporary file without a process id in its name is stale after this long."""


def require_regular_file(path: str | os.PathLike[str], what: str = "a file") -> os.stat_result:
    """Stat `path` (following links) and refuse anything but a regular file.

    Raises:
        XPointError (`DataError`): missing, a folder, or a FIFO / device / socket; the message
            names the file.
    """
    from xpoint.errors import DataError

    path = Path(path)
    try:
        info = path.stat()
    except FileNotFoundError:
        raise DataError(f"{path}: no such file") from None
    except OSError as exc:
        raise DataError(f"{path}: cannot read ({exc.strerror or exc})") from None
    if stat.S_ISDIR(info.st_mode):
        raise DataError(f"{path}: is a folder; give {what}")
    if not stat.S_ISREG(info.st_mode):
        kind = (
            "a FIFO"
            if stat.S_ISFIFO(info.st_mode)
            else "a device"
            if stat.S_ISCHR(info.st_mode) or stat.S_ISBLK(info.st_mode)
            else "a socket"
            if stat.S_ISSOCK(info.st_mode)
            else "not a regular file"
        )
        raise DataError(f"{path}: is {kind}, not a regular file; only regular files are read")
    return info


def _temp_prefix(name: str) -> str:
    return f".{name}.{os.getpid()}-"


_TEMP = re.compile(r"^\.(?P<name>.+)\.(?:(?P<pid>\d+)-)?[^.]*\.tmp$")


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    return True


def clean_stale_temps(dst: str | os.PathLike[str]) -> list[Path]:
    """Remove the temporaries that dead writers left beside `dst` (`.NAME.<pid>-*.tmp` whose
    process is gone; `.NAME.*.tmp` without a pid older than `STALE_AFTER_S`). Returns them."""
    dst = Path(dst)
    removed = []
    try:
        with os.scandir(dst.parent) as it:
            entries = list(it)
    except OSError:
        return removed
    for entry in entries:
        match = _TEMP.match(entry.name)
        if match is None or match["name"] != dst.name:
            continue
        try:
            if match["pid"] is not None:
                if _pid_alive(int(match["pid"])):
                    continue
            elif time.time() - entry.stat(follow_symlinks=False).st_mtime < STALE_AFTER_S:
                continue
            remove_entry(Path(entry.path))
            removed.append(Path(entry.path))
        except OSError:
            continue
    return removed


def holds_only(folder: str | os.PathLike[str], names: tuple[str, ...] = ()) -> bool:
    """Whether `folder` holds nothing but entries named in `names` and hidden temporaries
    (`.NAME.*.tmp`), e.g. what a run killed before its first real output leaves behind."""
    with os.scandir(folder) as entries:
        return all(entry.name in names or _TEMP.match(entry.name) is not None for entry in entries)


def remove_entry(path: str | os.PathLike[str]) -> None:
    """Remove `path` itself: a symlink or file is unlinked (a link's target is never touched),
    a real folder is removed with its contents (links inside it are unlinked, not followed)."""
    path = Path(path)
    if path.is_symlink() or not path.is_dir():
        path.unlink(missing_ok=True)
    else:
        shutil.rmtree(path)


def ensure_inside(root: str | os.PathLike[str], path: str | os.PathLike[str]) -> Path:
    """`path` (relative to `root`, or absolute under it) after checking that writing it stays
    inside `root`: no `..` escape and no symlink at or above it below `root` (a planted link
    would carry the write elsewhere). The final entry may be a symlink only if it is replaced
    by an atomic rename (`atomic_path` / `atomic_dir` do that).

    Raises:
        UsageError: naming the path and the link or escape.
    """
    from xpoint.errors import UsageError

    root = Path(os.path.abspath(root))
    path = Path(path)
    full = Path(os.path.abspath(path if path.is_absolute() else root / path))
    try:
        rel = full.relative_to(root)
    except ValueError:
        raise UsageError(f"{path}: is outside the output folder {root}; refused") from None
    current = root
    for part in rel.parts[:-1]:
        current = current / part
        if current.is_symlink():
            raise UsageError(
                f"{current}: is a symlink inside the output folder {root}; refusing to write "
                f"through it"
            )
    return full


def check_output_dir(
    out: str | os.PathLike[str],
    overwrite: bool,
    inputs: tuple[str | os.PathLike[str], ...] = (),
) -> Path:
    """Refuse an output folder before any work starts; return it.

    Refused: the current folder or one of its parents (`--out .`, `--out ..`: replacing it
    would delete the caller's files), the root, a folder holding one of `inputs` (replacing it
    would delete the input), an existing non-folder (a symlink to a folder is fine: it is
    replaced, never followed), and an existing entry without `overwrite`.

    Raises:
        UsageError: with the reason.
    """
    from xpoint.errors import UsageError

    out = Path(out)
    absolute = Path(os.path.abspath(out))
    cwd = Path(os.getcwd())
    if absolute == Path(absolute.anchor) or absolute == cwd or absolute in cwd.parents:
        raise UsageError(
            f"{out}: refusing to use the current folder or one of its parents as the output "
            f"folder; name a new folder"
        )
    for item in inputs:
        source = Path(os.path.abspath(os.fspath(item).split("#")[0]))
        if source == absolute or absolute in source.parents:
            raise UsageError(
                f"{out}: holds the input {item}; replacing it would delete the input, so name "
                f"another output folder"
            )
    if os.path.lexists(out):
        if not overwrite:
            raise UsageError(f"{out}: exists; pass --overwrite to replace it")
        if not out.is_symlink() and not out.is_dir():
            raise UsageError(f"{out}: exists and is not a folder")
    return out


@contextlib.contextmanager
def atomic_path(dst: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path beside `dst`; rename it onto `dst` when the block succeeds.

    On any exception the temporary file is removed and `dst` is left untouched. A symlink at
    `dst` is replaced by the file, never written through. Stale temporaries of `dst` left by
    dead writers are removed first.
    """
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    clean_stale_temps(dst)
    fd, tmp_name = tempfile.mkstemp(prefix=_temp_prefix(dst.name), suffix=".tmp", dir=dst.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes files owner-only; give normal modes
    try:
        yield tmp
        os.replace(tmp, dst)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


@contextlib.contextmanager
def atomic_dir(dst: str | os.PathLike[str], overwrite: bool = False) -> Iterator[Path]:
    """Yield a temporary folder beside `dst`; move it onto `dst` when the block succeeds.

    With `overwrite`, an existing `dst` is replaced only after the new one is complete; a
    symlink at `dst` is replaced itself (its target is never followed, emptied or deleted).
    On failure the temporary folder is removed and no `dst` is created. Stale temporaries of
    `dst` left by dead writers are removed first.
    """
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    clean_stale_temps(dst)
    tmp = Path(tempfile.mkdtemp(prefix=_temp_prefix(dst.name), suffix=".tmp", dir=dst.parent))
    os.chmod(tmp, 0o777 & ~_umask())
    try:
        yield tmp
        if os.path.lexists(dst):
            if not overwrite:
                raise FileExistsError(f"{dst} exists")
            old = Path(
                tempfile.mkdtemp(prefix=_temp_prefix(dst.name), suffix=".tmp", dir=dst.parent)
            )
            old.rmdir()  # a fresh unique name for the old entry, removed again below
            os.replace(dst, old)
            os.replace(tmp, dst)
            with contextlib.suppress(OSError):  # else the next write cleans it as stale
                remove_entry(old)
        else:
            os.replace(tmp, dst)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_text(dst: str | os.PathLike[str], text: str) -> None:
    """Write `text` to `dst` atomically (UTF-8)."""
    with atomic_path(dst) as tmp:
        tmp.write_text(text, encoding="utf-8")


def write_json(dst: str | os.PathLike[str], obj: Any) -> None:
    """Write `obj` as indented JSON to `dst` atomically."""
    write_text(dst, json.dumps(obj, indent=2, sort_keys=False, default=_json_default) + "\n")


def _json_default(obj: Any) -> Any:
    """Make numpy scalars and arrays JSON-serialisable."""
    import numpy as np

    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def to_jsonable(obj: Any) -> Any:
    """Round-trip `obj` through JSON rules (numpy to Python, NaN kept as float)."""
    return json.loads(json.dumps(obj, default=_json_default))
