"""``formation recorder``: the run's one recording process, a Zenoh shell around :class:`RunRecorder`.

It subscribes to the coordinator's world batches, every agent's telemetry and the run's events,
and is the only process that writes ``DIR/recording.rrd`` (and streams to a live viewer). The
callbacks only queue what arrives (bounded: a recorder that cannot keep up drops, and says so);
one worker thread decodes and logs it. It announces itself with the token ``alive/recorder``
once it listens, so that a coordinator started with ``--recorder`` waits for it before tick 0.

At the end the coordinator queries ``recorder/flush`` with what was sent; the recorder waits
(bounded) for what is still on its way, writes the rest, finishes the file and answers with what
it recorded, which goes into ``summary.json``. If the coordinator disappears instead, the file is
finished with what was written (exit 4).
"""

from __future__ import annotations

import queue
import signal
import time
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any

from formation.analysis import Analysis
from formation.errors import stderr_line
from protocol import codec
from protocol.agent import COORDINATOR_GRACE_S, END_LINGER_S
from protocol.outage import ROUTER_OUTAGE_GRACE_S, OutageWatch
from protocol.telemetry import decode_telemetry, decode_world
from recording.recorder import RunRecorder, resident_mb
from transport.keys import KeySpace
from transport.liveliness import declare_token, router_reachable, watch_tokens

if TYPE_CHECKING:
    import zenoh

    from transport.session import SessionOptions

#: Messages queued for the worker at most (more are dropped: the recorder must never slow the run).
QUEUE_LIMIT = 10_000
#: At the end, wait this long (s) for batches still on their way before finishing the file.
LATE_BATCHES_S = 3.0


@dataclass(frozen=True)
class RecorderConfig:
    """How the recorder runs (built from the CLI by :mod:`recording.commands`)."""

    keys: KeySpace
    out_dir: Path
    recording_id: str
    live_url: str | None = None
    wait_coordinator_s: float = 60.0


