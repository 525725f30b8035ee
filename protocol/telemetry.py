"""Batched telemetry for the recorder: each agent's own-frame view, and the coordinator's world truth.

* **Agent telemetry** (``agent/<i>/telemetry``): for every tick the agent computed, the readings
  ``z_ij`` (k, d) exactly as its control law used them (its own frame: noise, delay and held
  readings visible), which of them were delivered fresh, its command ``u_i`` (d,), its running
  counts of lost and stale readings, the truth's latency (ms, NaN in lockstep) and the wall time
  of the sampling instant.
* **World truth** (``world``): for every tick the true positions of all agents (n, d), under a
  robot model with state beyond position that state (n, S: headings, velocities), and the wall
  time at which the coordinator computed them, plus the agents frozen so far.

The recorder (``formation recorder``) is the only reader. Rows are collected in preallocated
numpy arrays and sent as one message every :data:`BATCH_TICKS` rows or :data:`BATCH_S` seconds
after a batch's first row, whichever comes first, so that a lockstep tick pays a few array
writes, not a message. The columns travel as raw little-endian bytes in a msgpack map with a
header (``v``, ``t``, ``n`` rows, the shape fields, ``seq``: the batch number from 0, so a
receiver sees a batch that never arrived as a gap).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np
from numpy.typing import NDArray

from formation.spec import MODES, Mode
from protocol.codec import MAX_AGENT_ID, SCHEMA_VERSION, VALUE_LIMIT, MessageError

#: Most rows per message.
BATCH_TICKS = 256
#: A batch is sent at most this long (s) after its first row.
BATCH_S = 0.1
#: Largest batch payload accepted (bytes).
MAX_BATCH_PAYLOAD = 16 * 1024 * 1024
#: Most rows one batch may declare.
MAX_ROWS = 100_000

FloatArray = NDArray[np.float64]
Shape = tuple[int, ...]


class _Rows:
    """Preallocated columns of one kind of batch; ``columns`` maps a name to (dtype, row shape)."""

    def __init__(self, kind: str, header: Mapping[str, Any], columns: Mapping[str, tuple[str, Shape]],
                 batch_ticks: int, batch_s: float) -> None:
        self.kind, self.header = kind, dict(header)
        self.batch_ticks, self.batch_s = batch_ticks, batch_s
        self.arrays = {name: np.zeros((batch_ticks, *shape), dtype=dtype) for name, (dtype, shape) in columns.items()}
        self.count = 0
        self.first = math.inf
        self.batches = 0  # batches handed out

    def _row(self, now: float) -> int:
        c = self.count
        if c == 0:
            self.first = now
        self.count = c + 1
        return c

    def _due(self, now: float) -> bytes | None:
        if self.count == self.batch_ticks or now - self.first >= self.batch_s:
            return self.flush()
        return None

    def flush(self, extra: Mapping[str, Any] | None = None) -> bytes | None:
        """The pending rows as one payload (None when there are none)."""
        c = self.count
        if not c:
            return None
        body: dict[str, Any] = {"v": SCHEMA_VERSION, "t": self.kind, "n": c, "seq": self.batches, **self.header,
                                **(extra or {})}
        for name, array in self.arrays.items():
            body[name] = array[:c].tobytes()
        self.count = 0
        self.first = math.inf
        self.batches += 1
        data: bytes = msgpack.packb(body, use_bin_type=True)
        return data


class TelemetryBuffer(_Rows):
    """One agent's rows (``k`` neighbours, ``d`` dims); ``wall_offset`` turns monotonic times into wall time."""

    def __init__(self, agent_id: int, k: int, d: int, wall_offset: float, batch_ticks: int = BATCH_TICKS,
                 batch_s: float = BATCH_S) -> None:
        super().__init__("telemetry", {"i": agent_id, "k": k, "d": d}, agent_columns(k, d), batch_ticks, batch_s)
        self.wall_offset = wall_offset
        a = self.arrays
        self._ticks, self._z, self._dl, self._u = a["ticks"], a["z"], a["dl"], a["u"]
        self._lost, self._stale, self._lat, self._wall = a["lost"], a["stale"], a["lat"], a["wall"]

    def add(self, tick: int, z: Sequence[Sequence[float]], delivered: Sequence[bool], u: Sequence[float],
            now: float, lost: int = 0, stale: int = 0, latency_ms: float = math.nan) -> bytes | None:
        """Add tick ``tick``'s row; returns a batch payload when one is due, else None."""
        c = self._row(now)
        self._ticks[c] = tick
        self._z[c] = z
        self._dl[c] = delivered
        self._u[c] = u
        self._lost[c] = lost
        self._stale[c] = stale
        self._lat[c] = latency_ms
        self._wall[c] = now + self.wall_offset
        return self._due(now)


