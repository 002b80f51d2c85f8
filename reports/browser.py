"""Open a page in Debian's headless Chromium: did every viewer draw, did anything go wrong?

    check = check_page(Path("out/explanation.html"))
    check.drawn            # [2048, 512, ...]: data-drawn-points of every viewer canvas
    check.console_errors   # [] when the page ran cleanly
    screenshot(Path("out/explanation.html"), Path("shot.png"), size=(1280, 2400))

Chromium runs with a fresh profile, no network services, and a virtual-time budget so the page's
scripts finish before the DOM is dumped. Errors are caught twice: the page's own script writes
`window.onerror`, unhandled rejections and `console.error` calls into `#xp-errors` (seen in the
dumped DOM), and Chromium's log on stderr is scanned for uncaught exceptions (which also catches
errors in scripts that run before the viewer's hook) and for console lines logged at error level.
Debian's Chromium 13x+ headless logs every console message as `INFO:CONSOLE`, whatever its level,
so `console.error` calls are seen through the page hook only. No browser is ever downloaded: a
missing Chromium is a clear error.
"""

from __future__ import annotations

import html
import os
import re
import shutil
import subprocess
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

from xpoint.errors import XPointError

CHROMIUM_CANDIDATES = ("/usr/bin/chromium", "/usr/bin/chromium-browser")
"""Where Debian (and Ubuntu) put Chromium; `XPOINT_CHROMIUM` overrides."""

BASE_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-quic",
    "--disable-extensions",
    "--disable-dev-shm-usage",
    "--hide-scrollbars",
    "--mute-audio",
    "--no-default-browser-check",
)

_CANVAS = re.compile(r"<canvas\b[^>]*>", re.IGNORECASE)
_DRAWN = re.compile(r'data-drawn-points="(\d+)"')
_TITLE = re.compile(r"<title>(.*?)</title>", re.IGNORECASE | re.DOTALL)
_ERRORS = re.compile(r'<pre\b[^>]*id="xp-errors"[^>]*>(.*?)</pre>', re.IGNORECASE | re.DOTALL)


class BrowserError(XPointError):
    """Chromium is missing, failed to start, or timed out."""


@dataclass
class PageCheck:
    """What a page did in the browser.

    drawn: data-drawn-points of each viewer canvas, in document order (-1: never drew).
    console_errors: error messages from the page (its #xp-errors box and Chromium's log).
    title: the page's <title>.
    """

    drawn: list[int] = field(default_factory=list)
    console_errors: list[str] = field(default_factory=list)
    title: str = ""


def find_chromium() -> Path | None:
    """The Chromium executable (`XPOINT_CHROMIUM`, then the Debian paths, then PATH), or None."""
    env = os.environ.get("XPOINT_CHROMIUM")
    candidates = [env] if env else []
    candidates += list(CHROMIUM_CANDIDATES)
    for name in ("chromium", "chromium-browser"):
        found = shutil.which(name)
        if found:
            candidates.append(found)
    for cand in candidates:
        if cand and Path(cand).is_file() and os.access(cand, os.X_OK):
            return Path(cand)
    return None


def _run(args: list[str], timeout: float) -> subprocess.CompletedProcess[str]:
    exe = find_chromium()
    if exe is None:
        raise BrowserError(
            "Chromium not found (install Debian's `chromium`, or set "
            "XPOINT_CHROMIUM); xpoint never downloads a browser"
        )
    with tempfile.TemporaryDirectory(prefix="xpoint-chromium-") as profile:
        cmd = [str(exe), *BASE_FLAGS, f"--user-data-dir={profile}", *args]
        try:
            return subprocess.run(
                cmd,
                capture_output=True,
                text=True,
                timeout=timeout,
                errors="replace",
                env={**os.environ, "HOME": profile},
            )
        except subprocess.TimeoutExpired:
            raise BrowserError(
                f"Chromium did not finish within {timeout:g} s ({' '.join(args[-1:])})"
            ) from None


def _url(path: Path) -> str:
    path = Path(path).resolve()
    if not path.is_file():
        raise BrowserError(f"{path}: no such page")
    return path.as_uri()


def console_errors_from_log(log: str) -> list[str]:
    """Uncaught exceptions and error-level console lines in Chromium's stderr log (both the
    `ERROR:CONSOLE(12)` and the `INFO:CONSOLE:12` line formats)."""
    errors = []
    for line in log.splitlines():
        if ":ERROR:" in line and "CONSOLE" in line:
            errors.append(line.strip())
        elif "Uncaught" in line and ("CONSOLE" in line or "console" in line):
            errors.append(line.strip())
    return errors


def parse_dom(dom: str) -> PageCheck:
    """The viewer canvases' drawn counts, the #xp-errors text and the title of a dumped DOM."""
    drawn = []
    for tag in _CANVAS.findall(dom):
        m = _DRAWN.search(tag)
        drawn.append(int(m.group(1)) if m else -1)
    title = _TITLE.search(dom)
    box = _ERRORS.search(dom)
    errors = (
        [line for line in html.unescape(box.group(1)).splitlines() if line.strip()] if box else []
    )
    return PageCheck(
        drawn=drawn,
        console_errors=errors,
        title=html.unescape(title.group(1)).strip() if title else "",
    )


def check_page(
    path: str | os.PathLike[str], timeout: float = 30.0, budget_ms: int = 5000
) -> PageCheck:
    """Load `path` in headless Chromium and report what its viewers drew and any errors.

    Args:
        path: an HTML file.
        timeout: seconds before Chromium is given up on (BrowserError).
        budget_ms: the virtual-time budget the page's scripts get before the DOM is dumped.
    """
    url = _url(Path(path))
    proc = _run(
        [
            "--enable-logging=stderr",
            "--v=0",
            "--window-size=1280,1600",
            f"--virtual-time-budget={budget_ms}",
            "--dump-dom",
            url,
        ],
        timeout,
    )
    if proc.returncode != 0 and not proc.stdout.strip():
        raise BrowserError(
            f"Chromium failed on {path} (exit {proc.returncode}): {_last_line(proc.stderr)}"
        )
    check = parse_dom(proc.stdout)
    check.console_errors += console_errors_from_log(proc.stderr)
    return check


def screenshot(
    path: str | os.PathLike[str],
    png_path: str | os.PathLike[str],
    size: tuple[int, int] = (1280, 2000),
    timeout: float = 30.0,
    budget_ms: int = 5000,
) -> Path:
    """Save a PNG screenshot of the page at `size` (width, height) in CSS pixels."""
    url = _url(Path(path))
    out = Path(png_path).resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    proc = _run(
        [
            f"--window-size={size[0]},{size[1]}",
            f"--virtual-time-budget={budget_ms}",
            f"--screenshot={out}",
            url,
        ],
        timeout,
    )
    if not out.is_file():
        raise BrowserError(
            f"Chromium wrote no screenshot of {path} (exit {proc.returncode}): "
            f"{_last_line(proc.stderr)}"
        )
    return out


def _last_line(text: str) -> str:
    lines = [line for line in text.strip().splitlines() if line.strip()]
    return lines[-1] if lines else "no output"
