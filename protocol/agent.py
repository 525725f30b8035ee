"""The agent's protocol as a state machine without I/O (the model is h11's ``Connection``).

:class:`AgentCore` is fed with what arrives (payload bytes, the time, liveliness changes) and
returns what to send (:class:`Publish`, :class:`Ask`, :class:`Answer`, :class:`Exit`); it never
touches a socket, a session or the clock. ``agents/process.py`` is the thin Zenoh shell around
it; the tests drive it directly with a fake clock.

Data path, per tick ``k`` (``docs/protocol.md``):

* the coordinator's truth ``p_i(k)`` arrives (with the robot's state beyond position, e.g. the
  unicycle's heading, which turns the frame of an agent without a compass): the agent publishes
  its position for tick ``k`` once, on its own key (with the control law's exchange state
  ``x_i(k)``), and keeps it in a short history that answers neighbours' recovery queries;
* the neighbours' positions arrive by subscription and are kept per neighbour: that history
  serves ``delay.steps`` (a reading for tick ``k`` is the neighbour's sample of ``max(k - tau, 0)``),
  so a delayed run costs no extra message;
* when the readings are in (:class:`LockstepRounds`) or at the sampling instant
  (:class:`RealtimeRounds`), the sensor (local frame, noise, loss with hold) and the control law
  compute the command, which is published.

Times are monotonic seconds (the shell's ``time.perf_counter()``); ``wall_offset`` turns them
into the wall-clock stamps carried by messages (``time.time() - time.perf_counter()`` at start).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, NamedTuple

from formation.model import FormationModel
from formation.sensing import Sensor, SensorStreams
from formation.spec import Mode
from protocol import codec
from protocol.controller import LocalController
from protocol.outage import ROUTER_OUTAGE_GRACE_S, OutageWatch
from protocol.samples import Samples
from protocol.telemetry import TelemetryBuffer

#: Extra ticks of own and neighbour samples kept beyond ``delay.steps`` (lockstep).
HISTORY_MARGIN = 8
#: Extra ticks kept in real time (samples may be late by several periods).
REALTIME_MARGIN = 64
#: Lockstep: ask a neighbour for a sample that has not arrived after this long (s), then back off.
RECOVER_AFTER_S = 0.2
#: Longest wait between two recovery queries for the same reading (s).
RECOVER_MAX_S = 1.0
#: Real time: the sampling instant of tick ``k`` is at most this fraction of a period after its
#: truth *arrived*. Until this round it counted from the truth's sending stamp, so that a late
#: truth's command would still make the next instant; but then the truth's own latency came out of
#: the time left for the neighbours' samples. Interleaved on 2 cores, medians of 3 runs: 10 agents
#: lost 9.4 % of their readings that way and 0.8-1.8 % counted from the arrival, with stale commands
#: 1.4-2.1 % and 1.7 % (docs/distributed.md has the rest, with a mix of the two, which did worse).
SAMPLE_WITHIN = 0.5
#: After the coordinator's token vanished, wait this long for it to come back (s).
COORDINATOR_GRACE_S = 2.0
#: After the end of the run, wait at most this long for the coordinator to leave (s).
END_LINGER_S = 3.0
#: Most deferred queries kept at once (more are refused: a flood cannot grow memory).
MAX_PENDING_QUERIES = 256
#: A truth or neighbour sample this many ticks away from the newest truth is rejected (real time).
REALTIME_WINDOW = 1000

Topic = Literal["position", "command", "report", "telemetry"]


class Publish(NamedTuple):
    """Put ``payload`` on this agent's key of ``topic``."""

    topic: Topic
    payload: bytes


class Ask(NamedTuple):
    """Query neighbour slot ``slot``'s history for its sample of ``tick`` (recovery)."""

    slot: int
    tick: int


#: A query of this agent's history, as the core knows it: an opaque number the shell gave it (the
#: shell keeps the live query object under it).
QueryId = int


class Answer(NamedTuple):
    """Answer the query ``query``: with ``payload``, or refuse it with ``reason``."""

    query: QueryId
    payload: bytes | None
    reason: str = ""


