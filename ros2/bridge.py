"""``formation ros2``: the live bridge, a running formation published as rmw_zenoh publishes ROS 2 topics.

It joins run ``--run-id`` as the recorder does: it subscribes to the coordinator's batches of world
truth (``formation/<run>/world``; they flow while the run has a recorder) and watches the
coordinator's liveliness token. For every tick it receives (thinned to ``--rate``) it publishes the
topics of :mod:`ros2.messages` and ``/clock``, each on its rmw_zenoh data key with the 33-byte
attachment and a CDR payload (:mod:`ros2.rmw`), and it announces itself to the ROS graph with a node
token and one publisher token per topic, so ``ros2 topic list`` / ``ros2 topic echo`` on a ROS 2 host
with rmw_zenoh on the same router see the formation.

The bridge only listens to the run (one more subscriber of its world batches, a few a second), so
the run is unchanged: lockstep still equals the reference. The callbacks only queue; one loop
decodes and publishes. A tick's ``cmd`` (the world velocity applied from it to the next tick) is
published when the next tick arrives. A topic that no subscriber matches at that moment (Zenoh's
matching status) is neither built nor serialized: with nobody listening the bridge costs almost
nothing, and its sequence numbers count the samples it sent. The bridge exits 0 once the coordinator has been seen and
is gone (and what it sent is published), 4 when no coordinator shows up within
``--wait-coordinator``, 128 + N on signal N.
"""

from __future__ import annotations

import queue
import signal
import time
from dataclasses import dataclass
from types import FrameType
from typing import TYPE_CHECKING, Any

import numpy as np

from formation.errors import stderr_line
from formation.model import FormationModel
from protocol import codec
from protocol.telemetry import WorldRows, decode_world
from ros2 import rmw
from ros2.messages import DEFAULT_PREFIX, Channel, RobotView, TickMessages, channels, serialize, type_hash
from transport.keys import KeySpace
from transport.liveliness import declare_token, watch_tokens

if TYPE_CHECKING:
    import zenoh

    from transport.session import SessionOptions

#: World batches queued at most (more are dropped and counted: the bridge must never slow the run).
QUEUE_LIMIT = 10_000
#: After the coordinator is gone, publish what is still queued, waiting this long (s) for stragglers.
DRAIN_S = 0.5
#: The bridge's node id within its session, and the first entity id of its publishers.
NODE_ID = 0
FIRST_ENTITY_ID = 1


@dataclass(frozen=True)
class BridgeConfig:
    """How the bridge runs (built from the CLI by :mod:`ros2.commands`)."""

    keys: KeySpace
    domain: int = 0
    prefix: str = DEFAULT_PREFIX
    node: str = "formation_bridge"
    rate_hz: float | None = None
    wait_coordinator_s: float = 60.0


class Publication:
    """One ROS 2 publisher over Zenoh: its data key, liveliness token, GID and sequence numbers."""

    def __init__(self, session: zenoh.Session, config: BridgeConfig, session_id: str, entity_id: int,
                 channel: Channel) -> None:
        self.channel = channel
        digest = type_hash(channel.msgtype)
        self.key = rmw.data_key(config.domain, channel.topic, channel.msgtype, digest)
        self.token_key = rmw.entity_token("MP", config.domain, session_id, NODE_ID, entity_id, config.node,
                                          channel.topic, channel.msgtype, digest, rmw.QoS(depth=channel.depth))
        self.gid = rmw.gid_of(self.token_key)
        self.sequence = 0
        import zenoh

        # BLOCK, not rmw_zenoh's DROP for keep-last: every subscriber gets every tick, and a slow
        # one holds back only the bridge (off the run's path), whose inbox is bounded.
        self.publisher = session.declare_publisher(self.key, congestion_control=zenoh.CongestionControl.BLOCK)
        self.token = declare_token(session, self.token_key)

    def matched(self) -> bool:
        """Whether some subscriber matches the data key now (a message nobody would get is not built)."""
        status: Any = self.publisher.matching_status  # (a MatchingStatus in zenoh 1.10; its stub says bool)
        return bool(getattr(status, "matching", status))

    def put(self, payload: bytes) -> None:
        """Publish one CDR payload with its attachment (sequence numbers from 1, source time now)."""
        self.sequence += 1
        self.publisher.put(payload, attachment=rmw.attachment(self.sequence, time.time_ns(), self.gid))


