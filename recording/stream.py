"""Opening Rerun recording streams, the columns of a batch (time, line strips), and the ``rerun`` CLI binary.

Each writer opens its own explicit :class:`rerun.RecordingStream` (never the global one) with the
run's recording id, so several can coexist in one process (the tests): the recorder of a
distributed run, the reference recorder of ``formation simulate``.
"""

from __future__ import annotations

import importlib.util
import shutil
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
from numpy.typing import NDArray

from formation.errors import RunError
from recording.entities import APP_ID, SIM_TIME, TICK, WALL_TIME

if TYPE_CHECKING:
    import rerun as rr


class Stream(Protocol):
    """What the logs write to: a :class:`rerun.RecordingStream`, or a
    :class:`~recording.segments.SegmentedStream` (which forwards to one)."""

    def send_columns(self, *args: Any, **kwargs: Any) -> Any: ...

    def log(self, *args: Any, **kwargs: Any) -> Any: ...

    def set_time(self, *args: Any, **kwargs: Any) -> Any: ...


def open_stream(recording_id: str, path: Path, blueprint: Any | None = None,
                live_url: str | None = None) -> rr.RecordingStream:
    """A recording stream writing ``path`` (and streaming to the viewer at ``live_url`` if given).

    ``blueprint`` (a :class:`rerun.blueprint.Blueprint`) is stored as the default layout; send it
    from one process of a run only. ``live_url`` is a gRPC URL such as
    ``rerun+http://127.0.0.1:9876/proxy`` (a viewer started with ``rerun --port 9876``).
    """
    import rerun as rr

    path.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream(APP_ID, recording_id=recording_id)
    if live_url is None:
        rec.save(path, default_blueprint=blueprint)
    else:
        rec.set_sinks(rr.FileSink(str(path)), rr.GrpcSink(live_url), default_blueprint=blueprint)
    return rec


def time_columns(ticks: NDArray[np.int64], sim_time: NDArray[np.float64],
                 wall_time: NDArray[np.float64] | None = None) -> list[Any]:
    """The index columns of a batch of rows: ``tick``, ``sim_time`` (s) and optionally ``wall_time``.

    ``ticks`` (B,), ``sim_time`` (B,) seconds since the start, ``wall_time`` (B,) Unix time (s).
    """
    import rerun as rr

    # copies: Arrow wraps numpy buffers without copying and the SDK encodes them later, on its
    # own thread, so a caller reusing its buffers would otherwise change rows already sent
    cols: list[Any] = [
        rr.TimeColumn(TICK, sequence=np.array(ticks, dtype=np.int64, copy=True)),
        rr.TimeColumn(SIM_TIME, duration=np.array(sim_time, dtype=np.float64, copy=True)),
    ]
    if wall_time is not None:
        cols.append(rr.TimeColumn(WALL_TIME, timestamp=np.array(wall_time, dtype=np.float64, copy=True)))
    return cols


def line_strips(points: NDArray[np.floating[Any]], lengths: NDArray[np.int64], d: int) -> Any:
    """The Arrow array of a batch of line strips (``rerun.components.LineStrip2D``/``3D``), for
    ``LineStrips2D.columns(strips=...)``: strip ``s`` is the next ``lengths[s]`` of ``points``
    (P, d) world units. Built in one go: the SDK's own conversion walks the strips in Python,
    about 50x slower for the recorder's batches of hundreds of strips. A copy (see :func:`time_columns`).
    """
    import pyarrow as pa
    import rerun as rr

    batch = rr.components.LineStrip2DBatch if d == 2 else rr.components.LineStrip3DBatch
    dtype = batch._ARROW_DATATYPE
    flat = np.array(points, dtype=np.float32, copy=True).reshape(-1)
    values = pa.FixedSizeListArray.from_arrays(pa.array(flat), type=dtype.value_type)
    offsets = np.zeros(lengths.size + 1, dtype=np.int32)
    np.cumsum(lengths, out=offsets[1:])
    return pa.ListArray.from_arrays(pa.array(offsets), values, type=dtype)


def set_time(rec: Stream, tick: int, sim_time: float, wall_time: float | None = None) -> None:
    """Set the stream's current time for row-wise ``log`` calls (text log, static-free events)."""
    rec.set_time(TICK, sequence=int(tick))
    rec.set_time(SIM_TIME, duration=float(sim_time))
    if wall_time is not None:
        rec.set_time(WALL_TIME, timestamp=float(wall_time))


def rerun_executable() -> Path:
    """The ``rerun`` CLI binary that ships with rerun-sdk (used for merge, verify and the viewer).

    Looked up in the ``rerun_cli`` package, then next to the Python interpreter, then on PATH;
    :class:`~formation.errors.RunError` if none exists.
    """
    spec = importlib.util.find_spec("rerun_cli")
    candidates: list[Path] = []
    if spec is not None and spec.origin is not None:
        candidates.append(Path(spec.origin).parent / "rerun")
    candidates.append(Path(sys.executable).parent / "rerun")
    found = shutil.which("rerun")
    if found is not None:
        candidates.append(Path(found))
    for c in candidates:
        if c.is_file():
            return c
    raise RunError("the rerun CLI was not found (install rerun-sdk into this Python environment)")
