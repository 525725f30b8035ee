"""The coordinator's protocol as a state machine without I/O: ground truth, ticks, liveliness.

:class:`CoordinatorCore` owns the world-frame truth. It is fed with the agents' commands and
reports (payload bytes), their liveliness tokens, signals and the time, and returns what to
send: each agent's truth (:class:`TruthOut`), control messages (:class:`ControlOut`), lines of
the run's log (:class:`EventOut`). ``coordinator/world.py`` is the thin Zenoh shell around it.

Phases: ``waiting`` (for every agent's token, and the recorder's when one is expected, then
tick 0) -> ``running`` -> ``finishing`` (the end or abort is announced and the agents' reports
are collected, bounded in time) -> ``flushing`` (with a recorder: it is asked to write everything
sent to it, bounded in time) -> ``done``.

The world truth travels to the recorder in batches (:class:`protocol.telemetry.WorldBuffer`,
:class:`WorldOut`); the recorder's liveliness is watched like an agent's, but losing it only
logs a warning: the run goes on.

The two timing modes are two strategies:

* :class:`LockstepTicks`: tick ``k + 1`` starts when the command of every live agent for tick
  ``k`` is in; a truth whose command is missing after :data:`RESEND_AFTER_S` is put again, and a
  tick still incomplete after ``tick_timeout_s`` ends the run (exit 4). Deterministic: the
  trajectory equals the reference simulator's bit for bit.
* :class:`RealtimeTicks`: tick ``k`` is integrated at its instant ``t0 + (k + 1) dt`` with the
  newest command of each agent. A command that missed that instant is a *stale command*: the
  actuator keeps the last command, and the late one is applied at the next instant.

Times are monotonic seconds; ``wall_offset`` turns them into wall-clock stamps.
"""

from __future__ import annotations

import math
import signal
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal, NamedTuple

import numpy as np
from numpy.typing import NDArray

from formation.kinematics import integrate
from formation.model import FormationModel
from formation.spec import Mode
from formation.summary import CommandLag
from protocol import codec
from protocol.outage import OutageWatch
from protocol.samples import Samples
from protocol.telemetry import WorldBuffer

#: Lockstep: put the truth again to agents whose command is missing after this long (s).
RESEND_AFTER_S = 1.0
#: How long the coordinator waits for the agents' end-of-run reports (s).
REPORT_WAIT_S = 3.0
#: Re-send the end message to agents that have not reported after this long (s).
REPORT_RESEND_S = 0.5
#: Through a router, a vanished token is an agent lost only if still gone this long after (s).
LOSS_CONFIRM_S = 0.3
#: A state beyond this (m) is treated as diverged (the wire format rejects larger values).
STATE_LIMIT = codec.VALUE_LIMIT
#: How long the recorder may take to write what it was sent, once asked at the end (s).
RECORDER_FLUSH_S = 15.0

Phase = Literal["waiting", "running", "finishing", "flushing", "done"]
RecorderState = Literal["absent", "expected", "up", "lost"]
Status = Literal["completed", "agent-lost", "interrupted", "error"]
Level = Literal["DEBUG", "INFO", "WARN", "ERROR"]
FloatArray = NDArray[np.float64]


class TruthOut(NamedTuple):
    """Put ``payload`` (a truth) on the truth key of the agent in row ``row``."""

    row: int
    payload: bytes


class ControlOut(NamedTuple):
    """Put ``payload`` (a control message) on the run's control key."""

    payload: bytes


class EventOut(NamedTuple):
    """A line of the run's log at tick ``tick`` (the recording's text log; warnings also on stderr)."""

    tick: int
    text: str
    level: Level = "INFO"


class WorldOut(NamedTuple):
    """Put ``payload`` (a batch of world truth) on the run's world key (for the recorder)."""

    payload: bytes


class FlushOut(NamedTuple):
    """Ask the recorder to write everything (``payload``: what was sent) and answer with its counts."""

    payload: bytes


CoordinatorOutput = TruthOut | ControlOut | EventOut | WorldOut | FlushOut