class WorldBuffer(_Rows):
    """The coordinator's rows of world truth (``n`` agents, ``d`` dims, ``state`` floats of state
    beyond position per agent: column ``s`` and header ``ns`` only when ``state`` > 0)."""

    def __init__(self, n: int, d: int, wall_offset: float, mode: Mode = "lockstep", batch_ticks: int = BATCH_TICKS,
                 batch_s: float = BATCH_S, state: int = 0) -> None:
        header: dict[str, Any] = {"na": n, "d": d, "m": mode}
        if state:
            header["ns"] = state
        super().__init__("world", header, world_columns(n, d, state), batch_ticks, batch_s)
        self.wall_offset = wall_offset
        a = self.arrays
        self._ticks, self._p, self._wall = a["ticks"], a["p"], a["wall"]
        self._s = a.get("s")

    def add(self, tick: int, positions: Sequence[Sequence[float]], now: float,
            frozen: Sequence[int] = (), state: Sequence[Sequence[float]] | None = None) -> bytes | None:
        """Add the true positions (n, d) and state (n, S; when the buffer has one) at tick ``tick``;
        returns a batch payload when one is due."""
        c = self._row(now)
        self._ticks[c] = tick
        self._p[c] = positions
        if self._s is not None:
            self._s[c] = state
        self._wall[c] = now + self.wall_offset
        if self.count == self.batch_ticks or now - self.first >= self.batch_s:
            return self.flush_world(frozen)
        return None

    def flush_world(self, frozen: Sequence[int] = ()) -> bytes | None:
        """The pending rows, with the ids of the agents frozen so far."""
        return self.flush({"frozen": list(frozen)})


def agent_columns(k: int, d: int) -> dict[str, tuple[str, Shape]]:
    return {"ticks": ("<i8", ()), "z": ("<f8", (k, d)), "dl": ("u1", (k,)), "u": ("<f8", (d,)),
            "lost": ("<i8", ()), "stale": ("<i8", ()), "lat": ("<f8", ()), "wall": ("<f8", ())}


def world_columns(n: int, d: int, state: int = 0) -> dict[str, tuple[str, Shape]]:
    columns: dict[str, tuple[str, Shape]] = {"ticks": ("<i8", ()), "p": ("<f8", (n, d)), "wall": ("<f8", ())}
    if state:
        columns["s"] = ("<f8", (n, state))
    return columns


@dataclass(frozen=True)
class Telemetry:
    """One decoded batch of agent ``agent``'s rows (shapes as in the module docstring)."""

    agent: int
    seq: int
    ticks: NDArray[np.int64]
    z: FloatArray
    delivered: NDArray[np.bool_]
    u: FloatArray
    lost: NDArray[np.int64]
    stale: NDArray[np.int64]
    latency_ms: FloatArray
    wall: FloatArray


@dataclass(frozen=True)
class WorldRows:
    """One decoded batch of world truth: ``ticks`` (B,), ``p`` (B, n, d) m, ``wall`` (B,) s, ``frozen`` ids,
    the run's timing ``mode``, ``s`` (B, n, S) the robot's state beyond position (None: S = 0)."""

    seq: int
    ticks: NDArray[np.int64]
    p: FloatArray
    wall: FloatArray
    frozen: tuple[int, ...]
    mode: Mode = "lockstep"
    s: FloatArray | None = None


def _unpack_batch(data: bytes, kind: str, header: Mapping[str, int | str]) -> dict[str, Any]:
    """The msgpack map of a ``kind`` batch whose shape fields equal ``header`` (else MessageError)."""
    if len(data) > MAX_BATCH_PAYLOAD:
        raise MessageError(f"{kind}: payload of {len(data)} bytes exceeds {MAX_BATCH_PAYLOAD}")
    try:
        doc = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except Exception as err:
        raise MessageError(f"{kind}: not msgpack ({type(err).__name__})") from None
    if type(doc) is not dict or doc.get("t") != kind or doc.get("v") != SCHEMA_VERSION:
        raise MessageError(f"{kind}: not a {kind} message of schema version {SCHEMA_VERSION}")
    n, seq = doc.get("n"), doc.get("seq")
    if type(n) is not int or not 1 <= n <= MAX_ROWS or type(seq) is not int or seq < 0:
        raise MessageError(f"{kind}: n = {n!r:.20}, seq = {seq!r:.20}: expected integers, 1 <= n <= {MAX_ROWS}, "
                           "seq >= 0")
    for key, want in header.items():
        if doc.get(key) != want or type(doc.get(key)) is not type(want):
            raise MessageError(f"{kind}: field {key!r} is {doc.get(key)!r:.20}, expected {want}")
    return doc


