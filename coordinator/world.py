"""The coordinator process: the thin Zenoh shell around :class:`protocol.coordinator.CoordinatorCore`.

Callbacks hand what arrives to the core under one lock and carry out what it returns at once (the
last command of a lockstep tick puts the next truths). The main thread sleeps until the core's
next deadline or a housekeeping period, draws the progress bar and appends the kept rows to
``trajectory.stream`` (every :data:`coordinator.outputs.FLUSH_S`; tick 0 is written, also as
``trajectory.npz``, before tick 0's truths are put); :mod:`coordinator.outputs` the end.
"""

from __future__ import annotations

import gc
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any

from coordinator import outputs, steal
from formation.analysis import Analysis
from formation.errors import stderr_line
from formation.outputs import SUMMARY
from formation.progress import TickProgress
from formation.spec import Mode
from protocol import codec
from protocol.coordinator import (
    RECORDER_FLUSH_S,
    ControlOut,
    CoordinatorCore,
    CoordinatorOutput,
    EventOut,
    FlushOut,
    TruthOut,
    WorldOut,
)
from transport.keys import KeySpace
from transport.liveliness import declare_token, router_reachable, watch_tokens
from transport.turns import Turns

if TYPE_CHECKING:
    import zenoh


#: The main thread looks at the time (progress, checkpoints, liveliness) at least this often (s).
HOUSEKEEPING_S = 0.1


@dataclass(frozen=True)
class CoordinatorConfig:
    """How the coordinator runs (built from the CLI by :mod:`coordinator.commands`)."""

    keys: KeySpace
    mode: Mode
    out_dir: Path
    wait_agents_s: float = 60.0
    tick_timeout_s: float = 30.0
    quiet: bool = False
    stride: int = 1
    recorder: bool = False  # wait for `formation recorder` before tick 0 and let it flush at the end