@dataclass(frozen=True)
class Stop:
    """Why the run ended: ``status``, a one-line ``message`` and the process's ``exit_code``."""

    status: Status
    message: str
    exit_code: int


@dataclass
class CoordinatorStats:
    """Counters and timing samples of the coordinator (the summary's additions)."""

    rejected: int = 0
    ignored: int = 0
    resends: int = 0
    stale_commands: dict[int, int] = field(default_factory=dict)
    command_latency_ms: Samples = field(default_factory=Samples)
    loop_jitter_ms: Samples = field(default_factory=Samples)
    last_latency_ms: dict[int, float] = field(default_factory=dict)
    agent_counts: dict[int, tuple[int, int]] = field(default_factory=dict)  # agent -> (stale, lost) readings
    #: real time: integrations of each agent (not frozen) that were carried out, the denominator of its
    #: stale-command fraction (an integration the divergence check stopped is not one)
    integrations: dict[int, int] = field(default_factory=dict)
    #: real time: how old the command each integration used was, in periods (0: of that tick) -> count;
    #: ages of :data:`LAG_CAP` periods or more are counted under LAG_CAP
    command_lag: dict[int, int] = field(default_factory=dict)


class TrajectoryStore:
    """The kept states of a run since they were last taken: times (s), positions (n, d) m and the
    robot's state beyond position (n, S; S = ``state``, 0 for the single integrator).

    :meth:`append` (every kept tick, on the hot path) only keeps a reference to the tick's rows,
    which the coordinator never changes afterwards (each tick's state is a new list). The shell
    :meth:`take` s them every fraction of a second and appends them to ``trajectory.stream``
    (:mod:`coordinator.outputs`), so the store holds a bounded number of rows whatever the run's
    length. Without a shell taking them (the core's unit tests) every row stays:
    :meth:`arrays` and :meth:`states` are the rows not taken yet.
    """

    def __init__(self, n: int, d: int, state: int = 0) -> None:
        self.n, self.d, self.width = n, d, state
        self.stateful = state > 0
        self.count = 0  # rows appended since the start (taken or not)
        self.last_t = math.nan
        self._pending: list[tuple[float, Sequence[Sequence[float]], Sequence[Sequence[float]]]] = []

    def append(self, t: float, p: Sequence[Sequence[float]], s: Sequence[Sequence[float]] = ()) -> None:
        self._pending.append((t, p, s))
        self.last_t = t
        self.count += 1

    def take(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """The rows appended since the last take, as arrays ``t`` (m,), ``p`` (m, n, d), ``s``
        (m, n, S); they are no longer held here."""
        pending, self._pending = self._pending, []
        return self._arrays(pending)

    def _arrays(self, rows: list[tuple[float, Sequence[Sequence[float]], Sequence[Sequence[float]]]]
                ) -> tuple[FloatArray, FloatArray, FloatArray]:
        m = len(rows)
        t = np.array([r[0] for r in rows], dtype=np.float64)
        p = np.array([r[1] for r in rows], dtype=np.float64).reshape(m, self.n, self.d)
        s = (np.array([r[2] for r in rows], dtype=np.float64).reshape(m, self.n, self.width) if self.stateful
             else np.zeros((m, self.n, 0)))
        return t, p, s

    def states(self) -> FloatArray:
        """The state rows not taken yet (m, n, S)."""
        return self._arrays(self._pending)[2]

    def arrays(self) -> tuple[FloatArray, FloatArray]:
        """The rows not taken yet: ``t`` (m,) and ``p`` (m, n, d)."""
        t, p, _ = self._arrays(self._pending)
        return t, p


_BELOW_LIMIT = math.nextafter(STATE_LIMIT, 0.0)  # |u| <= this: |u| < the limit


def _within(rows: Sequence[Sequence[float]], limit: float) -> bool:
    """Whether every value of ``rows`` is in ``[-limit, limit]`` (NaN is not)."""
    for row in rows:
        for x in row:
            if not -limit <= x <= limit:
                return False
    return True


class LockstepTicks:
    """Lockstep: the next tick starts when every live agent's command for this one is in."""

    mode: Mode = "lockstep"

    def __init__(self, tick_timeout_s: float) -> None:
        self.tick_timeout_s = tick_timeout_s
        self.have: list[bool] = []
        self.missing = 0
        self.started_at = 0.0
        self.resend_at = math.inf

    def begin(self, core: CoordinatorCore, now: float) -> None:
        """Tick ``core.k`` starts (its truths are out)."""
        self.have = list(core.frozen)
        self.missing = core.n - sum(core.frozen)
        self.started_at = now
        self.resend_at = now + RESEND_AFTER_S

    def command(self, core: CoordinatorCore, row: int, cmd: codec.Command, now: float) -> None:
        k = core.k
        if cmd.tick == k and not self.have[row]:
            core.U[row] = cmd.velocity
            self.have[row] = True
            self.missing -= 1
            core.stats.agent_counts[core.ids[row]] = (cmd.stale, cmd.lost)
            if not self.missing:
                core.advance(now)
        elif cmd.tick > k or cmd.tick < k - 1:
            core.stats.rejected += 1
        else:
            core.stats.ignored += 1  # a duplicate after a re-sent truth

    def frozen(self, core: CoordinatorCore, row: int, now: float) -> None:
        """Agent ``row`` was frozen: its command is no longer awaited."""
        if not self.have[row]:
            self.have[row] = True
            self.missing -= 1
            if not self.missing:
                core.advance(now)

    def timer(self, core: CoordinatorCore, now: float) -> None:
        if now - self.started_at > self.tick_timeout_s:
            missing = [core.ids[r] for r in range(core.n) if not self.have[r]]
            core.halt(Stop("error", f"tick {core.k}: no command from agent(s) {', '.join(map(str, missing))} "
                                    f"within {self.tick_timeout_s:g} s", 4), now)
        elif now >= self.resend_at:
            rows = [r for r in range(core.n) if not self.have[r]]
            core.publish_truth(core.k, now, rows)
            core.stats.resends += len(rows)
            self.resend_at = now + RESEND_AFTER_S

    def deadline(self, core: CoordinatorCore) -> float:
        return min(self.resend_at, self.started_at + self.tick_timeout_s)


#: Command ages (periods) of at least this many are counted together (:attr:`CoordinatorStats.command_lag`).
LAG_CAP = 100
#: Above this share of stale commands a real-time divergence names them as its likely cause.
STALE_BLAME = 0.01


def lag_summary(histogram: dict[int, int]) -> CommandLag:
    """``median``, ``p99`` and ``max`` of the command ages (periods) counted in ``histogram`` (age ->
    count; 0 when empty), and ``median_stale``: the median of the ages of at least one period."""
    def at(items: list[tuple[int, int]], index: int) -> int:  # the index-th smallest age (0-based)
        seen = 0
        for age, count in items:
            seen += count
            if seen > index:
                return age
        return items[-1][0]

    def quantile(items: list[tuple[int, int]], q: float) -> float:  # linear between order statistics
        total = sum(c for _, c in items)
        if not total:
            return 0.0
        rank = q * (total - 1)
        lo, hi = at(items, math.floor(rank)), at(items, math.ceil(rank))
        return lo + (hi - lo) * (rank - math.floor(rank))

    items = sorted(histogram.items())
    stale = [(a, c) for a, c in items if a > 0]
    return {"median": quantile(items, 0.5), "p99": quantile(items, 0.99),
            "max": float(items[-1][0]) if items else 0.0, "median_stale": quantile(stale, 0.5)}


class RealtimeTicks:
    """Real time: tick ``k`` is integrated at ``t0 + (k + 1) dt`` with each agent's newest command."""

    mode: Mode = "realtime"

    def __init__(self, dt: float) -> None:
        self.dt = dt
        self.t0 = 0.0
        self.cmd_tick: list[int] = []

    def begin(self, core: CoordinatorCore, now: float) -> None:
        if core.k == 0:
            self.t0 = now
            self.cmd_tick = [-1] * core.n

    def command(self, core: CoordinatorCore, row: int, cmd: codec.Command, now: float) -> None:
        if cmd.tick > core.k:
            core.stats.rejected += 1
        elif cmd.tick > self.cmd_tick[row]:
            core.U[row] = cmd.velocity
            self.cmd_tick[row] = cmd.tick
            agent = core.ids[row]
            core.stats.agent_counts[agent] = (cmd.stale, cmd.lost)
            latency = 1e3 * (now + core.wall_offset - cmd.sent)
            core.stats.last_latency_ms[agent] = latency
            core.stats.command_latency_ms.push(latency)
        else:
            core.stats.ignored += 1

    def frozen(self, core: CoordinatorCore, row: int, now: float) -> None:
        pass

    def timer(self, core: CoordinatorCore, now: float) -> None:
        instant = self.t0 + (core.k + 1) * self.dt
        if now < instant:
            return
        stats = core.stats
        stats.loop_jitter_ms.push(1e3 * (now - instant))
        k = core.k
        lags = [(agent, k - self.cmd_tick[r]) for r, agent in enumerate(core.ids) if not core.frozen[r]]
        core.advance(now)
        if core.k == k:  # stopped (diverged): no integration took place
            return
        stale, integrations, histogram = stats.stale_commands, stats.integrations, stats.command_lag
        for agent, lag in lags:
            integrations[agent] += 1
            if lag > 0:
                stale[agent] += 1
            lag = min(lag, LAG_CAP)
            histogram[lag] = histogram.get(lag, 0) + 1

    def deadline(self, core: CoordinatorCore) -> float:
        return self.t0 + (core.k + 1) * self.dt


class CoordinatorCore:
    """One run's coordinator logic over ``model`` (compiled spec) in ``mode``, for run ``run_id``.

    ``via_router``: the process is a router's client (see :mod:`protocol.outage`); ``recorder``:
    wait for the recorder's token before tick 0 (a recorder that is up anyway is used too);
    ``dt_stable``: the step (s) below which the sampled loop is stable (``formation check``'s bound;
    a divergence above it blames dt); ``wait_agents_s``: how long to wait for every agent before
    tick 0; ``tick_timeout_s``: the
    lockstep bound on one tick; ``stride``: keep every ``stride``-th state in :attr:`trajectory`
    (and always the last one); ``started``: monotonic start time.
    """

    def __init__(self, model: FormationModel, mode: Mode, *, started: float, wall_offset: float,
                 run_id: str = "default", via_router: bool = True, wait_agents_s: float = 60.0,
                 tick_timeout_s: float = 30.0, stride: int = 1, recorder: bool = False,
                 dt_stable: float = math.inf) -> None:
        spec = model.spec
        self.model = model
        self.spec = spec
        self.run_id = run_id
        self.ids = [int(i) for i in model.ids]
        self.row = {agent_id: r for r, agent_id in enumerate(self.ids)}
        self.n, self.d = model.n, model.d
        self.dt = spec.run.dt
        self.dt_stable = dt_stable  # the sampled loop is stable for dt below this (formation check), s
        self.T = spec.run.ticks
        self.stride = stride
        self.started = started
        self.wall_offset = wall_offset
        self.wait_agents_s = wait_agents_s
        self.watch = OutageWatch(via_router)
        self.ticks: LockstepTicks | RealtimeTicks = (
            RealtimeTicks(self.dt) if mode == "realtime" else LockstepTicks(tick_timeout_s))
        self.mode: Mode = mode
        # the state as plain floats (n rows of d): integrate() on floats costs a fraction of numpy's
        # call overhead for a handful of agents, with the same numbers to the last bit
        self.frame_rows: list[list[list[float]]] = model.frames.tolist()  # R_i(k), the frames of tick k
        self.p: list[list[float]] = model.positions0.tolist()  # world frame, m
        # the robot model (formation.dynamics): the single integrator keeps integrate(); another model
        # also has a state beyond position (n rows of S floats: heading, velocity) and may turn frames
        self.robot = model.robot
        self.stateful = self.robot.width > 0
        self.s: list[list[float]] = self.robot.initial.tolist()
        self.U: list[Sequence[float]] = [(0.0,) * self.d] * self.n  # the agents' commands, local frames, m/s
        self.frozen = [False] * self.n
        self.lost_at: dict[int, int] = {}
        self.alive: set[int] = set()
        self.suspects: dict[int, float] = {}  # agent -> when its token vanished (to be confirmed)
        self.reports: dict[int, codec.Report] = {}
        self.stats = CoordinatorStats(stale_commands=dict.fromkeys(self.ids, 0),
                                      integrations=dict.fromkeys(self.ids, 0))
        self.k = 0  # the tick being computed; ticks completed == k at the end
        self.phase: Phase = "waiting"
        self.ran = False  # tick 0 started (there are outputs to write)
        self.startup_s = math.nan  # from the start to tick 0 (every agent, and an expected recorder, up)
        self.stop: Stop | None = None
        self.trajectory = TrajectoryStore(self.n, self.d, self.robot.width)
        self.trajectory.append(0.0, self.p, self.s)
        self.finish_until = math.inf
        self.control_resend_at = math.inf
        self.world = WorldBuffer(self.n, self.d, wall_offset, mode, state=self.robot.width)
        self.recorder: RecorderState = "expected" if recorder else "absent"
        self.recorder_gone_at: float | None = None
        self.held_events: list[EventOut] = []  # log lines from before an expected recorder was up
        self.recorded: codec.Recorded | None = None  # the recorder's answer at the end
        self.recording_status = "none"  # what became of the recording (summary.json)
        self.flush_until = math.inf
        self.out: list[CoordinatorOutput] = []

    def _take(self) -> list[CoordinatorOutput]:
        out, self.out = self.out, []
        return out

    # ------------------------------------------------------------------ inputs

    def on_agent_token(self, agent: int, alive: bool, router_up: bool, now: float) -> list[CoordinatorOutput]:
        """Agent ``agent``'s liveliness token appeared (``alive``) or vanished."""
        if agent not in self.row:
            return []
        if alive:
            self.suspects.pop(agent, None)  # back after a router outage
            if agent not in self.alive and not self.frozen[self.row[agent]]:
                self.alive.add(agent)
                self.event(f"agent {agent} joined")
            self._maybe_start(now)
            return self._take()
        self.alive.discard(agent)
        if self.phase == "finishing" and not self.alive - set(self.reports):
            self._reports_in(now)
        if self.phase == "running" and not self.frozen[self.row[agent]] and agent not in self.reports:
            if self.watch.via_router:  # the agent, or the router? (decided in on_timer)
                self.watch.observe(router_up, now)
                self.suspects.setdefault(agent, now)
            else:
                self._agent_lost(agent, now)
        return self._take()

    def on_recorder_token(self, alive: bool, router_up: bool, now: float) -> list[CoordinatorOutput]:
        """The recorder's liveliness token appeared (``alive``) or vanished."""
        if alive:
            self.recorder_gone_at = None
            if self.recorder != "up":
                self.recorder = "up"
                self.out.extend(self.held_events)  # what it could not have heard yet
                self.held_events.clear()
                self.event("recorder joined")
            self._maybe_start(now)
        elif self.recorder == "up" and self.phase in ("running", "finishing"):
            self.watch.observe(router_up, now)
            self.recorder_gone_at = now
        return self._take()

    def on_recorder_flushed(self, data: bytes, now: float) -> list[CoordinatorOutput]:
        """The recorder's answer to :class:`FlushOut`: what it recorded (a msgpack map)."""
        try:
            answer = codec.decode_recorded(data)
        except codec.MessageError:
            self.stats.rejected += 1
            return []
        if self.phase == "flushing":
            self.recorded, self.recording_status = answer, "complete" if not answer.missing else "incomplete"
            self.phase = "done"
        return self._take()

    def on_command(self, agent: int | None, data: bytes, now: float) -> list[CoordinatorOutput]:
        """A command on the key of ``agent`` (None: a key of no agent of this spec)."""
        row = self.row.get(agent) if agent is not None else None
        if row is None:
            self.stats.rejected += 1
            return []
        try:
            cmd = codec.decode_command(data, self.d, agent)
        except codec.MessageError:
            self.stats.rejected += 1
            return []
        if self.phase != "running" or self.frozen[row]:
            self.stats.ignored += 1
            return []
        self.ticks.command(self, row, cmd, now)
        return self._take()

    def on_report(self, agent: int | None, data: bytes, now: float) -> list[CoordinatorOutput]:
        """An agent's end-of-run report."""
        if agent is None or agent not in self.row:
            self.stats.rejected += 1
            return []
        try:
            self.reports[agent] = codec.decode_report(data, agent)
        except codec.MessageError:
            self.stats.rejected += 1
            return []
        if self.phase == "finishing" and not self.alive - set(self.reports):
            self._reports_in(now)
        return self._take()

    def on_signal(self, signum: int, now: float) -> list[CoordinatorOutput]:
        """SIGINT/SIGTERM: stop at the current tick (a second one stops collecting reports)."""
        if self.phase in ("finishing", "flushing"):
            self.phase = "done"  # a second signal: stop waiting
        elif self.stop is None and self.phase != "done":
            name = signal.Signals(signum).name
            self.halt(Stop("interrupted", f"interrupted by {name} at tick {self.k}", 128 + signum), now)
        return self._take()

    def on_timer(self, now: float, router_up: bool) -> list[CoordinatorOutput]:
        """Time has passed: the waiting bound, lost-agent confirmation, the strategy's timers,
        the end-of-run report collection."""
        self.watch.observe(router_up, now)
        if self.phase == "waiting" and now - self.started > self.wait_agents_s:
            missing = [f"agents {', '.join(map(str, sorted(set(self.ids) - self.alive)))}"] if self.alive != set(
                self.ids) else []
            if self.recorder == "expected":  # (--recorder: `formation recorder` must be up too)
                missing.append("the recorder")
            self.halt(Stop("error", f"{' and '.join(missing)} of run {self.run_id!r} not up within "
                                    f"{self.wait_agents_s:g} s (started with the same --run-id and router?)", 4), now)
        if self.phase == "running":
            self._confirm_suspects(now)
        if self.phase in ("running", "finishing"):
            self._confirm_recorder(now)
        if self.phase == "running":
            self.ticks.timer(self, now)
        if self.phase == "finishing":
            if now >= self.finish_until:
                self._reports_in(now)
            elif now >= self.control_resend_at:
                self._announce_end(now)
        if self.phase == "flushing" and now >= self.flush_until:
            self.event(f"the recorder did not answer within {RECORDER_FLUSH_S:g} s; the recording may be incomplete",
                       "WARN")
            self.recording_status = "no answer"
            self.phase = "done"
        return self._take()

    def on_deadline(self, now: float) -> list[CoordinatorOutput]:
        """:meth:`next_deadline` has come: the strategy's timer only (real time: the integration
        instant, every tick; lockstep: a re-send or the tick timeout). The shell calls the full
        :meth:`on_timer` every housekeeping period and this in between."""
        if self.phase == "running" and not self.suspects:
            self.ticks.timer(self, now)
            return self._take()
        return self.on_timer(now, self.watch.router_up)  # (a suspect's confirmation is due, or another phase)

    def next_deadline(self) -> float:
        """The monotonic time by which :meth:`on_deadline` must be called next."""
        if self.phase == "running":
            deadline = self.ticks.deadline(self)
            if self.suspects:
                deadline = min(deadline, min(self.suspects.values()) + LOSS_CONFIRM_S)
            return deadline
        if self.phase == "finishing":
            return min(self.finish_until, self.control_resend_at)
        if self.phase == "flushing":
            return self.flush_until
        if self.phase == "waiting":
            return self.started + self.wait_agents_s
        return math.inf

    # ------------------------------------------------------------------ the ticks

    def _maybe_start(self, now: float) -> None:
        if self.phase == "waiting" and len(self.alive) == self.n and self.recorder != "expected":
            self._start(now)

    def _start(self, now: float) -> None:
        self.phase = "running"
        self.ran = True
        self.startup_s = now - self.started
        recorder = {"absent": "no recorder", "expected": "", "up": "recorder up", "lost": ""}[self.recorder]
        self.event(f"tick 0: every agent up, {recorder}; mode {self.mode}, run id {self.run_id}")
        self.ticks.begin(self, now)
        self.publish_truth(0, now)
        self._world_row(0, now)

    def _world_row(self, k: int, now: float) -> None:
        if self.recorder != "up":  # (nobody to send it to: a recorder that joins late gets no past)
            return
        batch = self.world.add(k, self.p, now, sorted(self.lost_at), self.s if self.stateful else None)
        if batch is not None:
            self.out.append(WorldOut(batch))

    def publish_truth(self, k: int, now: float, rows: Sequence[int] | None = None) -> None:
        """Put tick ``k``'s true positions to every live agent (``rows``: only those)."""
        lost = sorted(self.lost_at)
        wall = now + self.wall_offset
        mode, ids, p, payload = self.mode, self.ids, self.p, codec.truth_payload
        targets = [r for r in (range(self.n) if rows is None else rows) if not lost or not self.frozen[r]]
        if self.stateful:
            s = self.s
            self.out.extend(TruthOut(r, payload(k, ids[r], p[r], wall, lost, mode, s[r])) for r in targets)
        else:
            self.out.extend(TruthOut(r, payload(k, ids[r], p[r], wall, lost, mode)) for r in targets)

    def advance(self, now: float) -> None:
        """Integrate tick ``k`` with the commands in, keep the sample, start tick ``k + 1``."""
        k = self.k
        limit = STATE_LIMIT
        if not _within(self.U, _BELOW_LIMIT):  # an agent sent the wire's limit: it diverges
            self.halt(Stop("error", f"the formation diverged at tick {k} (|u| >= {codec.VALUE_LIMIT:g} m/s); "
                                    f"{self.divergence_cause()}", 4), now)
            return
        frozen = self.frozen if self.lost_at else None
        if self.stateful:
            p_next, s_next = self.robot.step_floats(self.p, self.s, self.U, self.frame_rows, frozen)
            if not _within(s_next, limit):
                self.halt(Stop("error", f"the formation diverged at tick {k} (|state| > {STATE_LIMIT:g}); "
                                        f"{self.divergence_cause()}", 4), now)
                return
        else:
            p_next = integrate(self.p, self.U, self.frame_rows, self.dt, self.spec.control.max_speed, frozen)
        if not _within(p_next, limit):  # also catches NaN
            self.halt(Stop("error", f"the formation diverged at tick {k} (|p| > {STATE_LIMIT:g} m); "
                                    f"{self.divergence_cause()}", 4), now)
            return
        self.p = p_next
        if self.stateful:
            self.s = s_next
            if self.robot.turns:
                self.frame_rows = self.robot.frame_rows(s_next, self.frame_rows)
        self.k = k + 1
        self._world_row(self.k, now)
        if self.k % self.stride == 0 or self.k == self.T:
            self.trajectory.append(self.k * self.dt, p_next, self.s)
        if self.k == self.T:
            self.halt(None, now)
            return
        self.publish_truth(self.k, now)  # first: the agents work while the caller does its bookkeeping
        self.ticks.begin(self, now)

    def divergence_cause(self) -> str:
        """The likely cause of a divergence, for its message: in real time, at a dt below the
        stability bound ``dt_stable`` and with more than :data:`STALE_BLAME` of the commands stale,
        their share and age (a loop whose commands come periods late can be unstable at a dt the
        spec's own margin allows); otherwise the step."""
        stats = self.stats
        integrations = sum(stats.integrations.values())
        stale = sum(stats.stale_commands.values())
        if (self.mode != "realtime" or self.dt >= self.dt_stable or not integrations
                or stale <= STALE_BLAME * integrations):
            return "is dt too large?"
        lag = lag_summary(stats.command_lag)
        return (f"{100 * stale / integrations:.1f} % of the commands so far were stale ({stale} of {integrations} "
                f"integrations), applied {lag['median_stale']:g} period{'' if lag['median_stale'] == 1 else 's'} "
                f"late (median of the stale ones; "
                f"up to {lag['max']:g}{'+' if lag['max'] >= LAG_CAP else ''}): real time was not held, and a loop "
                f"whose commands come that late can diverge at a dt the spec allows (formation check)")

    # ------------------------------------------------------------------ agents lost

    def _confirm_suspects(self, now: float) -> None:
        for agent, since in list(self.suspects.items()):
            if now >= self.watch.deadline(since, LOSS_CONFIRM_S):
                del self.suspects[agent]
                if self.phase == "running" and not self.frozen[self.row[agent]]:
                    self._agent_lost(agent, now)

    def _confirm_recorder(self, now: float) -> None:
        gone = self.recorder_gone_at
        if gone is not None and now >= self.watch.deadline(gone, LOSS_CONFIRM_S):
            self.recorder, self.recorder_gone_at = "lost", None
            self.recording_status = f"recorder lost at tick {self.k}"
            self.event(f"the recorder was lost at tick {self.k}; the run goes on, its recording ends there", "WARN")

    def _agent_lost(self, agent: int, now: float) -> None:
        row = self.row[agent]
        policy = self.spec.run.on_agent_loss
        message = f"agent {agent} lost at tick {self.k} (on_agent_loss = {policy!r})"
        if policy == "abort":
            self.event(message, "ERROR")
            self.halt(Stop("agent-lost", message, 3), now)
            return
        self.event(f"{message}; frozen in place", "WARN")
        self.frozen[row] = True
        self.lost_at[agent] = self.k
        self.U[row] = (0.0,) * self.d
        self.out.append(ControlOut(codec.encode(codec.Control("lost", self.k, (agent,), "process lost"))))
        self.ticks.frozen(self, row, now)

    # ------------------------------------------------------------------ the end

    def halt(self, stop: Stop | None, now: float) -> None:
        """End the run (``stop`` None: completed): announce it and collect the reports (before
        tick 0 there is nothing to collect)."""
        if self.phase in ("finishing", "done"):
            return
        self.stop = stop
        if self.trajectory.last_t != self.k * self.dt:  # an early stop: keep the last state
            self.trajectory.append(self.k * self.dt, self.p, self.s)
        if self.phase == "waiting":
            self.phase = "done"
            return
        self.event(f"run end: {'run complete' if stop is None else stop.message}")
        batch = self.world.flush_world(sorted(self.lost_at))
        if batch is not None:
            self.out.append(WorldOut(batch))
        self.phase = "finishing"
        self.finish_until = now + REPORT_WAIT_S
        self._announce_end(now)

    def _announce_end(self, now: float) -> None:
        stop = self.stop
        op = "end" if stop is None else "abort"
        reason = "run complete" if stop is None else stop.message
        self.out.append(ControlOut(codec.encode(codec.Control(op, self.k, (), reason[:500]))))
        self.control_resend_at = now + REPORT_RESEND_S
        if not self.alive - set(self.reports):
            self._reports_in(now)

    def _reports_in(self, now: float) -> None:
        """The reports are in (or no longer awaited): ask the recorder to write everything, if there is one."""
        if self.phase != "finishing":
            return
        if self.recorder != "up":
            self.phase = "done"
            return
        sent = {str(i): r.stats.get("telemetry_batches") for i, r in self.reports.items()}
        request = codec.FlushRequest(self.k, self.world.batches, {int(i): int(n) for i, n in sent.items()
                                                                 if isinstance(n, int)})
        self.out.append(FlushOut(codec.encode(request)))
        self.phase = "flushing"
        self.flush_until = now + RECORDER_FLUSH_S

    @property
    def completed(self) -> bool:
        return self.stop is None and self.k == self.T

    def event(self, text: str, level: Level = "INFO") -> None:
        """A line of the run's log (held back while an expected recorder is not up yet)."""
        (self.held_events if self.recorder == "expected" else self.out).append(EventOut(self.k, text, level))