class BridgeProcess:
    """The bridge on an open session; :meth:`run` returns the exit code."""

    def __init__(self, model: FormationModel, config: BridgeConfig, session: zenoh.Session) -> None:
        self.model, self.config, self.session, self.keys = model, config, session, config.keys
        self.n, self.d = model.n, model.d
        self.dt = float(model.spec.run.dt)
        self.width = RobotView(model).width
        self.factory = TickMessages(model, config.prefix)
        self.inbox: queue.Queue[tuple[str, Any]] = queue.Queue(QUEUE_LIMIT)
        self.dropped = 0
        self.garbage = 0
        self.coordinator_seen = False
        self.coordinator_gone_at: float | None = None
        self.signals: list[int] = []
        self.pending: tuple[int, np.ndarray, np.ndarray | None] | None = None  # the last tick, awaiting the next
        self.due = -np.inf  # simulated time (s) from which the next instant is published (--rate)
        self.published = 0  # instants published

    def _queue(self, kind: str, a: Any) -> None:
        try:
            self.inbox.put_nowait((kind, a))
        except queue.Full:
            self.dropped += 1

    def _on_signal(self, signum: int, _frame: FrameType | None) -> None:
        self.signals.append(signum)
        self._queue("wake", None)

    def declare(self) -> None:
        """The node token, then one publisher (data key + token) per topic."""
        session_id = str(self.session.zid())
        c = self.config
        self.node_token = declare_token(self.session, rmw.node_token(c.domain, session_id, NODE_ID, c.node))
        self.publications = {ch.topic: Publication(self.session, c, session_id, FIRST_ENTITY_ID + e, ch)
                             for e, ch in enumerate(channels(self.model, c.prefix, clock=True))}

    def run(self) -> int:
        s, k = self.session, self.keys
        previous = {signum: signal.signal(signum, self._on_signal) for signum in (signal.SIGINT, signal.SIGTERM)}
        try:
            s.declare_subscriber(k.world, lambda sample: self._queue("world", sample.payload.to_bytes()))
            watch_tokens(s, k.alive_coordinator, lambda _key, alive: self._queue("coordinator", alive))
            self.declare()  # (last: once the ROS graph sees the bridge, it listens to the run)
            print(f"formation ros2: run {k.run_id!r} on ROS domain {self.config.domain} as node "
                  f"{self.config.node!r}, {len(self.publications)} topics", flush=True)  # (formation run waits for it)
            code, message = self._work()
        finally:
            for signum, handler in previous.items():
                signal.signal(signum, handler)
        if self.dropped or self.garbage:
            stderr_line(f"formation: warning: ros2 bridge: {self.dropped} world batches dropped (could not keep "
                        f"up), {self.garbage} unreadable")
        if message:
            stderr_line(f"formation: error: {message}")
        return code

    def _work(self) -> tuple[int, str | None]:
        started = time.monotonic()
        while True:
            if self.signals:
                return 128 + self.signals[0], None
            now = time.monotonic()
            gone = self.coordinator_gone_at
            if not self.coordinator_seen and now - started > self.config.wait_coordinator_s:
                return 4, (f"ros2 bridge: no coordinator for run {self.keys.run_id!r} within "
                           f"{self.config.wait_coordinator_s:g} s")
            try:
                kind, a = self.inbox.get(timeout=DRAIN_S if gone is not None else 0.1)
            except queue.Empty:
                if gone is not None:
                    self._finish()
                    return 0, None
                continue
            if kind == "world":
                try:
                    rows = decode_world(a, self.n, self.d, self.width)
                except codec.MessageError:
                    self.garbage += 1
                    continue
                self._rows(rows)
            elif kind == "coordinator":
                if a:
                    self.coordinator_seen, self.coordinator_gone_at = True, None
                elif self.coordinator_seen:
                    self.coordinator_gone_at = now

    def _rows(self, rows: WorldRows) -> None:
        for b in range(len(rows.ticks)):
            tick = int(rows.ticks[b])
            p = rows.p[b]
            state = rows.s[b] if rows.s is not None else None
            if self.pending is not None:
                k0, p0, s0 = self.pending
                if tick <= k0:
                    continue  # (a repeated or older row)
                self._publish(k0, p0, s0, (p - p0) / ((tick - k0) * self.dt))
            self.pending = (tick, p.copy(), state.copy() if state is not None else None)

    def _finish(self) -> None:
        if self.pending is not None:
            k0, p0, s0 = self.pending
            self.due = -np.inf  # (the last instant is always published)
            self._publish(k0, p0, s0, None)
            self.pending = None

    def _publish(self, tick: int, p: np.ndarray, state: np.ndarray | None, velocity: np.ndarray | None) -> None:
        t = tick * self.dt
        if t < self.due - 1e-9:
            return
        if self.config.rate_hz is not None:
            self.due = t + 1.0 / self.config.rate_hz
        pubs = self.publications
        wanted = {topic for topic, pub in pubs.items() if pub.matched()}
        if "/clock" in wanted:
            pubs["/clock"].put(serialize(self.factory.clock(t), "rosgraph_msgs/msg/Clock"))
        if wanted:
            for channel, msg in self.factory.messages(t, p, state, velocity, wanted):
                pubs[channel.topic].put(serialize(msg, channel.msgtype))
        self.published += 1


def run_bridge(model: FormationModel, config: BridgeConfig, session_options: SessionOptions) -> int:
    """Open the session, bridge the run, always close the session; returns the exit code."""
    from transport.session import open_session

    with open_session(session_options) as session:
        return BridgeProcess(model, config, session).run()
