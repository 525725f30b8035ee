"""Waking a thread that blocks in a Zenoh channel's ``recv()``.

The hot paths block in ``recv()`` on channel handlers (it releases the GIL and is about twice
as fast as callbacks pushing into a Python queue; see ``docs/distributed.md``). Such a thread
cannot time out and a Python signal handler does not interrupt it, so :class:`Waker`:

* puts an empty sample on ``wake_key`` (a key the blocked channel's subscription matches) with
  ``allowed_destination = SESSION_LOCAL``, so it never leaves the process;
* does that every ``period_s`` (a heartbeat: timeouts are checked at that granularity) and
  whenever :meth:`wake` is called (callbacks of rare events call it after queueing the event);
* turns SIGINT/SIGTERM into an event ``("signal", signum)`` on ``events`` followed by a wake
  (``signal.set_wakeup_fd`` plus a watcher thread, since the handler cannot run during ``recv``).
"""

from __future__ import annotations

import contextlib
import queue
import signal
import socket
import threading
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import zenoh

#: Event tag of a received stop signal.
SIGNAL_EVENT = "signal"


def queued(events: queue.SimpleQueue[Any]) -> Iterator[Any]:
    """The items queued in ``events`` now, taken one at a time (an item not taken yet stays
    queued if the caller stops early)."""
    while True:
        try:
            yield events.get_nowait()
        except queue.Empty:
            return


class Waker:
    """Heartbeat and signal wake-ups for one blocked thread (see the module docstring)."""

    def __init__(self, session: zenoh.Session, wake_key: str, events: queue.SimpleQueue[tuple[Any, ...]],
                 period_s: float = 0.25) -> None:
        import zenoh

        self.key = wake_key
        self.events = events
        self.period_s = period_s
        self._pub = session.declare_publisher(wake_key, allowed_destination=zenoh.Locality.SESSION_LOCAL)
        self._closed = threading.Event()
        self._lock = threading.Lock()
        self._threads: list[threading.Thread] = []
        self._sockets: tuple[socket.socket, socket.socket] | None = None
        self._previous_fd: int | None = None
        self._previous_handlers: dict[int, Any] = {}

    def wake(self) -> None:
        """Make the blocked ``recv()`` return (with an empty sample on the wake key)."""
        with self._lock:
            if not self._closed.is_set():
                with contextlib.suppress(Exception):  # the session may be closing
                    self._pub.put(b"")

    def start(self, handle_signals: bool = True) -> Waker:
        """Start the heartbeat, and (main thread only) catch SIGINT/SIGTERM as events."""
        self._spawn(self._heartbeat, "waker-heartbeat")
        if handle_signals and threading.current_thread() is threading.main_thread():
            r, w = socket.socketpair()
            r.settimeout(None)
            w.setblocking(False)
            self._sockets = (r, w)
            for signum in (signal.SIGINT, signal.SIGTERM):
                self._previous_handlers[signum] = signal.signal(signum, _ignore)
            self._previous_fd = signal.set_wakeup_fd(w.fileno(), warn_on_full_buffer=False)
            self._spawn(self._watch_signals, "waker-signals")
        return self

    def _spawn(self, target: Any, name: str) -> None:
        t = threading.Thread(target=target, name=name, daemon=True)
        t.start()
        self._threads.append(t)

    def _heartbeat(self) -> None:
        while not self._closed.wait(self.period_s):
            self.wake()

    def _watch_signals(self) -> None:
        assert self._sockets is not None
        r = self._sockets[0]
        while not self._closed.is_set():
            try:
                data = r.recv(64)
            except OSError:
                return
            if not data:
                return
            for signum in data:
                if signum in (signal.SIGINT, signal.SIGTERM):
                    self.events.put((SIGNAL_EVENT, int(signum)))
            self.wake()

    def close(self, ignore_signals: bool = False) -> None:
        """Stop the threads and restore the signal set-up (``ignore_signals``: ignore SIGINT and
        SIGTERM from now on instead, e.g. once the outputs are written). Call before closing the
        session."""
        with self._lock:
            self._closed.set()
        if self._sockets is not None:
            signal.set_wakeup_fd(-1 if self._previous_fd is None else self._previous_fd)
            for signum, handler in self._previous_handlers.items():
                signal.signal(signum, signal.SIG_IGN if ignore_signals else handler)
            r, w = self._sockets
            with contextlib.suppress(OSError):
                r.shutdown(socket.SHUT_RDWR)
            w.close()
        for t in self._threads:
            t.join(timeout=2.0)
        if self._sockets is not None:
            self._sockets[0].close()
            self._sockets = None
        with contextlib.suppress(Exception):
            self._pub.undeclare()  # type: ignore[no-untyped-call]


def _ignore(_signum: int, _frame: Any) -> None:
    """Python-level handler: the watcher thread reports the signal (this only stops the default)."""



class StampedReceiver:
    """Drains a channel subscriber in a thread, stamping each sample with its arrival time.

    For the real-time loops, which only look at their inbox once per period: the arrival time
    must be taken when the sample arrives, not when the loop gets to it. Samples on ``skip_key``
    (the waker's) are dropped. ``on_arrival(key, payload, time)``, if given, runs in the thread
    first; the sample is queued only when it returns True. The thread ends when the session
    closes.
    """

    def __init__(self, subscriber: Any, skip_key: str,
                 on_arrival: Callable[[str, bytes, float], bool] | None = None) -> None:
        self._sub = subscriber
        self._skip = skip_key
        self._hook = on_arrival
        self.inbox: queue.SimpleQueue[tuple[str, bytes, float]] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="stamped-receiver", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        import time

        import zenoh

        recv, put, skip, hook = self._sub.recv, self.inbox.put, self._skip, self._hook
        while True:
            try:
                sample = recv()
            except zenoh.ZError:
                return
            key = str(sample.key_expr)
            if key == skip:
                continue
            item = (key, sample.payload.to_bytes(), time.time())
            if hook is None or hook(*item):
                put(item)

    def drain(self) -> list[tuple[str, bytes, float]]:
        """Every ``(key, payload, arrival time)`` received since the last call."""
        return list(queued(self.inbox))

    def join(self, timeout: float = 2.0) -> None:
        self._thread.join(timeout)
