"""Wire messages: three fixed binary records on the data path, msgpack maps for the rest.

The per-tick messages (:class:`Truth`, :class:`Position`, :class:`Command`: one of each per agent
and tick) are little-endian binary records (:mod:`struct`) with a fixed layout for the run's
dimension ``d`` (``docs/protocol.md`` has the table): a 20-byte header (schema version, message
kind, ``d``, a length, agent id, tick, send time) and float64 vectors, so every value crosses the
wire bit for bit and a record decodes in one ``struct`` call. Everything else (control, reports,
events, the recorder's flush) is a msgpack map with ``"v"`` (:data:`SCHEMA_VERSION`) and ``"t"``
(the message type); unknown extra fields of a map are ignored, so a newer sender can add optional
fields without a version bump.

Decoding checks the version, the kind, every field, the vector lengths (the run's ``d``), that
numbers are finite and within :data:`VALUE_LIMIT`, that ticks are within ``[0, MAX_TICK]`` and
that the agent id is the expected one. Anything else raises :class:`MessageError` naming the
field; receivers drop such a message and count it (``summary.json`` -> ``rejected_messages``).

Units: positions in metres (world frame), commands in m/s (the sender's local frame), ``ts``
wall-clock seconds since the epoch (``time.time()`` of the sender).

The records of the per-tick messages are named tuples, which are several times cheaper to build
than frozen dataclasses; the rare ones (:class:`Control`, :class:`Report`, ...) are frozen
dataclasses.

Why binary: an agent's tick is a handful of callbacks, each woken on a core whose caches the
other processes of the run have just used, so what one callback touches costs several times
its idle-machine price; a record decoded by one ``struct`` call touches far less than a msgpack
map and its field-by-field checks (``bench/tick_work.py``).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import msgpack

from formation.spec import MODES, Mode

#: Version of the message schema; a message with another version is rejected. Version 2: positions
#: are published every tick (with a send time and an optional exchange vector), not served to
#: queries only, and the per-tick messages are binary records.
SCHEMA_VERSION = 2
#: Largest accepted absolute value of a coordinate or command component (m, m/s).
VALUE_LIMIT = 1e9
#: Largest accepted tick number (matches formation.spec.MAX_TICKS).
MAX_TICK = 10_000_000
#: Largest accepted agent id.
MAX_AGENT_ID = 999_999_999
#: Payload size limits (bytes) before decoding.
MAX_SMALL_PAYLOAD = 64 * 1024
MAX_REPORT_PAYLOAD = 8 * 1024 * 1024
#: Control operations.
CONTROL_OPS = ("end", "abort", "lost")
#: Timing modes carried by the truth feed (the record stores the index into :data:`formation.spec.MODES`).
#: Message kinds of the binary records (byte 1).
KIND_TRUTH, KIND_POSITION, KIND_COMMAND = 1, 2, 3
#: The records' common header: version, kind, d, a length (truth: state floats; position:
#: exchange floats; command: 0), agent id, tick, send time.
HEADER = struct.Struct("<BBBBIId")
#: Most lost agents a truth can name.
MAX_LOST = 100_000


class MessageError(ValueError):
    """A payload that does not decode or does not have the expected shape (it is dropped)."""


class Truth(NamedTuple):
    """Coordinator -> agent ``agent``: its true world position (m) at tick ``tick``.

    ``lost`` lists agents the coordinator has declared lost (frozen) so far; ``mode`` is the
    run's timing mode ("lockstep" or "realtime"), decided by the coordinator; ``state`` is the
    robot's state beyond position at tick ``tick`` (``formation.dynamics``: the unicycle's heading
    in rad, the double integrator's velocity in m/s; empty for the single integrator).
    """

    tick: int
    agent: int
    position: tuple[float, ...]
    sent: float
    lost: tuple[int, ...] = ()
    mode: Mode = "lockstep"
    state: tuple[float, ...] = ()


class Position(NamedTuple):
    """Agent ``agent``'s world position (m) at tick ``tick``, put on its own key every tick (and
    the reply of its queryable when a neighbour asks for a sample it missed).

    ``sent`` is the wall-clock time it was first put (s since the epoch); ``exchange`` is the
    control law's exchanged state ``x_i(k)`` (floats, the law declares how many; empty for laws
    that exchange nothing).
    """

    tick: int
    agent: int
    position: tuple[float, ...]
    sent: float = 0.0
    exchange: tuple[float, ...] = ()


class Command(NamedTuple):
    """Agent ``agent`` -> coordinator: velocity command (m/s, agent's local frame) for ``tick``.

    ``stale`` and ``lost`` are the agent's running counts of stale and lost neighbour readings
    (optional on the wire, 0 when absent); the coordinator records them live.
    """

    tick: int
    agent: int
    velocity: tuple[float, ...]
    sent: float
    stale: int = 0
    lost: int = 0


@dataclass(frozen=True, slots=True)
class Control:
    """Coordinator -> everyone: ``op`` is "end", "abort" or "lost" (``agents`` lost at ``tick``)."""

    op: str
    tick: int
    agents: tuple[int, ...] = ()
    reason: str = ""


@dataclass(frozen=True, slots=True)
class Report:
    """Agent -> coordinator at the end of a run: identity, counters, statistics.

    ``stats`` maps names to numbers, strings or lists of numbers (free-form; see the protocol).
    """

    agent: int
    pid: int
    ppid: int
    host: str
    rejected: int
    lost_readings: int
    stats: dict[str, Any] = field(default_factory=dict)
    part: str | None = None


@dataclass(frozen=True, slots=True)
class Event:
    """Coordinator -> recorder: a line of the run's log at tick ``tick`` (``level`` one of :data:`LEVELS`)."""

    tick: int
    level: str
    text: str


@dataclass(frozen=True, slots=True)
class FlushRequest:
    """Coordinator -> recorder at the end: write everything; ``tick`` is the last tick, and the
    counts say what was sent (world batches, and telemetry batches per agent that reported)."""

    tick: int
    world_batches: int
    telemetry_batches: dict[int, int] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class Recorded:
    """Recorder -> coordinator, the answer to a :class:`FlushRequest`: what it wrote.

    ``missing`` counts batches that were sent but never arrived (the recorder could not keep up,
    or they were lost on the way); ``garbage`` messages it dropped as malformed; ``rss_mb`` its
    resident memory (MB); ``path`` the recording it wrote.
    """

    world_batches: int
    telemetry_batches: dict[int, int]
    missing: int
    garbage: int
    rss_mb: float
    path: str


#: Levels of :class:`Event` (Rerun's text-log levels).
LEVELS = ("DEBUG", "INFO", "WARN", "ERROR")

Message = Truth | Position | Command | Control | Report | Event | FlushRequest | Recorded


# --------------------------------------------------------------------------- encoding


def _floats(values: Sequence[float]) -> list[float]:
    return [float(x) for x in values]


_RECORDS: dict[tuple[int, int, int], struct.Struct] = {}


def _record(kind: int, d: int, extra: int) -> struct.Struct:
    """The :mod:`struct` layout of a record of ``kind`` in ``d`` dimensions with ``extra`` floats
    (truth: the state, position: the exchange vector): the header, then float64 ``p``/``u`` and the
    extra floats, then the kind's tail (truth: mode u8 and the number of lost ids u32, the ids
    following as u32; command: the stale and lost counts, u64 each)."""
    key = (kind, d, extra)
    layout = _RECORDS.get(key)
    if layout is None:
        tail = {KIND_TRUTH: "BI", KIND_POSITION: "", KIND_COMMAND: "QQ"}[kind]
        layout = _RECORDS[key] = struct.Struct(f"{HEADER.format}{d + extra}d{tail}")
    return layout


def truth_payload(tick: int, agent: int, position: Sequence[float], sent: float, lost: Sequence[int], mode: str,
                  state: Sequence[float] = ()) -> bytes:
    """The payload of a :class:`Truth` without building the object (the coordinator's hot path)."""
    d, e = len(position), len(state)
    data = _record(KIND_TRUTH, d, e).pack(SCHEMA_VERSION, KIND_TRUTH, d, e, agent, tick, sent, *position, *state,
                                          MODES.index(mode), len(lost))
    return data + struct.pack(f"<{len(lost)}I", *lost) if lost else data


def position_payload(tick: int, agent: int, position: Sequence[float], sent: float,
                     exchange: Sequence[float] = ()) -> bytes:
    """The payload of a :class:`Position` (an agent's hot path)."""
    d, e = len(position), len(exchange)
    return _record(KIND_POSITION, d, e).pack(SCHEMA_VERSION, KIND_POSITION, d, e, agent, tick, sent, *position,
                                             *exchange)


def command_payload(tick: int, agent: int, velocity: Sequence[float], sent: float, stale: int, lost: int) -> bytes:
    """The payload of a :class:`Command` (an agent's hot path)."""
    d = len(velocity)
    return _record(KIND_COMMAND, d, 0).pack(SCHEMA_VERSION, KIND_COMMAND, d, 0, agent, tick, sent, *velocity, stale,
                                            lost)


def encode(msg: Message) -> bytes:
    """The msgpack payload of ``msg``."""
    body: dict[str, Any]
    if isinstance(msg, Truth):
        return truth_payload(msg.tick, msg.agent, _floats(msg.position), msg.sent, list(msg.lost), msg.mode,
                             _floats(msg.state))
    if isinstance(msg, Position):
        return position_payload(msg.tick, msg.agent, _floats(msg.position), msg.sent, _floats(msg.exchange))
    if isinstance(msg, Command):
        return command_payload(msg.tick, msg.agent, _floats(msg.velocity), msg.sent, msg.stale, msg.lost)
    if isinstance(msg, Control):
        body = {"t": "control", "op": msg.op, "k": msg.tick, "ids": list(msg.agents), "reason": msg.reason}
    elif isinstance(msg, Event):
        body = {"t": "event", "k": msg.tick, "level": msg.level, "text": msg.text}
    elif isinstance(msg, FlushRequest):
        body = {"t": "flush", "k": msg.tick, "world": msg.world_batches,
                "telemetry": {str(i): n for i, n in msg.telemetry_batches.items()}}
    elif isinstance(msg, Recorded):
        body = {"t": "recorded", "world": msg.world_batches,
                "telemetry": {str(i): n for i, n in msg.telemetry_batches.items()}, "missing": msg.missing,
                "garbage": msg.garbage, "rss_mb": msg.rss_mb, "path": msg.path}
    else:
        body = {"t": "report", "i": msg.agent, "pid": msg.pid, "ppid": msg.ppid, "host": msg.host,
                "rejected": msg.rejected, "lost_readings": msg.lost_readings, "stats": msg.stats,
                "part": msg.part}
    body["v"] = SCHEMA_VERSION
    data: bytes = msgpack.packb(body, use_bin_type=True)
    return data


# --------------------------------------------------------------------------- decoding


def _unpack(data: bytes, kind: str, limit: int = MAX_SMALL_PAYLOAD) -> Mapping[str, Any]:
    if len(data) > limit:
        raise MessageError(f"{kind}: payload of {len(data)} bytes exceeds {limit}")
    try:
        doc = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except Exception as err:  # msgpack raises several unrelated types (ValueError, ExtraData, ...)
        raise MessageError(f"{kind}: not msgpack ({type(err).__name__})") from None
    if type(doc) is not dict:
        raise MessageError(f"{kind}: expected a map, got {type(doc).__name__}")
    version = doc.get("v")
    if type(version) is not int or version != SCHEMA_VERSION:  # (type checks: True == 1 but is no version)
        raise MessageError(f"{kind}: schema version {version!r}, expected {SCHEMA_VERSION}")
    if doc.get("t") != kind:
        raise MessageError(f"{kind}: message type {doc.get('t')!r}, expected {kind!r}")
    return doc


# The checks below use ``type(x) is ...`` (msgpack only produces exact ints, floats, lists and dicts):
# it excludes booleans and is several times faster than isinstance chains on the hot path.


def _int(doc: Mapping[str, Any], key: str, low: int, high: int) -> int:
    value = doc.get(key)
    if type(value) is not int or not low <= value <= high:
        raise MessageError(f"field {key!r}: expected an integer in [{low}, {high}], got {value!r:.40}")
    return value


def _real(doc: Mapping[str, Any], key: str) -> float:
    value: Any = doc.get(key)
    t = type(value)
    if not (t is float or t is int) or not math.isfinite(value):
        raise MessageError(f"field {key!r}: expected a finite number, got {value!r:.40}")
    return float(value)


def _ids(doc: Mapping[str, Any], key: str) -> tuple[int, ...]:
    value = doc.get(key)
    if not isinstance(value, list) or len(value) > 100_000:
        raise MessageError(f"field {key!r}: expected a list of agent ids, got {value!r:.60}")
    for x in value:
        if type(x) is not int or not 1 <= x <= MAX_AGENT_ID:
            raise MessageError(f"field {key!r}: expected positive agent ids, got {x!r:.40}")
    return tuple(value)


def _str(doc: Mapping[str, Any], key: str, limit: int) -> str:
    value = doc.get(key)
    if not isinstance(value, str) or len(value) > limit:
        raise MessageError(f"field {key!r}: expected a string of at most {limit} characters, got {value!r:.40}")
    return value


def _agent(doc: Mapping[str, Any], expected: int | None) -> int:
    agent = _int(doc, "i", 1, MAX_AGENT_ID)
    if expected is not None and agent != expected:
        raise MessageError(f"field 'i': agent {agent} on the key of agent {expected}")
    return agent


_KIND_NAMES = {KIND_TRUTH: "truth", KIND_POSITION: "position", KIND_COMMAND: "command"}
_EXTRA_NAMES = {KIND_TRUTH: ("s", "state floats"), KIND_POSITION: ("x", "exchange floats"),
                KIND_COMMAND: ("-", "extra floats")}
_INF = math.inf
_COUNT_MAX = 2**62


def _finite(values: Sequence[float]) -> bool:
    """Whether every value is within :data:`VALUE_LIMIT` (NaN fails the comparison)."""
    for x in values:  # noqa: SIM110 (a loop is faster than all() over a generator)
        if not -VALUE_LIMIT <= x <= VALUE_LIMIT:
            return False
    return True


# Each decoder has a fast path: one ``struct`` call and one chain of comparisons that accepts
# exactly the valid records of the common shape. Anything else goes to :func:`_fields`, which
# checks field by field and raises with the reason (or, for a truth, accepts one with lost ids).


def decode_truth(data: bytes, d: int, agent: int | None = None, state: int = 0) -> Truth:
    """Decode a :class:`Truth` for an agent in ``d`` dimensions (``agent``: the expected id;
    ``state``: the length of the robot's state beyond position, 0 for the single integrator)."""
    layout = _RECORDS.get((KIND_TRUTH, d, state)) or _record(KIND_TRUTH, d, state)
    if len(data) == layout.size:  # (no lost agents: the common case)
        f = layout.unpack(data)
        if (f[0] == SCHEMA_VERSION and f[1] == KIND_TRUTH and f[2] == d and f[3] == state
                and (f[4] == agent or (agent is None and 1 <= f[4] <= MAX_AGENT_ID)) and f[5] <= MAX_TICK
                and -_INF < f[6] < _INF and f[-2] <= 1 and not f[-1]):
            values = f[7:-2]
            if _finite(values):
                return Truth(f[5], f[4], values[:d], f[6], (), MODES[f[-2]], values[d:])
    f = _fields(data, KIND_TRUTH, d, state, agent, layout, variable=True)
    mode, n_lost = f[-2], f[-1]
    if mode >= len(MODES):
        raise MessageError(f"truth: field 'm': expected 0 (lockstep) or 1 (realtime), got {mode}")
    if n_lost > MAX_LOST or len(data) != layout.size + 4 * n_lost:
        raise MessageError(f"truth: {len(data)} bytes for {n_lost} lost agents, expected {layout.size + 4 * n_lost}")
    lost: tuple[int, ...] = struct.unpack_from(f"<{n_lost}I", data, layout.size)
    if not all(1 <= i <= MAX_AGENT_ID for i in lost):
        raise MessageError(f"truth: field 'lost': expected agent ids in [1, {MAX_AGENT_ID}], got {min(lost)}")
    return Truth(f[5], f[4], f[7:7 + d], f[6], lost, MODES[mode], f[7 + d:7 + d + state])


def decode_position(data: bytes, d: int, agent: int | None = None, exchange: int = 0) -> Position:
    """Decode a :class:`Position` (``agent``: the neighbour whose key it came on; ``exchange``:
    the length of the law's exchange vector, 0 when the law exchanges nothing)."""
    layout = _RECORDS.get((KIND_POSITION, d, exchange)) or _record(KIND_POSITION, d, exchange)
    if len(data) == layout.size:
        f = layout.unpack(data)
        if (f[0] == SCHEMA_VERSION and f[1] == KIND_POSITION and f[2] == d and f[3] == exchange
                and (f[4] == agent or (agent is None and 1 <= f[4] <= MAX_AGENT_ID)) and f[5] <= MAX_TICK
                and -_INF < f[6] < _INF):
            values = f[7:]
            if _finite(values):
                return Position(f[5], f[4], values[:d], f[6], values[d:])
    f = _fields(data, KIND_POSITION, d, exchange, agent, layout)
    return Position(f[5], f[4], f[7:7 + d], f[6], f[7 + d:])


def decode_command(data: bytes, d: int, agent: int | None = None) -> Command:
    """Decode a :class:`Command` (``agent``: the id in the key it arrived on)."""
    layout = _RECORDS.get((KIND_COMMAND, d, 0)) or _record(KIND_COMMAND, d, 0)
    if len(data) == layout.size:
        f = layout.unpack(data)
        if (f[0] == SCHEMA_VERSION and f[1] == KIND_COMMAND and f[2] == d and not f[3]
                and (f[4] == agent or (agent is None and 1 <= f[4] <= MAX_AGENT_ID)) and f[5] <= MAX_TICK
                and -_INF < f[6] < _INF and f[-2] <= _COUNT_MAX and f[-1] <= _COUNT_MAX):
            u = f[7:-2]
            if _finite(u):
                return Command(f[5], f[4], u, f[6], f[-2], f[-1])
    f = _fields(data, KIND_COMMAND, d, 0, agent, layout)
    for name, value in (("st", f[-2]), ("lo", f[-1])):
        if value > _COUNT_MAX:
            raise MessageError(f"command: field {name!r}: expected a count in [0, {_COUNT_MAX}], got {value}")
    return Command(f[5], f[4], f[7:7 + d], f[6], f[-2], f[-1])


def _fields(data: bytes, kind: int, d: int, extra: int, agent: int | None, layout: struct.Struct,
            variable: bool = False) -> tuple[Any, ...]:
    """The fields of a record, checked one by one (the slow path: only what a fast path did not
    take comes here); raises :class:`MessageError` naming the first wrong field. ``variable``:
    the record may be longer than ``layout`` (a truth's lost ids follow it)."""
    name = _KIND_NAMES[kind]
    extra_field, extra_name = _EXTRA_NAMES[kind]
    if len(data) < HEADER.size:
        raise MessageError(f"{name}: {len(data)} bytes, shorter than the {HEADER.size}-byte header")
    version, got_kind, got_d, got_extra, got_agent, tick, ts = HEADER.unpack_from(data)
    if version != SCHEMA_VERSION:
        raise MessageError(f"{name}: schema version {version}, expected {SCHEMA_VERSION}")
    if got_kind != kind:
        raise MessageError(f"{name}: message kind {got_kind} ({_KIND_NAMES.get(got_kind, 'unknown')}), "
                           f"expected {kind} ({name})")
    if got_d != d:
        raise MessageError(f"{name}: field 'd': {got_d} dimensions, expected {d}")
    if got_extra != extra:
        raise MessageError(f"{name}: field 'e': {got_extra} {extra_name}, expected {extra}")
    if agent is not None and got_agent != agent:
        raise MessageError(f"{name}: field 'i': agent {got_agent} on the key of agent {agent}")
    if not 1 <= got_agent <= MAX_AGENT_ID:
        raise MessageError(f"{name}: field 'i': expected an agent id in [1, {MAX_AGENT_ID}], got {got_agent}")
    if tick > MAX_TICK:
        raise MessageError(f"{name}: field 'k': expected a tick in [0, {MAX_TICK}], got {tick}")
    if not -_INF < ts < _INF:
        raise MessageError(f"{name}: field 'ts': expected a finite time, got {ts}")
    if len(data) < layout.size or (len(data) > layout.size and not variable):
        raise MessageError(f"{name}: {len(data)} bytes, expected {layout.size} (d = {d}, {extra} {extra_name})")
    f = layout.unpack_from(data)
    vector = "u" if kind == KIND_COMMAND else "p"
    for label, values in ((vector, f[7:7 + d]), (extra_field, f[7 + d:7 + d + extra])):
        for x in values:
            if not -VALUE_LIMIT <= x <= VALUE_LIMIT:
                raise MessageError(f"{name}: field {label!r}: expected finite numbers with |x| <= {VALUE_LIMIT:g}, "
                                   f"got {x!r}")
    return f


def decode_control(data: bytes) -> Control:
    """Decode a :class:`Control` message."""
    doc = _unpack(data, "control")
    op = doc.get("op")
    if op not in CONTROL_OPS:
        raise MessageError(f"field 'op': expected one of {', '.join(CONTROL_OPS)}, got {op!r:.40}")
    return Control(str(op), _int(doc, "k", 0, MAX_TICK), _ids(doc, "ids"), _str(doc, "reason", 500))


def decode_event(data: bytes) -> Event:
    """Decode an :class:`Event` (a log line of at most 2000 characters)."""
    doc = _unpack(data, "event")
    level = doc.get("level")
    if level not in LEVELS:
        raise MessageError(f"field 'level': expected one of {', '.join(LEVELS)}, got {level!r:.40}")
    return Event(_int(doc, "k", 0, MAX_TICK), str(level), _str(doc, "text", 2000))


def _counts(doc: Mapping[str, Any], key: str) -> dict[int, int]:
    value = doc.get(key)
    if type(value) is not dict or len(value) > 100_000:
        raise MessageError(f"field {key!r}: expected a map of agent id -> count, got {value!r:.40}")
    out = {}
    for agent, n in value.items():
        if not (isinstance(agent, str) and agent.isdigit() and len(agent) <= 9) or type(n) is not int or n < 0:
            raise MessageError(f"field {key!r}: expected agent ids and counts >= 0, got {agent!r:.20}: {n!r:.20}")
        out[int(agent)] = n
    return out


def decode_flush(data: bytes) -> FlushRequest:
    """Decode a :class:`FlushRequest`."""
    doc = _unpack(data, "flush")
    return FlushRequest(_int(doc, "k", 0, MAX_TICK), _int(doc, "world", 0, 2**62), _counts(doc, "telemetry"))


def decode_recorded(data: bytes) -> Recorded:
    """Decode a :class:`Recorded` answer."""
    doc = _unpack(data, "recorded")
    return Recorded(_int(doc, "world", 0, 2**62), _counts(doc, "telemetry"), _int(doc, "missing", 0, 2**62),
                    _int(doc, "garbage", 0, 2**62), _real(doc, "rss_mb"), _str(doc, "path", 4096))


def _stat_value(value: Any, depth: int = 0) -> bool:
    """Whether ``value`` is an allowed statistics value (bounded nesting and sizes)."""
    if value is None or isinstance(value, bool | int | float):
        return True
    if isinstance(value, str):
        return len(value) <= 500
    if isinstance(value, list):
        return len(value) <= 200_000 and all(isinstance(x, int | float) and not isinstance(x, bool) for x in value)
    if isinstance(value, dict):
        return depth < 3 and len(value) <= 200 and all(
            isinstance(k, str) and _stat_value(v, depth + 1) for k, v in value.items())
    return False


def decode_report(data: bytes, agent: int | None = None) -> Report:
    """Decode a :class:`Report` (``agent``: the id in the key it arrived on)."""
    doc = _unpack(data, "report", MAX_REPORT_PAYLOAD)
    stats = doc.get("stats")
    if not isinstance(stats, dict) or not _stat_value(stats):
        raise MessageError("field 'stats': expected a map of numbers, strings and lists of numbers")
    part = doc.get("part")
    if part is not None and (not isinstance(part, str) or len(part) > 4096):
        raise MessageError(f"field 'part': expected a path or null, got {part!r:.40}")
    return Report(
        agent=_agent(doc, agent), pid=_int(doc, "pid", 0, 2**31), ppid=_int(doc, "ppid", 0, 2**31),
        host=_str(doc, "host", 255), rejected=_int(doc, "rejected", 0, 2**62),
        lost_readings=_int(doc, "lost_readings", 0, 2**62), stats=dict(stats), part=part,
    )