def _columns(doc: Mapping[str, Any], kind: str, columns: Mapping[str, tuple[str, Shape]]) -> dict[str, NDArray[Any]]:
    n = doc["n"]
    out = {}
    for name, (dtype, shape) in columns.items():
        raw = doc.get(name)
        full = (n, *shape)
        size = int(np.prod(full)) * np.dtype(dtype).itemsize
        if type(raw) is not bytes or len(raw) != size:
            got = f"{len(raw)} bytes" if isinstance(raw, bytes) else type(raw).__name__
            raise MessageError(f"{kind} field {name!r}: expected {size} bytes for shape {full}, got {got}")
        out[name] = np.frombuffer(raw, dtype=dtype).reshape(full)
    return out


def _check_values(kind: str, ticks: NDArray[Any], wall: NDArray[Any], **floats: NDArray[Any]) -> None:
    for name, values in floats.items():
        if not np.all(np.abs(values) <= VALUE_LIMIT):  # NaN fails too
            raise MessageError(f"{kind} field {name!r}: non-finite or |x| > {VALUE_LIMIT:g}")
    if np.any(ticks < 0) or not np.all(np.isfinite(wall)):
        raise MessageError(f"{kind}: negative ticks or non-finite wall times")


def decode_telemetry(data: bytes, k: int, d: int, agent: int | None = None) -> Telemetry:
    """Decode and check a telemetry batch of an agent with ``k`` neighbours in ``d`` dims.

    Raises :class:`~protocol.codec.MessageError` on anything malformed: not msgpack, another
    schema version, sizes that do not match ``n``/``k``/``d``, non-finite or out-of-range values.
    """
    doc = _unpack_batch(data, "telemetry", {"k": k, "d": d})
    i = doc.get("i")
    if type(i) is not int or not 1 <= i <= MAX_AGENT_ID or (agent is not None and i != agent):
        raise MessageError(f"telemetry: agent {i!r:.20} on the key of agent {agent}")
    c = _columns(doc, "telemetry", agent_columns(k, d))
    _check_values("telemetry", c["ticks"], c["wall"], z=c["z"], u=c["u"])
    if np.any(c["lost"] < 0) or np.any(c["stale"] < 0) or np.any(c["dl"] > 1):
        raise MessageError("telemetry: negative counts or flags other than 0/1")
    return Telemetry(i, doc["seq"], c["ticks"].astype(np.int64), c["z"].astype(np.float64), c["dl"].astype(bool),
                     c["u"].astype(np.float64), c["lost"].astype(np.int64), c["stale"].astype(np.int64),
                     c["lat"].astype(np.float64), c["wall"].astype(np.float64))


def decode_world(data: bytes, n: int, d: int, state: int = 0) -> WorldRows:
    """Decode and check a world-truth batch of ``n`` agents in ``d`` dims with ``state`` floats of
    state beyond position each (MessageError otherwise)."""
    doc = _unpack_batch(data, "world", {"na": n, "d": d, **({"ns": state} if state else {})})
    mode = doc.get("m")
    if mode not in MODES:
        raise MessageError(f"world: field 'm': expected {' or '.join(map(repr, MODES))}, got {mode!r:.20}")
    frozen = doc.get("frozen", [])
    if type(frozen) is not list or len(frozen) > n or any(type(x) is not int or x < 1 for x in frozen):
        raise MessageError(f"world: field 'frozen': expected a list of agent ids, got {frozen!r:.40}")
    c = _columns(doc, "world", world_columns(n, d, state))
    _check_values("world", c["ticks"], c["wall"], p=c["p"], **({"s": c["s"]} if state else {}))
    return WorldRows(doc["seq"], c["ticks"].astype(np.int64), c["p"].astype(np.float64), c["wall"].astype(np.float64),
                     tuple(frozen), MODES[MODES.index(mode)], c["s"].astype(np.float64) if state else None)
