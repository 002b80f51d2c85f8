"""The report folder: recognisable from its first write, locked while a run writes into it, never
written through a link, and cleaned only of what it wrote itself.

    folder = ReportFolder.open("report/", command="xpoint report ...")  # marker, then lock
    folder.write_text("index.html", html)          # atomic, inside the folder, recorded
    with folder.writing("shapes/a/prediction.png") as tmp:
        fig.savefig(tmp)
    folder.close()                                 # compacts the manifest, releases the lock

**Marker.** The first thing a run writes into a new (or empty) folder is `xpoint-report.json`
(format, version, creation time, command). A folder holding it is a report, so a run killed at
any later point (kill -9, Ctrl-C, a full disk) is resumed by running the same command again. A
folder with other files and no marker is refused (nothing of the user's is ever written over).

**Lock.** `.xpoint-report.lock` is held with `flock` for the whole run; a second run into the
same folder refuses at once with one line naming the holder's pid. The kernel releases the lock
when the process ends, however it ends, so there is no stale lock to remove.

**No links.** Every path is relative to the folder, without `..`; each folder on the way is
created by us or must be a real folder (not a symbolic link), and the file itself must not be a
link: a planted link is refused with one line naming it, never followed (`ReportFolderError`).
Files are written to a temporary name beside the target and renamed onto it.

**Manifest.** `manifest.txt` lists, one relative path per line, every file the report writes,
appended *before* the file is created (so a kill never leaves a file of ours unlisted). Only
files the manifest lists are ever deleted (`remove`), and temporary files left by a killed run
(`.<name>.<random>.tmp` of a listed name) are removed by the next run.
"""

from __future__ import annotations

import contextlib
import json
import os
import stat
from collections.abc import Iterable, Iterator
from pathlib import Path, PurePosixPath
from typing import Any

from xpoint.errors import UsageError, XPointError

MARKER = "xpoint-report.json"
"""Written first into a new report folder: what makes a folder a report."""

LOCK = ".xpoint-report.lock"
"""Held (flock) by the run writing into the folder."""

MANIFEST = "manifest.txt"
"""Every file the report wrote, one relative path per line."""

FOLDER_FORMAT = "xpoint.report.folder"

LEGACY_MARKER = "report.json"
"""Reports made before the marker existed are recognised by their report.json."""


class ReportFolderError(XPointError):
    """A path inside the report folder is a link, or not what the report expects there."""


