"""The per-tick hot path compiled to C with mypyc: an overlay used only when built from these very sources.

A 20-agent lockstep run is CPU-bound: 22 processes share the cores, and each agent's Python work
per tick (decoding, the sensor, the law, encoding, the bookkeeping) runs with cold caches. mypyc
(part of mypy) compiles the type-annotated modules of :data:`MODULES` to C extensions with the
same semantics; the code of one extension is shared by every process that loads it. Interleaved
on the 2-core EPYC VM this cut a 20-agent lockstep run's CPU per tick by about a sixth (docs/distributed.md,
Performance).

The pure-Python modules stay the source of truth, and they are what runs unless an overlay built
from exactly the current sources is present:

* :func:`build` (``formation native build``; ``install.sh`` runs it) compiles a copy
  of the packages of :data:`PACKAGES` in a temporary directory and moves the extensions into
  :data:`OVERLAY`, with a manifest holding the fingerprint of the sources they were built from.
  The source tree never gets a ``.so`` beside a ``.py`` (which would shadow later edits).
* Each package of :data:`PACKAGES` calls :func:`package_path` in its ``__init__``: while the
  overlay is *fresh* (same fingerprint, same interpreter), the overlay's directory of that
  package comes first on the package's ``__path__``, so its compiled modules are imported; its
  other modules come from the sources as before. After any edit of a source file of these
  packages the overlay is stale and everything is pure Python again until the next build.
* ``FORMATION_NATIVE=0`` turns the overlay off (for a comparison, or to debug in Python);
  ``FORMATION_NATIVE=1`` requires it (an error names what is missing). Unset: used when fresh.

Compiled and pure code compute the same floating-point operations in the same order (C doubles,
no fused multiply-add on the x86-64 baseline), so lockstep runs equal ``formation simulate`` bit
for bit either way (``tests/test_native.py`` runs both).

This module imports only the standard library, and little of it until :func:`build` (it runs inside
``formation/__init__``, in every process).
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

#: The compiled modules: the agent's and the coordinator's per-tick path.
MODULES = ("protocol.codec", "protocol.agent", "protocol.coordinator", "protocol.samples", "protocol.outage",
           "protocol.telemetry", "formation.sensing", "formation.control", "formation.kinematics",
           "agents.controller")
#: The packages whose sources the fingerprint covers (the compiled modules' own and what they use).
PACKAGES = ("formation", "protocol", "agents")
#: Where the packages live (the parent of ``formation/``).
ROOT = Path(__file__).resolve().parent.parent
#: The overlay of this interpreter (``cpython-311``: extensions are per Python version).
OVERLAY = ROOT / "build" / "native" / sys.implementation.cache_tag
MANIFEST = "manifest.json"
ENV = "FORMATION_NATIVE"
#: mypyc's name for the shared library of the compiled modules (a top-level module in the overlay).
GROUP = "formation_native"

Reason = Literal["native", "disabled", "not built", "stale", "other interpreter", "bad setting", "required"]


@dataclass(frozen=True)
class Status:
    """Whether the compiled overlay is in use (``active``) and why (``reason``, ``detail``: one line).
    ``error``: the setting of :data:`ENV` cannot be honoured (the CLI stops with ``detail``)."""

    active: bool
    reason: Reason
    detail: str
    error: bool = False


def fingerprint(root: Path = ROOT) -> str:
    """SHA-256 over the relative paths and bytes of every ``.py`` file of :data:`PACKAGES` under ``root``."""
    digest = hashlib.sha256()
    for package in PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            digest.update(path.relative_to(root).as_posix().encode() + b"\0")
            digest.update(path.read_bytes() + b"\0")
    return digest.hexdigest()


def _interpreter() -> str:
    return f"{sys.implementation.cache_tag} {sys.version.split()[0]} {sys.platform}"


def _probe() -> Status:
    setting = os.environ.get(ENV, "")
    if setting not in ("", "0", "1"):
        return Status(False, "bad setting", f"{ENV}={setting!r}: expected 0 (pure Python), 1 (compiled, required) "
                                            "or unset (compiled when built from these sources)", error=True)
    if setting == "0":
        return Status(False, "disabled", f"{ENV}=0")
    try:
        manifest = json.loads((OVERLAY / MANIFEST).read_text())
    except (OSError, ValueError):
        status = Status(False, "not built", f"no compiled overlay in {OVERLAY} (formation native build)")
    else:
        if manifest.get("interpreter") != _interpreter():
            status = Status(False, "other interpreter", f"built for {manifest.get('interpreter')!r}, "
                                                        f"running {_interpreter()!r}")
        elif manifest.get("fingerprint") != fingerprint():
            status = Status(False, "stale", "the sources changed since the build (formation native build)")
        else:
            status = Status(True, "native", f"{len(manifest.get('modules', []))} modules compiled in {OVERLAY}")
    if setting == "1" and not status.active:
        return Status(False, "required", f"{ENV}=1 but the compiled overlay is unusable: {status.detail}", error=True)
    return status


_status: Status | None = None


def status() -> Status:
    """The overlay's status in this process (decided once, at the first import of a package; never
    raises: ``formation``'s CLI reports an :attr:`Status.error`)."""
    global _status
    if _status is None:
        _status = _probe()
    return _status


