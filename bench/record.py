"""What every benchmark writes with ``--json``: its figures, the machine, the date and the commit.

A benchmark script ``bench/NAME.py`` that takes ``--json FILE`` writes, with :func:`write`::

    {"bench": "NAME", "command": "python bench/NAME.py ARGS", "machine": machine(), "results": ...}

and defines ``markdown(doc) -> str``: the section of ``docs/performance.md`` that shows such a
document (its figures as tables, min / median / max of the repeated runs). The committed results
live in ``bench/results/NAME.json``; ``python bench/performance.py`` renders docs/performance.md
from them, so every figure there names the machine, date and commit it was measured on.

This module is imported by the scripts as ``record`` (``bench/`` is the script's directory, the
first entry of ``sys.path``); the project itself is imported as installed, like any user's script.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import subprocess
import sys
import time
from collections.abc import Sequence
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

from formation.outputs import atomic_write_bytes

#: The repository (the parent of ``bench/``): for the commit only.
ROOT = Path(__file__).resolve().parent.parent
#: Where the committed results live.
RESULTS = ROOT / "bench" / "results"
#: The packages whose versions a figure depends on.
PACKAGES = ("numpy", "eclipse-zenoh", "rerun-sdk", "scipy", "dask")


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), or what :mod:`platform` says."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        lines = []
    for line in lines:
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return platform.processor() or "unknown CPU"


def commit() -> str:
    """The repository's commit (short), with ``+dirty`` when the tree has uncommitted changes."""
    def git(*args: str) -> str:
        done = subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True, text=True, check=False)
        return done.stdout.strip() if done.returncode == 0 else ""

    head = git("rev-parse", "--short=10", "HEAD") or "unknown"
    return head + ("+dirty" if git("status", "--porcelain", "--untracked-files=no") else "")


def _version(name: str) -> str | None:
    try:
        return version(name)
    except PackageNotFoundError:
        return None


def machine() -> dict[str, Any]:
    """The machine and software a figure was measured on, and when (local date and time)."""
    return {
        "cpu": cpu_model(),
        "arch": platform.machine(),
        "cores": os.cpu_count(),
        "kernel": platform.release(),
        "python": platform.python_version(),
        "packages": {name: _version(name) for name in PACKAGES},
        "date": time.strftime("%Y-%m-%d %H:%M %Z"),
        "commit": commit(),
    }


def command(bench: str, argv: Sequence[str] | None = None) -> str:
    """The command line that ran ``bench/BENCH.py`` (``argv``: its arguments, default this process's)."""
    return " ".join(["python", f"bench/{bench}.py", *(sys.argv[1:] if argv is None else argv)])


def write(path: str | Path, bench: str, results: Any, argv: Sequence[str] | None = None) -> Path:
    """Write the benchmark document to ``path`` atomically (a temporary file, then a rename)."""
    doc = {"bench": bench, "command": command(bench, argv), "machine": machine(), "results": results}
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(target, (json.dumps(doc, indent=2) + "\n").encode())
    return target


def spread(values: Sequence[float], fmt: str = "{:.3g}") -> str:
    """``min / median / max`` of ``values`` (n runs), formatted with ``fmt``: the distribution a
    benchmark reports, never only the best run."""
    if not values:
        return "n/a"
    lo, mid, hi = min(values), statistics.median(values), max(values)
    return f"{fmt.format(lo)} / {fmt.format(mid)} / {fmt.format(hi)} (n={len(values)})"


def provenance(doc: dict[str, Any]) -> str:
    """One line naming the machine, date and commit of a benchmark document, and its command."""
    m = doc["machine"]
    pkgs = ", ".join(f"{k} {v}" for k, v in m.get("packages", {}).items() if v)
    return (f"*Measured {m['date']} on {m['cpu']} ({m['arch']}, {m['cores']} cores, Linux {m['kernel']}), "
            f"Python {m['python']}, {pkgs}; commit `{m['commit']}`; `{doc['command']}`.*")
