"""The append-only trajectory of a run in progress: ``trajectory.stream``.

A distributed run's coordinator appends its kept rows to this file as it goes (a chunk every
fraction of a second), instead of holding the whole trajectory in memory and rewriting it. A
crash leaves the file readable up to its last complete chunk; at the end of the run (or, after a
crash, by :func:`salvage`) it becomes ``trajectory.npz``, the same file as ever, and is removed.

Layout (little-endian):

* a header: :data:`MAGIC`, a ``uint32`` length, then that many bytes of JSON:
  ``{"ids": [...], "arrays": [[name, [per-row shape...]], ...]}`` -- the arrays of
  ``trajectory.npz`` other than ``ids``, in order (``t`` with shape ``[]``, ``p`` ``[n, d]``, a
  robot state such as ``heading`` ``[n]``), every value float64;
* chunks: ``b"ROWS"``, ``uint32`` rows ``m``, ``uint32`` CRC-32 of the data, then the data: ``m``
  rows, each the arrays' values of that row one after the other (row-major).

A chunk that is cut short or whose CRC does not match ends the readable part: it and anything
after it are ignored (the process died while writing it).
"""

from __future__ import annotations

import json
import os
import struct
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from formation.outputs import TRAJECTORY, atomic_output

STREAM = "trajectory.stream"
MAGIC = b"FORMATION-TRAJECTORY-STREAM-1\n"
_CHUNK = struct.Struct("<4sII")
_CHUNK_TAG = b"ROWS"
#: Rows per piece when the file is turned into ``trajectory.npz`` (bounds that step's memory).
READ_ROWS = 4096

FloatArray = NDArray[np.float64]


class StreamWriter:
    """Appends chunks of rows to ``path`` (created, with its header, on construction).

    ``ids`` (n,) are the agents' ids; ``shapes`` the per-row shape of each array, in the order of
    :meth:`append`'s arguments. Every :meth:`append` is one ``write`` of a whole chunk to a file
    opened for appending: what a killed process leaves is whole chunks and at most one cut-short
    one.
    """

    def __init__(self, path: Path, ids: NDArray[Any], shapes: dict[str, tuple[int, ...]]) -> None:
        self.path = path
        self.names = list(shapes)
        self.shapes = shapes
        header = json.dumps({"ids": [int(i) for i in ids], "arrays": [[k, list(v)] for k, v in shapes.items()]})
        data = header.encode()
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_APPEND, 0o644)
        os.write(self._fd, MAGIC + struct.pack("<I", len(data)) + data)
        self.rows = 0

    def append(self, arrays: dict[str, FloatArray]) -> None:
        """Append one chunk: ``arrays[name]`` of shape (m, *shape) for every name (m may be 0)."""
        m = int(arrays[self.names[0]].shape[0])
        if m == 0:
            return
        flat = np.concatenate([np.asarray(arrays[k], dtype="<f8").reshape(m, -1) for k in self.names], axis=1)
        data = np.ascontiguousarray(flat).tobytes()
        os.write(self._fd, _CHUNK.pack(_CHUNK_TAG, m, zlib.crc32(data)) + data)
        self.rows += m

    def close(self) -> None:
        os.close(self._fd)


def _header(f: Any) -> tuple[NDArray[np.int64], dict[str, tuple[int, ...]], int]:
    """``(ids, shapes, offset of the first chunk)``; ValueError when ``f`` is no stream file."""
    if f.read(len(MAGIC)) != MAGIC:
        raise ValueError("not a trajectory stream (bad magic)")
    raw = f.read(4)
    if len(raw) != 4:
        raise ValueError("trajectory stream header cut short")
    (length,) = struct.unpack("<I", raw)
    text = f.read(length)
    if len(text) != length:
        raise ValueError("trajectory stream header cut short")
    doc = json.loads(text)
    shapes = {str(name): tuple(int(x) for x in shape) for name, shape in doc["arrays"]}
    return np.array(doc["ids"], dtype=np.int64), shapes, len(MAGIC) + 4 + length


def _chunks(f: Any, row_floats: int) -> Iterator[FloatArray]:
    """The complete, intact chunks from the current position, each (m, ``row_floats``)."""
    while True:
        head = f.read(_CHUNK.size)
        if len(head) != _CHUNK.size:
            return
        tag, m, crc = _CHUNK.unpack(head)
        if tag != _CHUNK_TAG:
            return
        data = f.read(8 * m * row_floats)
        if len(data) != 8 * m * row_floats or zlib.crc32(data) != crc:
            return
        yield np.frombuffer(data, dtype="<f8").reshape(m, row_floats)


