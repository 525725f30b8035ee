#!/usr/bin/env bash
# One-command setup: a virtual environment in .venv with the project, its dependencies and the
# test tools, and Rerun's analytics prompt disabled.
#   ./install.sh            # the emulator and its tests
#   ./install.sh --browser  # also Debian's chromium, openssl and playwright (root, apt), or fail:
#                           # what the browser and TLS tests need (CI runs them; a skip there fails)
set -euo pipefail
cd "$(dirname "$0")"
PYTHON="${PYTHON:-python3}"
"$PYTHON" - <<'PY'
import sys
if sys.version_info < (3, 11):
    sys.exit(f"install.sh: Python >= 3.11 is needed, {sys.version.split()[0]} found (set PYTHON=python3.11)")
PY
[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
# uv installs the dependencies in parallel: a fresh install takes about 15 s instead of about 55 s
# with pip. Where uv cannot be had or fails, pip does the same. Both byte-compile what they install
# (uv only when asked): where PYTHONDONTWRITEBYTECODE is set, as on CI images, nothing else would,
# and every process would compile numpy, scipy, zenoh and rerun again (about 0.5 s each).
if .venv/bin/python -m pip install --quiet "uv>=0.5,<1" \
    && .venv/bin/uv pip install --quiet --compile-bytecode --python .venv/bin/python -e ".[dev]"; then
  :
else
  echo "install.sh: uv is not available; installing with pip" >&2
  .venv/bin/python -m pip install --quiet -e ".[dev]"
fi
.venv/bin/rerun analytics disable >/dev/null
if [ "${1:-}" = "--browser" ]; then
  # what the tests that CI must not skip need beyond Python: chromium (browser review) and the
  # openssl CLI (TLS test certificates); without them this fails, so CI cannot skip them silently
  missing=()
  command -v chromium >/dev/null 2>&1 || missing+=(chromium)
  command -v openssl >/dev/null 2>&1 || missing+=(openssl)
  if [ "${#missing[@]}" -gt 0 ]; then
    if ! command -v apt-get >/dev/null 2>&1 || [ "$(id -u)" != 0 ]; then
      echo "install.sh: --browser: ${missing[*]} missing, and installing them needs root and apt-get" >&2
      exit 1
    fi
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null \
      || { echo "install.sh: --browser: apt-get could not install ${missing[*]}" >&2; exit 1; }
  fi
  .venv/bin/uv pip install --quiet --compile-bytecode --python .venv/bin/python playwright 2>/dev/null \
    || .venv/bin/python -m pip install --quiet playwright
  .venv/bin/python -c "import playwright.sync_api" \
    || { echo "install.sh: --browser: the playwright package does not import" >&2; exit 1; }
fi
info="$(.venv/bin/formation info)"
echo "installed: .venv/bin/formation (${info%%$'\n'*})"
