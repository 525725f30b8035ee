"""One agent process: the thin Zenoh shell around :class:`protocol.agent.AgentCore`.

The neighbours' positions, queries and control messages arrive in Zenoh callbacks; the shell hands
each to the core under one lock and carries out what the core returns, still inside the callback
(a thread hand-off per message measured 15-20 % of a lockstep tick: ``bench/zenoh_pattern.py
--design push`` vs ``push-queue``). The truth comes on a ring channel, read by a thread of the
shell's own that takes the newest truth first (no queue keeps work for a tick a newer truth
superseded) and, in real time, waits for the round's sampling instant itself; the main thread
sleeps until the core's next deadline (lockstep's recovery) or a housekeeping period
(docs/distributed.md, "The collapse at the machine's limit"). Before it announces itself
(token ``alive/agent/<i>``) the agent pings every neighbour's queryable until it answers: a
neighbour declares its subscriptions before its queryable, so it then hears this agent too.
"""

from __future__ import annotations

import contextlib
import gc
import itertools
import math
import os
import signal
import socket
import threading
import time
from dataclasses import dataclass
from functools import partial
from types import FrameType
from typing import TYPE_CHECKING, Any

from formation.errors import stderr_line
from formation.model import FormationModel
from protocol.agent import AgentCore, Answer, Ask, Exit, Identity, Output, Publish, QueryId
from protocol.telemetry import TelemetryBuffer
from transport.keys import KeySpace
from transport.liveliness import declare_token, router_reachable, watch_tokens
from transport.turns import Turns

if TYPE_CHECKING:
    import zenoh


#: The main thread looks at the time (liveliness, the end of the run) at least this often (s).
HOUSEKEEPING_S = 0.1
#: Timeout of one discovery ping or recovery query (s).
QUERY_TIMEOUT_S = 1.0
#: Fault injection (tests, docs/failure-modes.md): comma-separated ``AGENT:NEIGHBOUR:TICK`` entries;
#: agent AGENT ignores the *subscribed* sample of NEIGHBOUR's tick TICK, as if the network had
#: lost it, so it must come back by a recovery query (lockstep). Inherited by ``formation run``'s
#: children like any environment variable.
DROP_SAMPLES_ENV = "FORMATION_DROP_SAMPLES"


def dropped_samples(agent_id: int, value: str) -> frozenset[tuple[int, int]]:
    """The ``(neighbour, tick)`` pairs that :data:`DROP_SAMPLES_ENV` = ``value`` drops for agent
    ``agent_id``; :class:`UsageError` naming the variable and the entry when malformed."""
    from formation.errors import UsageError

    drops = set()
    for entry in filter(None, (e.strip() for e in value.split(","))):
        parts = entry.split(":")
        if len(parts) != 3 or not all(x.isdigit() for x in parts):
            raise UsageError(f"{DROP_SAMPLES_ENV}: expected AGENT:NEIGHBOUR:TICK entries (integers) separated "
                             f"by commas, got {entry!r}")
        agent, neighbour, tick = map(int, parts)
        if agent == agent_id:
            drops.add((neighbour, tick))
    return frozenset(drops)


#: Depth of the truth's ring channel (when it is full the oldest sample is dropped). Its reader
#: takes every truth waiting, newest first, so that none a newer one superseded is worked on; a
#: flood of garbage on the key fills it (a valid truth lost there is re-sent in lockstep).
TRUTH_RING = 256
#: How long the end of a run waits for the truth thread once the session is closed (s; it ends at once).
JOIN_TIMEOUT_S = 5.0


@dataclass(frozen=True)
class AgentConfig:
    """How one agent process runs (built from the CLI by :mod:`agents.commands`)."""

    agent_id: int
    keys: KeySpace
    wait_coordinator_s: float = 60.0
    telemetry: bool = True
    drop_samples: frozenset[tuple[int, int]] = frozenset()  # (neighbour, tick): see DROP_SAMPLES_ENV