def _row_floats(shapes: dict[str, tuple[int, ...]]) -> list[int]:
    return [int(np.prod(s, dtype=np.int64)) for s in shapes.values()]


def count_rows(path: Path) -> int:
    """How many rows ``path`` holds in complete chunks (0 for a file whose header is not all there)."""
    try:
        with open(path, "rb") as f:
            _ids, shapes, _ = _header(f)
            return sum(c.shape[0] for c in _chunks(f, sum(_row_floats(shapes))))
    except (OSError, ValueError):
        return 0


def read_stream(path: Path) -> dict[str, NDArray[Any]]:
    """Every complete row of ``path`` as ``trajectory.npz``'s arrays: ``ids`` (n,), then each
    array (m, *shape) (``t`` (m,) s, ``p`` (m, n, d) m, ...). In memory: for tests and small runs;
    :func:`to_npz` turns a long run's file into ``trajectory.npz`` in bounded memory."""
    with open(path, "rb") as f:
        ids, shapes, _ = _header(f)
        widths = _row_floats(shapes)
        rows = list(_chunks(f, sum(widths)))
    flat = np.concatenate(rows) if rows else np.zeros((0, sum(widths)))
    out: dict[str, NDArray[Any]] = {}
    start = 0
    for (name, shape), w in zip(shapes.items(), widths, strict=True):
        out[name] = np.ascontiguousarray(flat[:, start:start + w]).reshape(-1, *shape)
        start += w
    order = list(shapes)
    return {**{k: out[k] for k in order[:2]}, "ids": ids, **{k: out[k] for k in order[2:]}}


def to_npz(stream: Path, npz: Path) -> int:
    """Write ``npz`` (atomically) from the complete rows of ``stream``: the same file as
    :func:`formation.outputs.write_trajectory` of those rows (``t``, ``p``, ``ids``, then the
    state arrays), reading ``stream`` once per array in pieces of :data:`READ_ROWS` rows, so the
    memory used does not grow with the run. Returns the number of rows."""
    import zipfile

    from numpy.lib import format as npy

    with open(stream, "rb") as f:
        ids, shapes, first = _header(f)
        widths = _row_floats(shapes)
        total = sum(c.shape[0] for c in _chunks(f, sum(widths)))
    names = list(shapes)
    members: list[tuple[str, tuple[int, ...], int, int]] = []  # (name, full shape, column start, width)
    start = 0
    for name, w in zip(names, widths, strict=True):
        members.append((name, (total, *shapes[name]), start, w))
        start += w
    order = [members[0], members[1], ("ids", ids.shape, -1, 0), *members[2:]]
    with atomic_output(npz, suffix=".npz") as tmp, \
            zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as archive:
        for name, shape, col, w in order:
            with archive.open(f"{name}.npy", "w", force_zip64=True) as member:
                if col < 0:
                    npy.write_array_header_1_0(member, npy.header_data_from_array_1_0(ids))
                    member.write(ids.tobytes())
                    continue
                npy.write_array_header_1_0(member, {"descr": npy.dtype_to_descr(np.dtype(np.float64)),
                                                    "fortran_order": False, "shape": shape})
                left = total
                with open(stream, "rb") as f:
                    f.seek(first)
                    for chunk in _chunks(f, sum(widths)):
                        if left <= 0:
                            break
                        part = chunk[: left, col:col + w]
                        member.write(np.ascontiguousarray(part, dtype=np.float64).tobytes())
                        left -= part.shape[0]
    return total


def salvage(out: Path) -> int | None:
    """After a run whose coordinator died: ``out/trajectory.npz`` from ``out/trajectory.stream``
    (its complete rows), and the stream removed. None when there is no stream (nothing to do),
    else the number of rows. A stream with no complete row leaves ``trajectory.npz`` as it is
    (the coordinator writes tick 0 there before the run starts)."""
    stream = out / STREAM
    if not stream.is_file():
        return None
    rows = count_rows(stream)
    if rows > 0:
        to_npz(stream, out / TRAJECTORY)
    stream.unlink(missing_ok=True)
    return rows