def package_path(package: str, path: list[str]) -> list[str]:
    """The ``__path__`` of ``package``: ``path`` with the overlay's directory first when it is in use."""
    if not status().active:
        return path
    if str(OVERLAY) not in sys.path:
        sys.path.append(str(OVERLAY))  # (the compiled modules' shared library is a top-level module)
    return [str(OVERLAY / package), *path]


def build() -> Status:
    """Compile :data:`MODULES` from a copy of the sources into :data:`OVERLAY` (replacing it).

    Needs mypy (mypyc), setuptools, a C compiler and the Python headers. Raises
    ``RuntimeError`` with the compiler's last lines when the build fails (the old overlay, if
    any, is then removed: it no longer matches the sources)."""
    import shutil
    import subprocess
    import tempfile

    with tempfile.TemporaryDirectory(prefix="formation-native-") as tmp:
        work = Path(tmp)
        for package in PACKAGES:
            shutil.copytree(ROOT / package, work / package, ignore=shutil.ignore_patterns("__pycache__", "*.so"))
        sources = [m.replace(".", "/") + ".py" for m in MODULES]
        (work / "mypy.ini").write_text(
            f"[mypy]\npython_version = {sys.version_info[0]}.{sys.version_info[1]}\nignore_missing_imports = True\n"
            "follow_imports = silent\n")
        (work / "setup.py").write_text(
            "from setuptools import setup\nfrom mypyc.build import mypycify\n"
            f"setup(name={GROUP!r}, ext_modules=mypycify(['--config-file', 'mypy.ini', *{sources!r}], "
            f"opt_level='3', multi_file=True, group_name={GROUP!r}))\n")
        command = [sys.executable, "setup.py", "build_ext", "--inplace", "-j", str(os.cpu_count() or 1)]
        done = subprocess.run(command, cwd=work, capture_output=True, text=True, env={**os.environ, ENV: "0"})
        shutil.rmtree(OVERLAY, ignore_errors=True)
        if done.returncode != 0:
            tail = " | ".join((done.stdout + done.stderr).strip().splitlines()[-6:])
            raise RuntimeError(f"the mypyc build failed (exit {done.returncode}): {tail}")
        staging = OVERLAY.with_name(OVERLAY.name + ".new")
        shutil.rmtree(staging, ignore_errors=True)
        for ext in [*work.glob("*.so"), *(e for p in PACKAGES for e in (work / p).rglob("*.so"))]:
            target = staging / ext.relative_to(work)
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ext, target)
        manifest = {"fingerprint": fingerprint(work), "interpreter": _interpreter(), "modules": list(MODULES)}
        (staging / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
        os.replace(staging, OVERLAY)  # (the manifest comes with the extensions, in one rename)
    return _probe()
