#!/usr/bin/env bash
# One-command setup: a virtual environment in .venv with the project, its dependencies and the
# test tools, and Rerun's analytics prompt disabled.
#   ./install.sh            # the emulator and its tests
#   ./install.sh --browser  # also Debian's chromium + playwright for the browser review test (root, apt)
set -euo pipefail
cd "$(dirname "$0")"
PYTHON="${PYTHON:-python3}"
"$PYTHON" - <<'PY'
import sys
if sys.version_info < (3, 11):
    sys.exit(f"install.sh: Python >= 3.11 is needed, {sys.version.split()[0]} found (set PYTHON=python3.11)")
PY
[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
.venv/bin/python -m pip install --quiet --upgrade pip
.venv/bin/python -m pip install --quiet -e ".[dev]"
.venv/bin/rerun analytics disable >/dev/null
if [ "${1:-}" = "--browser" ]; then
  if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
    if ! command -v chromium >/dev/null 2>&1; then
      apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null \
        || echo "install.sh: chromium could not be installed; the browser test will be skipped" >&2
    fi
  else
    echo "install.sh: --browser needs root and apt-get; the browser test will be skipped" >&2
  fi
  .venv/bin/python -m pip install --quiet playwright
fi
echo "installed: .venv/bin/formation ($(.venv/bin/formation --help >/dev/null && echo ok); $(.venv/bin/formation info | head -1))"