class CoordinatorProcess:
    """One run's coordinator on an open session; :meth:`run` returns the exit code (raises on abort)."""

    def __init__(self, analysis: Analysis, config: CoordinatorConfig, session: zenoh.Session) -> None:
        self.analysis, self.config, self.session, self.keys = analysis, config, session, config.keys
        self.core = CoordinatorCore(analysis.model, config.mode, started=time.perf_counter() - outputs.process_age_s(),
                                    wall_offset=time.time() - time.perf_counter(), run_id=config.keys.run_id,
                                    via_router=router_reachable(session), wait_agents_s=config.wait_agents_s,
                                    tick_timeout_s=config.tick_timeout_s, stride=config.stride,
                                    recorder=config.recorder, dt_stable=analysis.rates.dt_max)
        self.lock = threading.Lock()
        self.turns = Turns(self.core, self.lock, self._dispatch, lambda: router_reachable(session), HOUSEKEEPING_S)
        self.agent_of = {config.keys.command(i): i for i in self.core.ids}
        self.report_of = {config.keys.report(i): i for i in self.core.ids}
        self.closed = False  # as AgentProcess.closed: run() is over, the session closes next
        self.tick0_written = False  # trajectory.npz holds tick 0 (written before its truths are put)
        self.writer = outputs.TrajectoryWriter(self.core, config.out_dir)

    def _dispatch(self, outs: list[CoordinatorOutput]) -> None:
        """Carry out the core's outputs (called with the lock held); nothing once :attr:`closed`."""
        if self.closed:
            return
        for out in outs:
            if type(out) is TruthOut:
                if not self.tick0_written:  # before the first truth leaves: a crash from here on keeps tick 0
                    self.writer.tick0()
                    self.tick0_written = True
                self.truth_pubs[out.row].put(out.payload)
            elif type(out) is ControlOut:
                self.control_pub.put(out.payload)
            elif type(out) is WorldOut:
                self.world_pub.put(out.payload)
            elif type(out) is EventOut:
                self.events_pub.put(codec.encode(codec.Event(out.tick, out.level, out.text)))
                if out.level == "WARN":
                    stderr_line(f"formation coordinator: {out.text}")
            elif type(out) is FlushOut:
                self.session.get(self.keys.recorder_flush, self._flushed, payload=out.payload,
                                 timeout=RECORDER_FLUSH_S)
        self.turns.moved()

    def _feed(self, handler: Any, *args: Any) -> None:
        with self.lock:
            self._dispatch(handler(*args, time.perf_counter()))

    def _on_command(self, sample: zenoh.Sample) -> None:  # (hot: the core directly; no dispatch of nothing)
        agent, data = self.agent_of.get(str(sample.key_expr)), sample.payload.to_bytes()
        with self.lock:
            outs = self.core.on_command(agent, data, time.perf_counter())
            if outs:
                self._dispatch(outs)

    def _on_token(self, key: str, alive: bool) -> None:
        """An agent's or the recorder's liveliness token appeared or vanished."""
        if self.core.phase == "done":
            return
        agent, up = self.keys.alive_agent_of(key), router_reachable(self.session)
        if agent is not None:
            self._feed(lambda now: self.core.on_agent_token(agent, alive, up, now))
        elif key == self.keys.alive_recorder:
            self._feed(lambda now: self.core.on_recorder_token(alive, up, now))

    def _flushed(self, reply: zenoh.Reply) -> None:
        if reply.ok is not None:
            self._feed(self.core.on_recorder_flushed, reply.ok.payload.to_bytes())

    def _on_signal(self, signum: int, _frame: FrameType | None) -> None:
        self.turns.signal(signum)

    def run(self) -> int:
        """Wait for the agents, run every tick, write the outputs; returns the exit code."""
        import zenoh

        s, k, core = self.session, self.keys, self.core
        block = zenoh.CongestionControl.BLOCK
        self.truth_pubs = [s.declare_publisher(k.truth(i), congestion_control=block) for i in core.ids]
        self.control_pub = s.declare_publisher(k.control, congestion_control=block)
        self.events_pub = s.declare_publisher(k.events, congestion_control=block)
        self.world_pub = s.declare_publisher(k.world, congestion_control=block)
        reports = self.report_of
        s.declare_subscriber(k.all_commands, self._on_command)
        s.declare_subscriber(k.all_reports, lambda sample: self._feed(
            core.on_report, reports.get(str(sample.key_expr)), sample.payload.to_bytes()))
        previous = {signum: signal.signal(signum, self._on_signal) for signum in (signal.SIGINT, signal.SIGTERM)}
        try:
            watch_tokens(s, k.alive_agents, self._on_token)
            watch_tokens(s, k.alive_recorder, self._on_token)
            self.token = declare_token(s, k.alive_coordinator)
            gc.freeze()  # the modules, the spec and the model stay: full collections skip them
            return self._run()
        finally:
            with self.lock:
                self.closed = True
            for signum, handler in previous.items():
                # once the outputs are written a stop signal (e.g. Compose stopping the stack because an
                # agent left first) must not turn a finished run into a killed process
                signal.signal(signum, signal.SIG_IGN if core.phase == "done" and core.k else handler)

    def _run(self) -> int:
        core, out = self.core, self.config.out_dir
        label = f"{core.mode} {core.spec.name} ({core.n} agents)"
        with TickProgress(core.T, enabled=not self.config.quiet, label=label) as bar:
            t_start = cpu_start = None
            steal_start: steal.CpuTime | None = None
            flush_at = 0.0
            while core.phase != "done":
                if self.turns.turn(lambda: core.phase == "done") and core.phase == "running":  # (a full turn)
                    if bar.enabled:
                        bar.update(core.k, outputs.worst_distance_error(core))
                    if time.perf_counter() >= flush_at:
                        self.writer.flush(self.lock)
                        flush_at = time.perf_counter() + outputs.FLUSH_S
                if t_start is None and core.ran:
                    (out / SUMMARY).unlink(missing_ok=True)  # a stale summary of an earlier run
                    t_start, cpu_start, steal_start = time.perf_counter(), time.thread_time(), steal.cpu_time()
        if t_start is None or cpu_start is None:  # stopped before tick 0: nothing was produced
            return outputs.finish(core, self.analysis, self.keys.run_id, out, None, {}, self.config.quiet)
        wall = time.perf_counter() - t_start
        profile = {"cpu_main_thread": 1e6 * (time.thread_time() - cpu_start) / max(core.k, 1)}
        stolen = steal.stolen_since(steal_start)
        self.writer.finish(self.lock)
        return outputs.finish(core, self.analysis, self.keys.run_id, out, wall, profile, self.config.quiet,
                              cpu_steal=stolen)