class ReportFolder:
    """Safe writes into one report folder (see the module docstring).

    Workers construct it with `ReportFolder(root)` (no lock: the parent run holds it) and write
    through the same methods.
    """

    def __init__(self, root: str | os.PathLike[str]):
        self.root = Path(root)
        self._lock_fd: int | None = None

    # ------------------------------------------------------------------ opening and closing

    @classmethod
    def open(cls, root: str | os.PathLike[str], *, command: str = "") -> ReportFolder:
        """Create or reopen the report folder `root`, write its marker first, take its lock.

        Raises:
            UsageError: `root` is a file, a non-empty folder that is not a report, or another
                run holds its lock.
        """
        folder = cls(root)
        folder._claim(command)
        folder._lock()
        folder.clean_stale_temporaries()
        return folder

    def _claim(self, command: str) -> None:
        root = self.root
        if root.exists() and not root.is_dir():
            raise UsageError(f"{root}: --out exists and is not a folder")
        root.mkdir(parents=True, exist_ok=True)
        if self.is_report(root):
            return
        if any(not _ours(p.name) for p in root.iterdir()):
            raise UsageError(
                f"{root}: --out is a non-empty folder that is not an xpoint report; "
                "choose a new or empty folder"
            )
        from xpoint.runtime import now_iso

        text = json.dumps(
            {"format": FOLDER_FORMAT, "version": 1, "created": now_iso(), "command": command}
        )
        try:  # one small write, created exclusively: a link or a racing run cannot redirect it
            fd = os.open(root / MARKER, os.O_WRONLY | os.O_CREAT | os.O_EXCL | _NOFOLLOW, 0o644)
        except FileExistsError:
            return  # a concurrent first run wrote it; the lock decides who goes on
        try:
            os.write(fd, (text + "\n").encode("utf-8"))
        finally:
            os.close(fd)

    @staticmethod
    def is_report(root: str | os.PathLike[str]) -> bool:
        """Whether `root` holds a report's marker (or, from older versions, its report.json)."""
        root = Path(root)
        return any(_regular(root / name) for name in (MARKER, LEGACY_MARKER))

    def _lock(self) -> None:
        path = self.root / LOCK
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | _NOFOLLOW, 0o644)
        except OSError as exc:
            raise ReportFolderError(f"{path}: cannot open the report's lock file ({exc})") from None
        try:
            import fcntl
        except ImportError:  # pragma: no cover - not POSIX: no locking
            self._lock_fd = fd
            return
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 64).decode("ascii", "replace").strip() or "unknown"
            os.close(fd)
            raise UsageError(
                f"{self.root}: another xpoint report (pid {holder}) is writing into this folder; "
                "wait for it to finish or choose another --out"
            ) from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode("ascii"))
        self._lock_fd = fd

    def close(self) -> None:
        """Compact the manifest (existing files, once each) and release the lock."""
        if self._lock_fd is None:
            return
        try:
            self._compact_manifest()
        finally:
            os.close(self._lock_fd)  # releases the flock
            self._lock_fd = None

    def __enter__(self) -> ReportFolder:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ------------------------------------------------------------------ paths

    def path(self, rel: str, create: bool = True) -> Path:
        """The absolute path of `rel` inside the folder, its parent folders created (`create`).

        Raises:
            ReportFolderError: `rel` leaves the folder, a folder on the way or the file itself
                is a symbolic link, or a folder on the way is a file.
        """
        parts = PurePosixPath(rel).parts
        if not parts or PurePosixPath(rel).is_absolute() or any(p in (".", "..") for p in parts):
            raise ReportFolderError(f"{rel!r}: not a path inside the report folder")
        current = self.root
        for part in parts[:-1]:
            current = current / part
            try:
                if create:
                    os.mkdir(current)
                    continue
                mode = os.lstat(current).st_mode
            except FileExistsError:
                mode = os.lstat(current).st_mode
            if stat.S_ISLNK(mode):
                raise ReportFolderError(
                    f"{current}: is a symbolic link; xpoint writes only into real folders "
                    "inside the report (remove the link)"
                )
            if not stat.S_ISDIR(mode):
                raise ReportFolderError(f"{current}: expected a folder of the report, found a file")
        target = current / parts[-1]
        if os.path.islink(target):
            raise ReportFolderError(
                f"{target}: is a symbolic link; xpoint never writes through or over links "
                "(remove it)"
            )
        return target

    def exists(self, rel: str) -> bool:
        """Whether `rel` is a regular file of the folder, reached without any link."""
        try:
            return _regular(self.path(rel, create=False))
        except (ReportFolderError, OSError):
            return False

    def read_text(self, rel: str) -> str | None:
        """The text of `rel`, or None when missing, unreadable or reached through a link."""
        if not self.exists(rel):
            return None
        try:
            fd = os.open(self.root / rel, os.O_RDONLY | _NOFOLLOW)
            with os.fdopen(fd, "r", encoding="utf-8") as f:
                return f.read()
        except (OSError, UnicodeDecodeError):
            return None

    # ------------------------------------------------------------------ writing

    @contextlib.contextmanager
    def writing(self, rel: str) -> Iterator[Path]:
        """Yield a temporary path to write `rel` to; it is renamed onto `rel` on success."""
        from xpoint.io import atomic_path

        target = self.path(rel)
        self.record([rel])
        with atomic_path(target) as tmp:
            yield tmp

    def write_text(self, rel: str, text: str) -> None:
        """Write `text` (UTF-8) to `rel` atomically."""
        with self.writing(rel) as tmp:
            tmp.write_text(text, encoding="utf-8")

    def write_json(self, rel: str, obj: Any) -> None:
        """Write `obj` as indented JSON to `rel` atomically (numpy values converted)."""
        from xpoint.io import _json_default

        self.write_text(rel, json.dumps(obj, indent=2, default=_json_default) + "\n")

    def remove(self, rel: str, manifest: set[str] | None = None) -> bool:
        """Delete `rel` if the manifest lists it and it is a regular file; True if deleted."""
        listed = self.manifest() if manifest is None else manifest
        if rel not in listed or not self.exists(rel):
            return False
        os.unlink(self.root / rel)
        return True

    # ------------------------------------------------------------------ the manifest

    def record(self, rels: Iterable[str]) -> None:
        """Append `rels` to the manifest (one `write` with O_APPEND: lines from concurrent
        workers do not interleave)."""
        lines = "".join(f"{r}\n" for r in rels)
        if not lines:
            return
        fd = os.open(
            self.root / MANIFEST, os.O_WRONLY | os.O_APPEND | os.O_CREAT | _NOFOLLOW, 0o644
        )
        try:
            os.write(fd, lines.encode("utf-8"))
        finally:
            os.close(fd)

    def manifest(self) -> set[str]:
        """The relative paths the manifest lists."""
        try:
            fd = os.open(self.root / MANIFEST, os.O_RDONLY | _NOFOLLOW)
        except OSError:
            return set()
        with os.fdopen(fd, "r", encoding="utf-8", errors="replace") as f:
            return {line.rstrip("\n") for line in f if line.strip()}

    def _compact_manifest(self) -> None:
        listed = sorted(r for r in self.manifest() if self.exists(r))
        from xpoint.io import atomic_path

        target = self.path(MANIFEST)
        with atomic_path(target) as tmp:
            tmp.write_text("".join(f"{r}\n" for r in listed), encoding="utf-8")

    def clean_stale_temporaries(self) -> int:
        """Remove `.<name>.<random>.tmp` files of listed names (left by a killed run)."""
        listed = self.manifest() | {MARKER, MANIFEST}
        by_folder: dict[str, set[str]] = {}
        for rel in listed:
            parent, _, name = rel.rpartition("/")
            by_folder.setdefault(parent, set()).add(name)
        removed = 0
        for parent, names in by_folder.items():
            folder = self.root / parent if parent else self.root
            if parent and not _real_dir_chain(self.root, parent):
                continue
            try:
                entries = list(os.scandir(folder))
            except OSError:
                continue
            for entry in entries:
                base = _temporary_of(entry.name)
                if base in names and entry.is_file(follow_symlinks=False):
                    os.unlink(entry.path)
                    removed += 1
        return removed


_NOFOLLOW = getattr(os, "O_NOFOLLOW", 0)


def _regular(path: Path) -> bool:
    try:
        return stat.S_ISREG(os.lstat(path).st_mode)
    except OSError:
        return False


def _ours(name: str) -> bool:
    """Files a run may leave in a folder before its marker exists (the lock, a temporary)."""
    return name == LOCK or _temporary_of(name) == MARKER


def _temporary_of(name: str) -> str | None:
    """`x.png` for `.x.png.k3j2h1.tmp` (`xpoint.io.atomic_path`'s names), else None."""
    if not (name.startswith(".") and name.endswith(".tmp")):
        return None
    stem = name[1:-4]
    base, dot, _random = stem.rpartition(".")
    return base if dot and base else None


def _real_dir_chain(root: Path, rel: str) -> bool:
    current = root
    for part in PurePosixPath(rel).parts:
        current = current / part
        try:
            if not stat.S_ISDIR(os.lstat(current).st_mode):
                return False
        except OSError:
            return False
    return True