class RecorderProcess:
    """The recorder on an open session; :meth:`run` returns the exit code."""

    def __init__(self, analysis: Analysis, config: RecorderConfig, session: zenoh.Session) -> None:
        self.analysis, self.config, self.session, self.keys = analysis, config, session, config.keys
        model = analysis.model
        self.n, self.d = model.n, model.d
        self.state_width = model.robot.width  # floats of state beyond position per agent in the world rows
        self.degree = {int(a): int(k) for a, k in zip(model.ids, model.degrees, strict=True)}
        self.agent_of = {config.keys.telemetry(i): i for i in self.degree}
        self.inbox: queue.Queue[tuple[str, Any, Any]] = queue.Queue(QUEUE_LIMIT)
        self.dropped = 0
        self.watch = OutageWatch(router_reachable(session))
        self.coordinator_seen = False
        self.coordinator_gone_at: float | None = None
        self.next_look = 0.0
        self.signals: list[int] = []

    def _queue(self, kind: str, a: Any, b: Any = None) -> None:
        try:
            self.inbox.put_nowait((kind, a, b))
        except queue.Full:
            self.dropped += 1

    def _on_coordinator(self, _key: str, alive: bool) -> None:
        self._queue("coordinator", alive, router_reachable(self.session))

    def _on_signal(self, signum: int, _frame: FrameType | None) -> None:
        self.signals.append(signum)
        self._queue("wake", None)

    def run(self) -> int:
        s, k = self.session, self.keys
        s.declare_subscriber(k.world, lambda sample: self._queue("world", sample.payload.to_bytes()))
        s.declare_subscriber(k.all_telemetry, lambda sample: self._queue(
            "telemetry", str(sample.key_expr), sample.payload.to_bytes()))
        s.declare_subscriber(k.events, lambda sample: self._queue("event", sample.payload.to_bytes()))
        s.declare_queryable(k.recorder_flush, lambda query: self._queue("flush", query))
        watch_tokens(s, k.alive_coordinator, self._on_coordinator)
        previous = {signum: signal.signal(signum, self._on_signal) for signum in (signal.SIGINT, signal.SIGTERM)}
        recorder = RunRecorder(self.analysis, self.config.out_dir, self.config.recording_id, self.config.live_url)
        try:
            self.token = declare_token(s, k.alive_recorder)
            code, message = self._work(recorder)
        finally:
            recorder.close()
            for signum, handler in previous.items():
                signal.signal(signum, handler)
        if message:
            stderr_line(f"formation: error: {message}")
        return code

    def _work(self, recorder: RunRecorder) -> tuple[int, str | None]:
        started = time.perf_counter()
        flush: tuple[Any, codec.FlushRequest, float] | None = None
        answered: float | None = None
        while True:
            if self.signals:
                return 128 + self.signals[0], None
            now = time.perf_counter()
            if flush is not None and (recorder.ledger.complete(flush[1]) or now >= flush[2]):
                self._answer(recorder, *flush[:2])
                flush, answered = None, now
            if answered is not None and (self.coordinator_gone_at is not None or now >= answered + END_LINGER_S):
                return 0, None  # (after the coordinator: under Compose the first exit ends the stack)
            gone = self.coordinator_gone_at
            lost = gone is not None and now >= self.watch.deadline(gone, COORDINATOR_GRACE_S)
            if answered is None and (lost or self.watch.away_for(now) >= ROUTER_OUTAGE_GRACE_S):
                return 4, f"recorder: the coordinator of run {self.keys.run_id!r} was lost; the recording ends there"
            if not self.coordinator_seen and now - started > self.config.wait_coordinator_s:
                return 4, (f"recorder: no coordinator for run {self.keys.run_id!r} within "
                           f"{self.config.wait_coordinator_s:g} s")
            if now >= self.next_look:  # the router, at most every 0.1 s (a call into Zenoh)
                self.watch.observe(router_reachable(self.session), now)
                self.next_look = now + 0.1
            try:
                kind, a, b = self.inbox.get(timeout=0.1)
            except queue.Empty:
                if recorder.due():
                    recorder.flush()
                continue
            try:
                if kind == "world":
                    recorder.world(decode_world(a, self.n, self.d, self.state_width))
                elif kind == "telemetry":
                    agent = self.agent_of.get(a)
                    if agent is None:
                        raise codec.MessageError(f"telemetry on {a!r}, not an agent of the spec")
                    recorder.telemetry(decode_telemetry(b, self.degree[agent], self.d, agent))
                elif kind == "event":
                    recorder.event(codec.decode_event(a))
                elif kind == "flush":
                    flush = (a, codec.decode_flush(a.payload.to_bytes() if a.payload else b""),
                             time.perf_counter() + LATE_BATCHES_S)
                elif kind == "coordinator":
                    self._coordinator(bool(a), bool(b), now)
            except codec.MessageError:
                recorder.ledger.garbage += 1

    def _coordinator(self, alive: bool, router_up: bool, now: float) -> None:
        if alive:
            self.coordinator_seen, self.coordinator_gone_at = True, None
        elif self.coordinator_seen:
            self.watch.observe(router_up, now)
            self.coordinator_gone_at = now

    def _answer(self, recorder: RunRecorder, query: Any, request: codec.FlushRequest) -> None:
        """Finish the file and answer the coordinator's flush query with what was recorded."""
        import zenoh

        if self.dropped:
            recorder.note(f"recorder: {self.dropped} messages dropped because the recorder could not keep up", "WARN")
        missing = recorder.close(request) + self.dropped
        ledger = recorder.ledger
        answer = codec.Recorded(world_batches=ledger.received.get("world", 0),
                                telemetry_batches={i: n for i, n in ledger.received.items() if isinstance(i, int)},
                                missing=missing, garbage=ledger.garbage, rss_mb=resident_mb(),
                                path=str(recorder.path.resolve()))
        try:
            query.reply(self.keys.recorder_flush, codec.encode(answer))
            query.drop()
        except zenoh.ZError:
            pass  # the coordinator went away


def run_recorder(analysis: Analysis, config: RecorderConfig, session_options: SessionOptions) -> int:
    """Open the session, record the run, always close the session; returns the exit code."""
    from transport.session import open_session

    with open_session(session_options) as session:
        return RecorderProcess(analysis, config, session).run()
