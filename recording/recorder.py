"""The run's one recording, written from what travels on the bus (``formation recorder``).

:class:`RunRecorder` turns the run's messages into ``DIR/recording.rrd`` with the same content
as before, when every process wrote a part: the world truth (from the coordinator's batches of
world rows), each agent's own view (from its telemetry: the readings ``z_ij`` in its frame as
its law used them, held readings grey, its command), the per-agent series (readings held this
tick, lost readings so far, the truth's latency), the run's text log (the coordinator's events)
and the default blueprint. It is the only writer of the file, and imports no Zenoh: the shell
(:mod:`recording.service`) feeds it.

:class:`Ledger` keeps the books: every batch carries a sequence number per sender, so a batch
that never arrived is a gap; at the end the coordinator says how many each sender sent.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from formation.analysis import Analysis
from formation.plugins import robot_of
from protocol.codec import Event, FlushRequest
from protocol.telemetry import Telemetry, WorldRows
from recording import entities as ent
from recording.agent import AgentViewLog
from recording.blueprint import default_blueprint
from recording.segments import SEGMENT_CHUNKS, SegmentedStream
from recording.stream import open_stream, set_time, time_columns
from recording.world import WorldLog

FloatArray = NDArray[np.float64]

RECORDING = "recording.rrd"
#: The target ghost is logged every this many ticks, a trail segment every ``TRAIL_EVERY`` (as for the reference).
GHOST_EVERY = 50
TRAIL_EVERY = 5
#: Rows are sent to Rerun in chunks of at least this many ticks (few, large chunks are cheaper to write and read) ...
CHUNK_TICKS = 500
#: ... or after this long (s): to a file, and to a live viewer.
CHUNK_S = 2.0
LIVE_CHUNK_S = 0.25


@dataclass
class Ledger:
    """Batches received per sender (``"world"`` or an agent id), gaps, and malformed messages."""

    received: dict[int | str, int] = field(default_factory=dict)
    next_seq: dict[int | str, int] = field(default_factory=dict)
    gaps: int = 0
    garbage: int = 0

    def got(self, sender: int | str, seq: int) -> None:
        expected = self.next_seq.get(sender, 0)
        if seq > expected:
            self.gaps += seq - expected
        self.next_seq[sender] = max(expected, seq + 1)
        self.received[sender] = self.received.get(sender, 0) + 1

    def missing(self, request: FlushRequest) -> dict[int | str, int]:
        """Batches sent (as the request says) but not received, per sender (only those missing some)."""
        sent: dict[int | str, int] = {"world": request.world_batches}
        for agent, n in request.telemetry_batches.items():
            sent[agent] = n
        return {who: n - self.received.get(who, 0) for who, n in sent.items() if n > self.received.get(who, 0)}

    def complete(self, request: FlushRequest) -> bool:
        return not self.missing(request)


class RunRecorder:
    """Writes ``out_dir/recording.rrd`` for the run of ``analysis`` (and streams to ``live_url``, if given):
    in segments of ``segment_chunks`` chunks (:mod:`recording.segments`) when the run is long."""

    def __init__(self, analysis: Analysis, out_dir: Path, recording_id: str, live_url: str | None = None,
                 segment_chunks: int = SEGMENT_CHUNKS) -> None:
        self.model = model = analysis.model
        self.spec = model.spec
        self.dt = self.spec.run.dt
        self.path = Path(out_dir) / RECORDING
        self.rec = SegmentedStream(open_stream(recording_id, self.path, default_blueprint(self.spec), live_url),
                                   self.path, live_url, segment_chunks)
        self.world_log = WorldLog(self.rec, model, analysis.target)
        self.views = {int(a): AgentViewLog(self.rec, model, int(a)) for a in model.ids}
        self._log_static()
        self.ledger = Ledger()
        self.mode: str | None = None
        self.chunk_s = LIVE_CHUNK_S if live_url else CHUNK_S
        self._world: list[WorldRows] = []  # rows received, not logged yet
        self._views: dict[int, list[Telemetry]] = {}
        self._since = math.inf  # when the oldest row not logged yet arrived (monotonic s)
        self._pending: WorldRows | None = None  # the newest world row waits for the next one (its velocity)
        self._last: tuple[int, float, float | None] = (0, 0.0, None)
        self.busy_s = 0.0  # time spent logging (s)
        self.closed = False
        self.note(f"run start: spec {self.spec.name!r}, {model.n} agents, {model.d}-D, {model.edges.shape[0]} edges, "
                  f"{model.orient_edges.shape[0]} orientation edges, dt = {self.dt} s (formation recorder)")

    def _log_static(self) -> None:
        """The static layer (the target, the edges, each agent's frame): at the start of every segment."""
        self.world_log.log_static()
        for view in self.views.values():
            view.log_static()

    def _wall(self, wall: FloatArray) -> FloatArray | None:
        return wall if self.mode == "realtime" else None

    def world(self, rows: WorldRows) -> None:
        """A batch of world truth (logged with the next chunk)."""
        if self.mode is None:
            self.mode = rows.mode
            self.rec.send_recording_name(f"{self.spec.name} ({rows.mode})")
        self.ledger.got("world", rows.seq)
        self._world.append(rows)
        self._held(sum(r.ticks.size for r in self._world))

    def telemetry(self, batch: Telemetry) -> None:
        """A batch of one agent's rows (logged with the next chunk)."""
        if batch.agent not in self.views:
            self.ledger.garbage += 1
            return
        self.ledger.got(batch.agent, batch.seq)
        held = self._views.setdefault(batch.agent, [])
        held.append(batch)
        self._held(sum(b.ticks.size for b in held))

    def _held(self, rows: int) -> None:
        now = time.monotonic()
        self._since = min(self._since, now)
        if rows >= CHUNK_TICKS or now - self._since >= self.chunk_s:
            self.flush()

    def due(self) -> bool:
        """Whether rows have waited long enough to be sent (for a caller that polls)."""
        return time.monotonic() - self._since >= self.chunk_s

    def flush(self, rotate: bool = True) -> None:
        """Send every row received so far to Rerun (the newest world row waits for its velocity); then,
        if ``rotate`` and the segment is full, go on in the next one."""
        t0 = time.perf_counter()
        if self._world:
            batches, self._world = self._world, []
            self._log_world_rows(_joined(batches))
        for views in self._views.values():
            if views:
                self._log_view(views)
                views.clear()
        self._since = math.inf
        if rotate and self.rec.rotate_if_full():
            self._log_static()
            self.note(f"recording: segment {self.rec.segment} ({self.rec.segment_file.name}) starts here")
        self.busy_s += time.perf_counter() - t0

    def _log_world_rows(self, rows: WorldRows) -> None:
        """Each row is logged with its velocity once the next row is known (the double
        integrator's is in its state: the row's own)."""
        if self._pending is not None:
            rows = _joined([self._pending, rows])
        ready = rows.ticks.size - 1
        if ready > 0:
            if robot_of(self.spec).state_is_velocity and rows.s is not None:
                v = rows.s[:ready]
            else:
                steps = np.diff(rows.ticks).astype(np.float64)[:, None, None]
                v = (rows.p[1:] - rows.p[:-1]) / (steps * self.dt)
            self._log_world(rows.ticks[:ready], rows.p[:ready], v, rows.wall[:ready],
                            None if rows.s is None else rows.s[:ready])
        self._pending = WorldRows(rows.seq, rows.ticks[ready:], rows.p[ready:], rows.wall[ready:], rows.frozen,
                                  rows.mode, None if rows.s is None else rows.s[ready:])

    def _log_world(self, ticks: NDArray[np.int64], p: FloatArray, v: FloatArray | None, wall: FloatArray,
                   s: FloatArray | None) -> None:
        sim: FloatArray = ticks.astype(np.float64) * self.dt
        self.world_log.log_batch(ticks, sim, p, v, self._wall(wall), ghost_every=GHOST_EVERY,
                                 trail_every=TRAIL_EVERY, states=s)
        self._last = (int(ticks[-1]), float(ticks[-1] * self.dt), float(wall[-1]) if self.mode == "realtime" else None)

    def _log_view(self, batches: list[Telemetry]) -> None:
        """One agent's rows: its view, its command, and its per-agent series."""
        import rerun as rr

        first = batches[0]
        batch = first if len(batches) == 1 else Telemetry(
            first.agent, batches[-1].seq, *(np.concatenate([getattr(b, name) for b in batches])
                                            for name in ("ticks", "z", "delivered", "u", "lost", "stale", "latency_ms",
                                                         "wall")))
        view = self.views[batch.agent]
        sim: FloatArray = batch.ticks.astype(np.float64) * self.dt
        view.log_batch(batch.ticks, sim, batch.z, batch.delivered, batch.u)
        idx = time_columns(batch.ticks, sim, self._wall(batch.wall))
        held = (~batch.delivered).sum(axis=1)
        self.rec.send_columns(ent.agent_metric_path(ent.STALE, batch.agent), indexes=idx,
                              columns=rr.Scalars.columns(scalars=held))
        self.rec.send_columns(ent.agent_metric_path(ent.LOST, batch.agent), indexes=idx,
                              columns=rr.Scalars.columns(scalars=batch.lost))
        ok = np.isfinite(batch.latency_ms)
        if np.any(ok):
            lidx = time_columns(batch.ticks[ok], sim[ok], self._wall(batch.wall[ok]))
            self.rec.send_columns(ent.agent_metric_path(ent.LATENCY, batch.agent), indexes=lidx,
                                  columns=rr.Scalars.columns(scalars=batch.latency_ms[ok]))

    def event(self, event: Event) -> None:
        """A line of the run's log."""
        wall = time.time() if self.mode == "realtime" else None
        self.world_log.log_event(event.text, event.level, event.tick, event.tick * self.dt, wall)

    def note(self, text: str, level: str = "INFO") -> None:
        """A line of the recorder's own in the run's log, at the newest tick recorded."""
        k, t, wall = self._last
        self.world_log.log_event(text, level, k, t, wall)

    def close(self, request: FlushRequest | None = None) -> int:
        """Write the last row, a summary of the books, flush and finish the file. Returns the number
        of batches missing (0 when ``request`` is None: nothing to compare with). Idempotent."""
        if self.closed:
            return 0
        self.closed = True
        self.flush(rotate=False)
        if self._pending is not None and self._pending.ticks.size:
            pend = self._pending  # the final state: positions only (nothing was commanded there)
            self._log_world(pend.ticks, pend.p, None, pend.wall, pend.s)
        missing = self.ledger.missing(request) if request is not None else {}
        if missing:
            detail = ", ".join(f"{'world' if who == 'world' else f'agent {who}'}: {n}" for who, n in missing.items())
            self.note(f"recorder: {sum(missing.values())} batches sent were never recorded ({detail}): it could not "
                      f"keep up, or they were lost on the way; those ticks are missing from the recording", "WARN")
        if self.ledger.garbage:
            self.note(f"recorder: {self.ledger.garbage} malformed messages dropped", "WARN")
        if self.rec.segment:
            self.note(f"recording: {self.rec.segment + 1} segments, {self.path.name} to {self.rec.segment_file.name}: "
                      f"open them together (formation view does)")
        self.note(f"recording cost: {1e3 * self.busy_s:.0f} ms of logging in the recorder", "DEBUG")
        set_time(self.rec, *self._last)
        self.rec.flush()
        self.rec.disconnect()
        return sum(missing.values())


def _joined(batches: list[WorldRows]) -> WorldRows:
    """Consecutive batches of world rows as one (the last one's sequence number, frozen ids and mode)."""
    last = batches[-1]
    s = None if last.s is None else np.concatenate([b.s for b in batches if b.s is not None])
    return WorldRows(last.seq, np.concatenate([b.ticks for b in batches]), np.concatenate([b.p for b in batches]),
                     np.concatenate([b.wall for b in batches]), last.frozen, last.mode, s)


def resident_mb(pid: int | None = None) -> float:
    """The resident memory (MB) of process ``pid`` (None: this one), from /proc (NaN where unavailable,
    or once the process is gone)."""
    try:
        for line in Path(f"/proc/{'self' if pid is None else pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return math.nan
