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
# uv installs the dependencies in parallel and does not byte-compile them: a fresh install takes
# about 15 s instead of about 55 s with pip. Where uv cannot be had or fails, pip does the same.
if .venv/bin/python -m pip install --quiet "uv>=0.5,<1" \
    && .venv/bin/uv pip install --quiet --python .venv/bin/python -e ".[dev]"; then
  :
else
  echo "install.sh: uv is not available; installing with pip" >&2
  .venv/bin/python -m pip install --quiet -e ".[dev]"
fi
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
  .venv/bin/uv pip install --quiet --python .venv/bin/python playwright 2>/dev/null \
    || .venv/bin/python -m pip install --quiet playwright
fi
info="$(.venv/bin/formation info)"
echo "installed: .venv/bin/formation (${info%%$'\n'*})"