class Exit(NamedTuple):
    """Leave: the process exits with ``code`` (and prints ``message`` as an error line when given)."""

    code: int
    message: str | None = None


Output = Publish | Ask | Answer | Exit


class Identity(NamedTuple):
    """The process an agent runs in, for its report (the shell's ``os.getpid()``, ...)."""

    pid: int
    ppid: int
    host: str


#: The identity of a core driven without a process of its own (tests, benchmarks).
NO_PROCESS = Identity(0, 0, "")


@dataclass(frozen=True)
class AgentView:
    """What the shell reads of the core: its neighbours (slot order), how the run ended for it
    (``ended``: the coordinator's ``end`` or ``abort``, None while it runs), the layout of the
    neighbours' position records (``d`` dims, ``exchange_lengths`` floats of exchange each), and
    whether a round is sampled at an instant after its truth (real time: the shell waits for it)."""

    neighbour_ids: tuple[int, ...]
    ended: str | None
    d: int
    exchange_lengths: tuple[int, ...]
    samples_at_instant: bool = False


@dataclass
class AgentStats:
    """Counters and timing samples of one agent (the end-of-run report)."""

    rejected: int = 0
    refused_queries: int = 0
    retries: int = 0  # recovery queries sent
    recovered: int = 0  # samples that came back by a recovery query
    rounds: int = 0
    stale: int = 0  # real time: readings taken from a sample older than wanted
    skipped: int = 0  # real time: ticks whose sampling instant never came (superseded by the next truth)
    superseded_truths: int = 0  # real time: truths that came after a newer one (the shell hands them in newest first)
    readings: int = 0  # readings taken (rounds x neighbours)
    truth_latency_ms: Samples = field(default_factory=Samples)
    reading_age_ms: Samples = field(default_factory=Samples)
    sample_wait_ms: Samples = field(default_factory=Samples)


class _Inbox:
    """The samples received from one neighbour: tick -> decoded :class:`~protocol.codec.Position`."""

    __slots__ = ("keep", "samples", "used")

    def __init__(self, keep: int) -> None:
        self.keep = keep
        self.samples: dict[int, codec.Position] = {}
        self.used = -1  # tick of the sample the last reading was taken from

    def add(self, msg: codec.Position) -> None:
        samples = self.samples
        samples[msg.tick] = msg
        samples.pop(msg.tick - self.keep, None)
        if len(samples) > 2 * self.keep:  # ticks were skipped: trim the oldest
            for old in sorted(samples)[: len(samples) - self.keep]:
                del samples[old]

    def newest_up_to(self, tick: int) -> codec.Position | None:
        """The newest sample with a tick <= ``tick`` (None if there is none)."""
        samples = self.samples
        hit = samples.get(tick)
        if hit is not None or not samples:
            return hit
        older = [t for t in samples if t <= tick]
        return samples[max(older)] if older else None


