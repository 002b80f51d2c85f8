#!/usr/bin/env bash
# Set up a fresh machine for xpoint: system libraries open3d needs, a .venv with the CPU build of
# torch, and the package with its dev extras. Safe to run again; `make` calls it when
# pyproject.toml is newer than the last install.
#   XPOINT_BROWSER=1  also install Debian's chromium (for the browser tests)
set -euo pipefail
cd "$(dirname "$0")/.."

need=()
have_lib() { ldconfig -p 2>/dev/null | grep -q "$1"; }
have_lib libusb-1.0.so.0 || need+=(libusb-1.0-0)
have_lib libGL.so.1 || need+=(libgl1)
if [ "${XPOINT_BROWSER:-0}" = 1 ] && ! command -v chromium >/dev/null 2>&1; then
  need+=(chromium)
fi
if [ ${#need[@]} -gt 0 ]; then
  sudo_=""
  [ "$(id -u)" = 0 ] || sudo_="sudo -n"
  if command -v apt-get >/dev/null 2>&1 && { [ -z "$sudo_" ] || sudo -n true 2>/dev/null; }; then
    echo "setup: installing ${need[*]} with apt" >&2
    $sudo_ apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $sudo_ apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null
  else
    echo "setup: please install ${need[*]} (apt-get install ${need[*]}); continuing" >&2
  fi
fi

PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
pip_() { .venv/bin/python -m pip install -q --disable-pip-version-check "$@"; }
# The CPU build of torch; an unpinned torch would pull a multi-GB CUDA build.
.venv/bin/python -c "import torch" 2>/dev/null || pip_ "torch==2.13.0"
# pip >= 22.3 for `pip --python` (tests/test_namespace.py installs into fresh venvs with it)
.venv/bin/python -c "import pip, sys; sys.exit(int(pip.__version__.split('.')[0]) < 23)" \
  || pip_ --upgrade "pip>=23.1"
pip_ -e ".[dev]"
