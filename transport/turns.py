"""The main thread of a process's Zenoh shell: its turns and its sleep (one helper for every shell).

A shell's callbacks feed its protocol core under one lock; the main thread does what time alone
decides. Each turn, under the lock: the signals that came; every :attr:`Turns.period_s` the core's
full timer turn (liveliness, the router, the end of the run); in between only the core's deadline
(in real time one comes every tick, so that turn must stay light). Then it sleeps until the core's
next deadline or the next full turn, or until a callback moves the deadline earlier
(:meth:`Turns.moved`).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any, Protocol


class TimedCore(Protocol):
    """What :class:`Turns` needs of a protocol core (``AgentCore``, ``CoordinatorCore``)."""

    def on_signal(self, signum: int, now: float) -> list[Any]: ...
    def on_timer(self, now: float, router_up: bool) -> list[Any]: ...
    def on_deadline(self, now: float) -> list[Any]: ...
    def next_deadline(self) -> float: ...


class Turns:
    """The turns of one shell's main thread; ``dispatch`` carries out a core's outputs (called
    with ``lock`` held), ``router_up`` says whether a router is reachable (asked on full turns)."""

    def __init__(self, core: TimedCore, lock: threading.Lock, dispatch: Callable[[list[Any]], None],
                 router_up: Callable[[], bool], period_s: float) -> None:
        self.core, self.lock, self.dispatch, self.router_up, self.period_s = core, lock, dispatch, router_up, period_s
        self.wake = threading.Event()
        self.signals: list[int] = []
        self.sleep_until = 0.0
        self.full_at = 0.0  # the next full turn (monotonic s)
        #: whether this thread keeps the core's deadlines (False: another thread waits for them, and
        #: this one wakes only for the full turns, signals and :meth:`wake`)
        self.deadlines = True

    def signal(self, signum: int) -> None:
        """A signal arrived (from a signal handler): the next turn hands it to the core."""
        self.signals.append(signum)
        self.wake.set()

    def moved(self) -> None:
        """Call after a callback's dispatch (lock held): wake the main thread if the core's deadline
        is now earlier than its sleep."""
        if self.deadlines and self.core.next_deadline() < self.sleep_until:
            self.wake.set()

    def turn(self, done: Callable[[], bool]) -> bool:
        """One turn, then the sleep (none once ``done()``); whether it was a full turn."""
        core = self.core
        full = time.perf_counter() >= self.full_at
        up = self.router_up() if full else True
        with self.lock:
            for signum in self.signals:
                self.dispatch(core.on_signal(signum, time.perf_counter()))
            self.signals.clear()
            now = time.perf_counter()
            if full:
                self.dispatch(core.on_timer(now, up))
                self.full_at = now + self.period_s
            elif self.deadlines and now >= core.next_deadline():
                self.dispatch(core.on_deadline(now))
            self.sleep_until = min(core.next_deadline(), self.full_at) if self.deadlines else self.full_at
            self.wake.clear()
        if not done():
            self.wake.wait(max(0.0, self.sleep_until - time.perf_counter()))
        return full
