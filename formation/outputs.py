"""The output contract shared by every backend: ``summary.json`` and ``trajectory.npz``.

Files are written to a temporary name in the output directory and renamed into place, so a
reader (or an interrupted run) never sees a half-written file. :func:`atomic_output` is the
project's one implementation of that; every writer of an output file (figures, recordings, the
sweep report) goes through it.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import tempfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from formation.errors import UsageError

SUMMARY = "summary.json"
TRAJECTORY = "trajectory.npz"
SPEC_COPY = "spec.toml"
#: Output files are ordinary readable files (mkstemp creates them 0600).
FILE_MODE = 0o644


def prepare_out_dir(path: str | Path) -> Path:
    """Create the output directory (and parents); a path that is a file is a usage error."""
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out: {out} exists and is not a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise UsageError(f"--out: cannot create {out}: {err.strerror}") from None
    return out


def _clean(value: Any) -> Any:
    """JSON-safe copy: non-finite floats become null (strict JSON has no NaN)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    return value


@contextlib.contextmanager
def atomic_output(path: str | Path, suffix: str = "") -> Iterator[Path]:
    """A fresh temporary file next to ``path`` (created empty, hidden, ending in ``suffix``) for the
    block to write; when the block ends it becomes ``path`` (mode 0644, one rename), and when the
    block raises (interrupts included) it is removed and ``path`` is left as it was."""
    path = Path(path)
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        os.chmod(tmp, FILE_MODE)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through :func:`atomic_output`."""
    with atomic_output(path) as tmp:
        tmp.write_bytes(data)


def write_summary(out: Path, summary: Mapping[str, Any]) -> Path:
    """Write ``summary.json`` (pretty, strict JSON)."""
    path = out / SUMMARY
    atomic_write_bytes(path, (json.dumps(_clean(summary), indent=2, allow_nan=False) + "\n").encode())
    return path


def write_trajectory(out: Path, t: NDArray[np.float64], p: NDArray[np.float64], ids: NDArray[np.int64],
                     state: dict[str, NDArray[np.float64]] | None = None) -> Path:
    """Write ``trajectory.npz`` with ``t`` (T,), ``p`` (T, n, d) and ``ids`` (n,), and the robot's
    state beyond position under its name (``state``: e.g. ``heading`` (T, n) rad for the unicycle,
    ``velocity`` (T, n, d) m/s for the double integrator; nothing for the single integrator)."""
    path = out / TRAJECTORY
    with atomic_output(path, suffix=".npz") as tmp:
        arrays: dict[str, Any] = {"t": t, "p": p, "ids": ids, **(state or {})}
        save_npz(tmp, arrays)
    return path


#: Bytes per write of an array's data in :func:`save_npz`.
NPZ_CHUNK = 1 << 20


def save_npz(path: Path, arrays: dict[str, NDArray[Any]]) -> None:
    """``np.savez(path, **arrays)``, the same file (uncompressed ``.npz``, one ``.npy`` per array,
    ``np.load`` reads it), but written from the arrays' own memory in 1 MiB slices.

    ``np.savez`` copies each array through 16 MiB temporaries. The coordinator checkpoints its
    growing trajectory every 2 s, and after the first such temporary glibc keeps serving them from
    its heap: in a 30-minute real-time run (``bench/soak.py``) that left 16 MB of resident memory
    behind. Here nothing is copied (a non-contiguous array is made contiguous first).
    """
    import zipfile

    from numpy.lib import format as npy

    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as archive:
        for name, value in arrays.items():
            a = np.ascontiguousarray(value)
            if a.dtype.hasobject:
                raise ValueError(f"save_npz: array {name!r} holds Python objects")
            with archive.open(f"{name}.npy", "w", force_zip64=True) as member:
                npy.write_array_header_1_0(member, npy.header_data_from_array_1_0(a))
                data = a.reshape(-1).data.cast("B")
                for start in range(0, len(data), NPZ_CHUNK):
                    member.write(data[start:start + NPZ_CHUNK])


def write_spec_copy(out: Path, spec_path: str | Path) -> Path:
    """Copy the spec file into the output directory as ``spec.toml``, so the directory is
    self-contained (``formation plot DIR`` reads it back).

    A control law given as a ``.py`` file relative to the spec (``law = "laws/mine.py:Mine"``,
    inside the spec's directory) is copied to the same relative place, so the copy still loads.
    """
    source = Path(spec_path)
    data = source.read_bytes()
    law_file = _relative_law_file(data)
    if law_file is not None and (source.parent / law_file).is_file():
        target = out / law_file
        target.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(target, (source.parent / law_file).read_bytes())
    path = out / SPEC_COPY
    atomic_write_bytes(path, data)
    return path


def _relative_law_file(spec_text: bytes) -> Path | None:
    """The relative ``.py`` path of ``[control] law`` in a spec's text, if it stays inside the
    spec's directory (no ``..``, not absolute)."""
    import tomllib

    if b".py" not in spec_text:  # no law file named (a 1000-agent spec parses in 0.2 s: skip it)
        return None
    try:
        law = tomllib.loads(spec_text.decode("utf-8")).get("control", {}).get("law")
    except (UnicodeDecodeError, tomllib.TOMLDecodeError, AttributeError):
        return None
    if not isinstance(law, str) or ":" not in law:
        return None
    module = Path(law.rpartition(":")[0])
    if module.suffix != ".py" or module.is_absolute() or ".." in module.parts:
        return None
    return module


def read_summary(out: str | Path) -> dict[str, Any]:
    """Load ``summary.json`` from an output directory."""
    data: dict[str, Any] = json.loads((Path(out) / SUMMARY).read_text())
    return data