class AgentProcess:
    """One agent on an open session; :meth:`run` blocks until the run is over and returns the exit code."""

    def __init__(self, model: FormationModel, config: AgentConfig, session: zenoh.Session) -> None:
        self.session = session
        self.keys = config.keys
        self.id = config.agent_id
        self.drops = config.drop_samples
        offset = time.time() - time.perf_counter()
        k = len(model.neighbourhood(self.id).ids)
        telemetry = TelemetryBuffer(self.id, k, model.d, offset) if config.telemetry else None
        self.core = AgentCore(model, self.id, started=time.perf_counter(), wall_offset=offset,
                              run_id=config.keys.run_id, via_router=router_reachable(session),
                              wait_coordinator_s=config.wait_coordinator_s, telemetry=telemetry,
                              identity=Identity(os.getpid(), os.getppid(), socket.gethostname()))
        #: the queries of this agent's history the core has not answered yet, by the number it knows them by
        self.queries: dict[QueryId, zenoh.Query] = {}
        self.query_ids = itertools.count()
        self.lock = threading.Lock()
        self.turns = Turns(self.core, self.lock, self._dispatch, lambda: router_reachable(session), HOUSEKEEPING_S)
        #: notified (under the lock) after every dispatch: the truth thread waits on it for the sampling
        #: instant of a real-time round (a round that completes in a position's callback ends the wait)
        self.sampled = threading.Condition(self.lock)
        self.exit: Exit | None = None
        #: set (under the lock) when :meth:`run` is over: the caller closes the session next, and a
        #: callback still in flight must not put on it ("session closed", printed by zenoh-python)
        self.closed = False
        self.truth_thread: threading.Thread | None = None

    # ------------------------------------------------------------------ callbacks -> core -> outputs

    def _dispatch(self, outputs: list[Output]) -> None:
        """Carry out the core's outputs (called with the lock held); nothing once :attr:`closed`."""
        if self.closed:
            return
        for out in outputs:
            if type(out) is Publish:
                self.pubs[out.topic].put(out.payload)
            elif type(out) is Answer:
                _answer(self.queries.pop(out.query), out, self.position_key)
            elif type(out) is Ask:
                self.queriers[out.slot].get(partial(self._recovered, out.slot), parameters=f"tick={out.tick}")
            elif type(out) is Exit and self.exit is None:
                self.exit = out
                self.turns.wake.set()
        self.turns.moved()
        self.sampled.notify()

    def _feed(self, handler: Any, *args: Any) -> None:
        with self.lock:
            self._dispatch(handler(*args, time.perf_counter()))

    # The hot callbacks call the core directly, and skip the dispatch when the core returned
    # nothing: a sample that completes no tick does not move the core's deadline either.

    def _read_truths(self, subscriber: Any) -> None:
        """The truth thread: block on the truth's ring channel, take every truth waiting there and hand
        them to the core newest first, so that a truth a newer one superseded costs only its decoding
        (the core drops it: ``stats.superseded_truths``). In real time it then waits, here, for the
        round's sampling instant (:meth:`_await_sampling`), so no other thread wakes for it. Ends when
        the session closes."""
        import zenoh

        recv, try_recv, core = subscriber.recv, subscriber.try_recv, self.core
        waiting: list[zenoh.Sample] = []
        while True:
            try:
                batch = waiting or [recv()]
                while (newer := try_recv()) is not None:
                    batch.append(newer)
            except zenoh.ZError:
                return
            payloads = [sample.payload.to_bytes() for sample in reversed(batch)]
            with self.lock:
                now = time.perf_counter()
                for data in payloads:
                    self._dispatch(core.on_truth(data, now))
            waiting = self._await_sampling(try_recv) if core.view().samples_at_instant else []

    def _on_truth(self, sample: zenoh.Sample) -> None:
        data = sample.payload.to_bytes()
        with self.lock:
            self._dispatch(self.core.on_truth(data, time.perf_counter()))

    def _await_sampling(self, try_recv: Any) -> list[zenoh.Sample]:
        """Real time: wait until the round of the truth just handed in is sampled, by a position's
        callback (every reading in) or here at its instant. Truths that came meanwhile supersede the
        round: they are returned with it unsampled, for the caller to hand in next (else [])."""
        core, lock = self.core, self.lock
        self.turns.deadlines = False  # (this thread keeps them: the main thread wakes only for housekeeping)
        with lock:
            while (deadline := core.next_deadline()) != math.inf and not self.closed:
                left = deadline - time.perf_counter()
                if left > 0:
                    self.sampled.wait(left)
                    continue
                lock.release()  # (the channel needs no lock of ours; keep the hold short)
                try:
                    newer = try_recv()
                finally:
                    lock.acquire()
                if newer is not None:
                    return [newer]
                self._dispatch(core.on_deadline(time.perf_counter()))
        return []

    def _on_position(self, slot: int, sample: zenoh.Sample) -> None:
        data = sample.payload.to_bytes()
        with self.lock:
            outputs = self.core.on_position(slot, data, time.perf_counter())
            if outputs:
                self._dispatch(outputs)

    def _on_position_dropping(self, slot: int, sample: zenoh.Sample) -> None:
        """:meth:`_on_position` that ignores the samples of :attr:`drops` (fault injection)."""
        from protocol import codec

        data = sample.payload.to_bytes()
        view = self.core.view()
        with contextlib.suppress(codec.MessageError):
            msg = codec.decode_position(data, view.d, view.neighbour_ids[slot], view.exchange_lengths[slot])
            if (msg.agent, msg.tick) in self.drops:
                return
        self._on_position(slot, sample)

    def _recovered(self, slot: int, reply: zenoh.Reply) -> None:
        if reply.ok is not None:
            self._feed(self.core.on_position, slot, reply.ok.payload.to_bytes(), True)

    def _on_query(self, query: zenoh.Query) -> None:
        with self.lock:
            qid = next(self.query_ids)
            self.queries[qid] = query  # (the core holds the number; the answer hands it back)
            self._dispatch(self.core.on_query(str(query.parameters), qid))

    def _on_coordinator(self, _key: str, alive: bool) -> None:
        if self.exit is not None:  # leaving (the session may be closing): nothing to decide
            return
        up = router_reachable(self.session)
        self._feed(lambda now: self.core.on_coordinator(alive, up, now))

    def _on_signal(self, signum: int, _frame: FrameType | None) -> None:
        self.turns.signal(signum)

    # ------------------------------------------------------------------ run

    def run(self) -> int:
        import zenoh

        s, keys, i, core = self.session, self.keys, self.id, self.core
        block = zenoh.CongestionControl.BLOCK
        self.position_key = zenoh.KeyExpr(keys.position(i))  # parsed once, not on every reply
        self.pubs = {"position": s.declare_publisher(keys.position(i), congestion_control=block),
                     "command": s.declare_publisher(keys.command(i), congestion_control=block),
                     "report": s.declare_publisher(keys.report(i), congestion_control=block),
                     "telemetry": s.declare_publisher(keys.telemetry(i), congestion_control=block)}
        neighbour_ids = core.view().neighbour_ids
        self.queriers = [s.declare_querier(keys.position(j), timeout=QUERY_TIMEOUT_S) for j in neighbour_ids]
        for slot, j in enumerate(neighbour_ids):  # subscriptions before the queryable (see the docstring)
            on_position = self._on_position_dropping if self.drops else self._on_position
            s.declare_subscriber(keys.position(j), partial(on_position, slot))
        # the truth: a ring channel read by one thread of ours, newest first (docs/distributed.md, "The collapse")
        truths = s.declare_subscriber(keys.truth(i), zenoh.handlers.RingChannel(TRUTH_RING))
        self.truth_thread = threading.Thread(target=self._read_truths, args=(truths,), name="truths", daemon=True)
        self.truth_thread.start()
        s.declare_subscriber(keys.control, lambda sample: self._feed(core.on_control, sample.payload.to_bytes()))
        s.declare_queryable(keys.position(i), self._on_query)
        watch_tokens(s, keys.alive_coordinator, self._on_coordinator)
        previous = {signum: signal.signal(signum, self._on_signal) for signum in (signal.SIGINT, signal.SIGTERM)}
        gc.freeze()  # the modules, the spec and the model stay: full collections skip them
        try:
            self._discover()
            if self.exit is None:
                self.token = declare_token(s, keys.alive_agent(i))
            while self.exit is None:
                self.turns.turn(lambda: self.exit is not None)
        finally:
            with self.lock:
                self._dispatch(core.close())
                self.closed = True
            for signum, handler in previous.items():
                signal.signal(signum, signal.SIG_IGN if core.view().ended == "end" else handler)
        code, message = self.exit
        if message:
            stderr_line(f"formation: error: {message}")
        return code

    def join(self, timeout: float = JOIN_TIMEOUT_S) -> None:
        """Wait for the truth thread to end: call it once the session is closed (its ``recv`` then
        fails and the thread returns). A thread still inside Zenoh when the interpreter finalises
        is unwound by force, which aborts the process (SIGABRT, "FATAL: exception not rethrown")."""
        if self.truth_thread is not None:
            self.truth_thread.join(timeout)

    def _discover(self) -> None:
        """Ping every neighbour's queryable until it answers (a get right after a declaration can miss)."""
        todo = set(self.core.view().neighbour_ids)
        while todo and self.exit is None:
            for j in sorted(todo):
                for reply in self.session.get(f"{self.keys.position(j)}?ping", timeout=QUERY_TIMEOUT_S):
                    if reply.ok is not None:
                        todo.discard(j)
            if todo:
                self.turns.turn(lambda: self.exit is not None)


def _answer(query: zenoh.Query, answer: Answer, key: zenoh.KeyExpr) -> None:
    """Reply to (or refuse) ``query`` as ``answer`` says and finalise it on the querier's side."""
    import zenoh

    try:
        if answer.payload is None:
            query.reply_err(answer.reason.encode())
        else:
            query.reply(key, answer.payload)
        query.drop()  # type: ignore[no-untyped-call]  # (zenoh-python's stub leaves it unannotated)
    except zenoh.ZError:
        pass  # the querier went away, or the session is closing