class LockstepRounds:
    """Lockstep: tick ``k``'s command is computed once every live neighbour's sample of
    ``max(k - tau, 0)`` is in. A sample still missing :data:`RECOVER_AFTER_S` later is asked
    for (:class:`Ask`), with doubling waits up to :data:`RECOVER_MAX_S`."""

    mode: Mode = "lockstep"
    #: How many ticks a truth or a sample may be away from the newest truth.
    ticks_away = 1
    #: Ticks of history kept beyond ``delay.steps``.
    margin = HISTORY_MARGIN

    def __init__(self, dt: float) -> None:
        self.tick = -1
        self.need = 0
        self.waiting = False
        self.recover_at = math.inf
        self.backoff = RECOVER_AFTER_S

    #: the shell need not wait for a sampling instant after a truth (the round completes on the samples)
    instant = False

    def older_truth(self, core: AgentCore, k: int) -> None:
        """Truth ``k`` came again (the coordinator missed our command, or a neighbour our position):
        publish them again."""
        if k == core.newest:
            core.out.append(Publish("position", core.history[k]))
            if k == core.last_command_tick and core.last_command is not None:
                core.out.append(Publish("command", core.last_command))

    def start(self, core: AgentCore, k: int, now: float) -> None:
        self.tick, self.need, self.waiting = k, max(k - core.tau, 0), True
        self.backoff = RECOVER_AFTER_S
        self.recover_at = now + RECOVER_AFTER_S
        self.try_complete(core, now)

    def arrived(self, core: AgentCore, tick: int, now: float) -> None:
        if self.waiting and tick == self.need:
            self.try_complete(core, now)

    def try_complete(self, core: AgentCore, now: float) -> None:
        need, inboxes, lost = self.need, core.inboxes, core.lost
        chosen: list[codec.Position | None] = []
        for s, box in enumerate(inboxes):
            msg = box.samples.get(need)
            if msg is None and s not in lost:
                return  # still waiting for this one
            chosen.append(msg)  # (None: a lost neighbour, held by the sensor)
        self.waiting = False
        self.recover_at = math.inf
        arrived = None if not lost else [s not in lost for s in range(core.k)]
        core.act(self.tick, chosen, arrived, now)

    def timer(self, core: AgentCore, now: float) -> None:
        if not self.waiting or now < self.recover_at:
            return
        for s, box in enumerate(core.inboxes):
            if self.need not in box.samples and s not in core.lost:
                core.out.append(Ask(s, self.need))
                core.stats.retries += 1
        self.backoff = min(2.0 * self.backoff, RECOVER_MAX_S)
        self.recover_at = now + self.backoff

    def deadline(self) -> float:
        return self.recover_at

    def truth_latency(self, core: AgentCore, sent: float, now: float) -> None:
        """A new truth, sent at wall time ``sent``, arrived at ``now`` (lockstep does not time it)."""

    def nearest(self, history: dict[int, bytes], tick: int) -> bytes | None:
        """The answer to a query of ``tick`` missing from the history: none (it is kept until it comes)."""
        return None

    def report(self, stats: AgentStats) -> dict[str, Any]:
        """The strategy's part of the end-of-run report."""
        return {}


class RealtimeRounds:
    """Real time: tick ``k`` is sampled when every live neighbour's sample of ``max(k - tau, 0)``
    is in, or :data:`SAMPLE_WITHIN` of a period after the truth arrived, whichever comes first.
    The instant depends on this process's clock alone (the truth's wall-clock stamp only measures
    its latency), so agents on other hosts need no synchronised clocks for it.

    A reading is then the newest sample received with a tick up to the one wanted (zero-order
    hold): fresh if it is that tick, *stale* if older but newer than the last reading taken, and
    *lost* (held) if nothing newer came. A truth that arrives before the previous tick was sampled
    supersedes it (``skipped``). Nothing is sampled before one sample of every neighbour is in.
    """

    mode: Mode = "realtime"
    ticks_away = REALTIME_WINDOW
    margin = REALTIME_MARGIN

    def __init__(self, dt: float) -> None:
        self.window = SAMPLE_WITHIN * dt
        self.tick = -1
        self.need = 0
        self.open = False
        self.opened_at = 0.0
        self.sample_at = math.inf

    #: the round of a truth is sampled at an instant (the shell's truth thread waits for it)
    instant = True

    def older_truth(self, core: AgentCore, k: int) -> None:
        """Truth ``k`` came after a newer one (the shell hands a batch in newest first): nothing to do."""
        core.stats.superseded_truths += 1

    def start(self, core: AgentCore, k: int, now: float) -> None:
        """Tick ``k``'s truth arrived at ``now`` (monotonic)."""
        if self.open:
            core.stats.skipped += 1
        self.tick, self.need, self.open = k, max(k - core.tau, 0), True
        self.opened_at = now
        self.sample_at = now + self.window
        self.arrived(core, self.need, now)

    def arrived(self, core: AgentCore, tick: int, now: float) -> None:
        if not self.open or tick != self.need:
            return
        need, lost = self.need, core.lost
        for s, box in enumerate(core.inboxes):
            if need not in box.samples and s not in lost:
                return
        self.sample(core, now)

    def timer(self, core: AgentCore, now: float) -> None:
        if self.open and now >= self.sample_at:
            self.sample(core, now)

    def deadline(self) -> float:
        return self.sample_at if self.open else math.inf

    def sample(self, core: AgentCore, now: float) -> None:
        self.open = False
        self.sample_at = math.inf
        need, stats = self.need, core.stats
        chosen = [box.newest_up_to(need) for box in core.inboxes]
        if core.stats.rounds == 0 and any(c is None for c in chosen):
            stats.skipped += 1  # nothing to hold yet: wait for one sample of every neighbour
            return
        wall = now + core.wall_offset
        taken: list[codec.Position | None] = []
        arrived: list[bool] = []
        for s, (box, msg) in enumerate(zip(core.inboxes, chosen, strict=True)):
            if msg is None or msg.tick <= box.used or s in core.lost:
                taken.append(None)  # nothing new: held by the sensor
                arrived.append(False)
                continue
            box.used = msg.tick
            taken.append(msg)
            arrived.append(True)
            if msg.tick < need:
                stats.stale += 1
            stats.reading_age_ms.push(1e3 * (wall - msg.sent))
        stats.sample_wait_ms.push(1e3 * (now - self.opened_at))
        core.act(self.tick, taken, arrived, now)

    def truth_latency(self, core: AgentCore, sent: float, now: float) -> None:
        core.truth_latency_ms = 1e3 * (now + core.wall_offset - sent)
        core.stats.truth_latency_ms.push(core.truth_latency_ms)

    def nearest(self, history: dict[int, bytes], tick: int) -> bytes | None:
        """The newest sample up to ``tick`` (else the oldest there is): a late reading, held."""
        if not history:
            return None
        below = [t for t in history if t <= tick]
        return history[max(below) if below else min(history)]

    def report(self, stats: AgentStats) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for name in ("truth_latency_ms", "reading_age_ms", "sample_wait_ms"):
            out |= getattr(stats, name).report(name)
        return out


Rounds = LockstepRounds | RealtimeRounds
#: The strategy of each mode, made with the control period ``dt`` (s).
ROUNDS: dict[Mode, Callable[[float], Rounds]] = {"lockstep": LockstepRounds, "realtime": RealtimeRounds}


class AgentCore:
    """One agent's protocol logic. Feed it with the ``on_*`` methods; each returns the outputs.

    ``model`` is the compiled spec and ``agent_id`` this agent (of run ``run_id``, named in the
    messages); ``via_router`` says whether the
    process is a router's client (router outages are then told from lost processes, see
    :mod:`protocol.outage`); ``wait_coordinator_s`` bounds the wait for a coordinator (s);
    ``started`` is the monotonic time the process started; ``identity`` the process, for the
    report. Neighbour *slots* are the neighbours in ascending id order (:attr:`neighbour_ids`).
    The mode's behaviour is its strategy's (:data:`ROUNDS`), chosen by the first truth.
    """

    def __init__(self, model: FormationModel, agent_id: int, *, started: float, wall_offset: float,
                 run_id: str = "default", via_router: bool = True, wait_coordinator_s: float = 60.0,
                 telemetry: TelemetryBuffer | None = None, identity: Identity = NO_PROCESS) -> None:
        spec = model.spec
        self.id = agent_id
        self.run_id = run_id
        self.d = model.d
        self.dt = spec.run.dt
        self.ticks = spec.run.ticks
        self.tau = spec.delay.steps
        neighbourhood = model.neighbourhood(agent_id)
        self.neighbour_ids: tuple[int, ...] = neighbourhood.ids
        self.k = len(self.neighbour_ids)
        row = model.index_of(agent_id)
        self.sensor = Sensor(model.frames[row].copy(),
                             SensorStreams(spec.run.seed, agent_id, self.k, self.d, spec.noise.position_sigma,
                                           spec.loss.probability))
        # the robot model: its state beyond position comes with each truth; a unicycle without a compass
        # senses in its body frame, which turns with the heading of its truth
        self.state_width = model.robot.width
        self.frame_of = model.robot.agent_frame(row)
        self.controller = LocalController.for_agent(neighbourhood)
        self.exchange_lengths = self.controller.neighbour_exchange_lengths  # (k,) floats each neighbour sends
        self.exchanging = self.controller.exchange_length > 0 or any(self.exchange_lengths)
        self.wall_offset = wall_offset
        self.started = started
        self.wait_coordinator_s = wait_coordinator_s
        self.watch = OutageWatch(via_router)
        self.telemetry = telemetry
        self.stats = AgentStats()
        self.identity = identity
        self.rounds: Rounds | None = None  # the first truth decides
        self.window = 1  # how many ticks a truth or a sample may be away from the newest truth
        self.keep = self.tau + HISTORY_MARGIN
        self.inboxes = [_Inbox(self.keep) for _ in range(self.k)]
        self.fresh: list[Sequence[float]] = [(0.0,) * self.d] * self.k  # the last reading of each slot
        self.fresh_exchange: list[tuple[float, ...]] = [(0.0,) * n for n in self.exchange_lengths]  # and its exchange
        self.lost: set[int] = set()  # slots of neighbours the coordinator declared lost
        self.newest = -1
        self.own: tuple[float, ...] = (0.0,) * self.d
        self.history: dict[int, bytes] = {}  # tick -> the position payload published for it
        self.pending: dict[int, list[QueryId]] = {}  # lockstep: tick -> queries waiting for it
        self.n_pending = 0
        self.last_command: bytes | None = None
        self.last_command_tick = -1
        self.coordinator_seen = False
        self.coordinator_gone_at: float | None = None
        self.ended: str | None = None
        self.ended_at = math.inf
        self.truth_latency_ms = math.nan  # of the newest truth (real time)
        self.out: list[Output] = []

    @property
    def mode(self) -> Mode | None:
        return None if self.rounds is None else self.rounds.mode

    def view(self) -> AgentView:
        """What the shell may read of the core."""
        return AgentView(self.neighbour_ids, self.ended, self.d, tuple(self.exchange_lengths),
                         self.rounds is not None and self.rounds.instant)

    def _take(self) -> list[Output]:
        out, self.out = self.out, []
        return out

    # ------------------------------------------------------------------ the data path

    def on_truth(self, data: bytes, now: float) -> list[Output]:
        """The coordinator's truth of this agent (its own world position at a tick)."""
        try:
            msg = codec.decode_truth(data, self.d, self.id, self.state_width)
        except codec.MessageError:
            self.stats.rejected += 1
            return []
        k = msg.tick
        rounds = self.rounds
        if rounds is None:  # the first truth decides the mode
            rounds = self.rounds = ROUNDS[msg.mode](self.dt)
            self.window = rounds.ticks_away
            self.keep = self.tau + rounds.margin
            for box in self.inboxes:
                box.keep = self.keep
        window = self.window
        if k > self.ticks or not self.newest - window <= k <= self.newest + window:
            self.stats.rejected += 1
            return []
        if k <= self.newest:
            rounds.older_truth(self, k)
            return self._take()
        rounds.truth_latency(self, msg.sent, now)
        if msg.lost:
            self._mark_lost(msg.lost)
        self.newest, self.own = k, msg.position
        if self.frame_of is not None:
            self.sensor.rows = self.frame_of(msg.state)
        data = codec.position_payload(k, self.id, msg.position, now + self.wall_offset, self.controller.exchange)
        self.out.append(Publish("position", data))
        self._keep_own(k, data)
        rounds.start(self, k, now)
        return self._take()

    def _keep_own(self, k: int, data: bytes) -> None:
        history = self.history
        history[k] = data
        history.pop(k - self.keep, None)
        if len(history) > 2 * self.keep:
            for old in sorted(history)[: len(history) - self.keep]:
                del history[old]
        waiting = self.pending.pop(k, None)
        if waiting:
            self.n_pending -= len(waiting)
            self.out.extend(Answer(q, data) for q in waiting)

    def on_position(self, slot: int, data: bytes, now: float, recovered: bool = False) -> list[Output]:
        """A sample of neighbour slot ``slot`` (by subscription, or ``recovered`` by a query)."""
        try:
            msg = codec.decode_position(data, self.d, self.neighbour_ids[slot], self.exchange_lengths[slot])
        except codec.MessageError:
            self.stats.rejected += 1
            return []
        k = msg.tick
        if k > self.ticks or k > self.newest + self.window + 1:  # a neighbour is at most one tick ahead
            self.stats.rejected += 1
            return []
        box = self.inboxes[slot]
        if k in box.samples or k < self.newest - self.keep:
            return []  # a duplicate, or too old to matter
        box.add(msg)
        if recovered:
            self.stats.recovered += 1
        if self.rounds is not None:
            self.rounds.arrived(self, k, now)
        return self._take()

    def act(self, k: int, samples: list[codec.Position | None], arrived: list[bool] | None, now: float) -> None:
        """Sense, compute and publish tick ``k``'s command from one sample per neighbour slot (None:
        nothing new, held; ``arrived`` None: every reading is fresh)."""
        if arrived is None:
            readings: list[Sequence[float]] = [m.position for m in samples]  # type: ignore[union-attr]
        else:
            readings = [self.fresh[s] if m is None else m.position for s, m in enumerate(samples)]
        self.fresh = readings
        sensor = self.sensor
        z = sensor.sense(k, self.own, readings, arrived)
        if self.exchanging:  # a reading and its exchange travel in one message: held together
            exchanges = [self.fresh_exchange[s] if m is None else m.exchange for s, m in enumerate(samples)]
            self.fresh_exchange = exchanges
            u = self.controller.command(z, sensor.hold_exchange(exchanges))
        else:
            u = self.controller.command(z)
        limit = codec.VALUE_LIMIT
        if not all(-limit < x < limit for x in u):  # diverging: send the wire's limit; the coordinator stops the run
            u = [min(max(x, -limit), limit) for x in u]
        s = self.stats
        data = codec.command_payload(k, self.id, u, now + self.wall_offset, s.stale, sensor.lost_total)
        self.out.append(Publish("command", data))
        self.last_command, self.last_command_tick = data, k
        s.rounds += 1
        s.readings += self.k
        if self.telemetry is not None:
            batch = self.telemetry.add(k, z, sensor.delivered, u, now, sensor.lost_total, s.stale,
                                       self.truth_latency_ms)
            if batch is not None:
                self.out.append(Publish("telemetry", batch))

    # ------------------------------------------------------------------ queries of this agent's history

    def on_query(self, parameters: str, query: QueryId) -> list[Output]:
        """A query of this agent's history: ``"ping"`` (discovery) or ``"tick=K"``.

        Answered from the history, refused (with a reason), or in lockstep kept until tick ``K``'s
        truth arrives (then answered by :meth:`on_truth`).
        """
        if parameters == "ping":
            return [Answer(query, b"")]
        text = parameters[5:] if parameters.startswith("tick=") else ""
        tick = int(text) if text.isdigit() and len(text) <= 9 else -1
        if tick < 0 or tick > self.ticks:
            self.stats.rejected += 1
            return [Answer(query, None, "bad tick")]
        data = self.history.get(tick)
        if data is None and self.rounds is not None:
            data = self.rounds.nearest(self.history, tick)
        if data is not None:
            return [Answer(query, data)]
        if self.history and tick < min(self.history):
            self.stats.rejected += 1
            return [Answer(query, None, "tick expired")]
        if tick > self.newest + 2:
            self.stats.rejected += 1
            return [Answer(query, None, "tick not available")]
        if self.n_pending >= MAX_PENDING_QUERIES:
            self.stats.refused_queries += 1
            return [Answer(query, None, "busy")]
        self.pending.setdefault(tick, []).append(query)
        self.n_pending += 1
        return []

    # ------------------------------------------------------------------ run control and liveliness

    def on_control(self, data: bytes, now: float) -> list[Output]:
        """A control message of the coordinator (``end``, ``abort``, ``lost``)."""
        try:
            msg = codec.decode_control(data)
        except codec.MessageError:
            self.stats.rejected += 1
            return []
        if msg.op == "lost":
            if self.id in msg.agents:
                return [Exit(4, f"agent {self.id}: declared lost by the coordinator at tick {msg.tick}; stopping")]
            self._mark_lost(msg.agents)
            if self.rounds is not None:
                self.rounds.arrived(self, self.rounds.need, now)  # a round may only have waited for them
            return self._take()
        if self.ended is None:
            self.ended, self.ended_at = msg.op, now
            if self.telemetry is not None:
                batch = self.telemetry.flush()
                if batch is not None:
                    self.out.append(Publish("telemetry", batch))
        self.out.append(Publish("report", self.report()))  # (again, if the coordinator asks again)
        return self._take()

    def _mark_lost(self, agents: Sequence[int]) -> None:
        for s, j in enumerate(self.neighbour_ids):
            if j in agents:
                self.lost.add(s)

    def on_coordinator(self, alive: bool, router_up: bool, now: float) -> list[Output]:
        """The coordinator's liveliness token appeared (``alive``) or vanished."""
        if alive:
            self.coordinator_seen = True
            self.coordinator_gone_at = None
        elif self.coordinator_seen:
            self.coordinator_gone_at = now
            self.watch.observe(router_up, now)
        return self.on_timer(now, router_up)

    def on_signal(self, signum: int, now: float = 0.0) -> list[Output]:
        """SIGINT/SIGTERM: leave (exit 0 once the coordinator has ended the run; ``now`` is unused)."""
        return [Exit(0 if self.ended == "end" else 128 + signum)]

    def on_timer(self, now: float, router_up: bool) -> list[Output]:
        """Time has passed: recovery queries, the sampling instant, the coordinator's liveliness."""
        if self.rounds is not None and self.ended is None:
            self.rounds.timer(self, now)
        self.watch.observe(router_up, now)
        gone = self.coordinator_gone_at
        if self.ended is not None:
            if gone is not None or now >= self.ended_at + END_LINGER_S:
                self.out.append(Exit(0))
            return self._take()
        if not self.coordinator_seen and now - self.started > self.wait_coordinator_s:
            return [Exit(4, f"agent {self.id}: no coordinator for run {self.run_id!r} within "
                            f"{self.wait_coordinator_s:g} s")]
        if (gone is not None and now >= self.watch.deadline(gone, COORDINATOR_GRACE_S)) or (
                self.watch.away_for(now) >= ROUTER_OUTAGE_GRACE_S):  # (a router that stays away: see protocol.outage)
            return [Exit(4, f"agent {self.id}: the coordinator of run {self.run_id!r} was lost at tick "
                            f"{max(self.newest, 0)}; stopping")]
        return self._take()

    def on_deadline(self, now: float) -> list[Output]:
        """:meth:`next_deadline` has come: the strategy's timers only (a recovery query, the real-time
        sampling instant). The shell calls this between the full :meth:`on_timer` turns, which it
        makes every housekeeping period: a deadline comes every tick in real time."""
        if self.rounds is not None and self.ended is None:
            self.rounds.timer(self, now)
        return self._take()

    def next_deadline(self) -> float:
        """The monotonic time by which :meth:`on_deadline` must be called next (inf: no hurry)."""
        return math.inf if self.rounds is None or self.ended is not None else self.rounds.deadline()

    def close(self) -> list[Output]:
        """Refuse every query still waiting (the agent is stopping)."""
        out: list[Output] = [Answer(q, None, "agent stopping") for qs in self.pending.values() for q in qs]
        self.pending.clear()
        self.n_pending = 0
        return out

    # ------------------------------------------------------------------ the end-of-run report

    def report(self) -> bytes:
        s = self.stats
        stats: dict[str, Any] = {
            "rounds": s.rounds, "retries": s.retries, "recovered": s.recovered,
            "refused_queries": s.refused_queries, "stale": s.stale, "overruns": s.skipped, "readings": s.readings,
            "superseded_truths": s.superseded_truths,
        }
        if self.rounds is not None:
            stats |= self.rounds.report(s)
        if self.telemetry is not None:
            stats["telemetry_batches"] = self.telemetry.batches
        who = self.identity
        report = codec.Report(agent=self.id, pid=who.pid, ppid=who.ppid, host=who.host,
                              rejected=s.rejected, lost_readings=self.sensor.lost_total, stats=stats)
        return codec.encode(report)
