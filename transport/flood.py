"""A garbage flood on a run's bus: a Zenoh client that puts malformed payloads, as fast as it
can, on every key a run listens to (real sessions, no mocks; the fault injector of ``tests/test_load_flood.py``
and ``bench/flood.py``).

Where it puts (``transport/keys.py``, ``docs/protocol.md``): every agent's truth feed (read by
that agent), position key (read by its neighbours), command and report keys (read by the
coordinator, which subscribes to ``agent/*/...``, so keys of agents that are not in the spec too)
and telemetry key (the recorder), the ``control`` key (every agent), ``world`` and ``events``
(the recorder). It also queries every agent's position queryable with garbage selector
parameters and the recorder's ``recorder/flush`` with a garbage payload. Liveliness tokens are
left alone: they carry no payload, and a stranger's token is a forgery, not garbage.

What it puts is independent of the wire codec's layout (which may change): a pool, drawn once
from a seed so that drawing does not limit the rate, of random bytes, random msgpack values
(nested maps, lists, numbers, strings, bytes, NaN, huge integers) and truncations of them, and
now and then a payload over 64 KiB (the codec's limit for a small message). None of it is a
message any receiver can accept: each would have to carry every field of one message type with
the right type and schema version by chance.

:class:`Flood` runs in a thread. It opens its session anonymously, or with ``logins``
credentials, one after the other (the wrong ones, against a ``--secure`` run's router). Until a
session opens it keeps trying, one attempt after the other with no pause (one attempt fails in
under a millisecond, a refused handshake in about one), and counts the refusals; once one is
open it floods until :meth:`Flood.stop`, with Zenoh's default congestion control (a put is
dropped when the link is full), i.e. at the rate the client's CPU and the link allow.
"""

from __future__ import annotations

import math
import random
import re
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import msgpack

from formation.errors import RunError
from transport.keys import KeySpace
from transport.security import client_entries
from transport.session import client_options, open_session

#: Distinct payloads in the pool (cycled).
POOL = 4096
#: One put in this many is a payload over 64 KiB.
OVERSIZE_EVERY = 512
#: One put in this many is followed by a garbage query (half on an agent's position queryable,
#: half on ``recorder/flush``).
QUERY_EVERY = 64
#: Timeout of a flood query (s): the answers (error replies) are not waited for.
QUERY_TIMEOUT_S = 0.5
#: Agent ids that are not in any generated spec (their command, report and telemetry keys are flooded too).
STRANGERS = (9_999, 123_456)
#: Selector parameters a position queryable accepts: these are never sent.
VALID_QUERY = re.compile(r"^(ping|tick=\d{1,9})$")


@dataclass(frozen=True)
class FloodReport:
    """What a flood did: ``puts`` and ``queries`` sent (once connected), connection ``attempts``
    and ``refused`` ones, whether it ever ``connected``, and how long it ran (``seconds``)."""

    puts: int
    queries: int
    attempts: int
    refused: int
    connected: bool
    seconds: float

    @property
    def puts_per_s(self) -> float:
        return self.puts / self.seconds if self.seconds > 0 else 0.0


def _random_value(rng: random.Random, depth: int = 0) -> Any:
    """A random msgpack-able value (nested up to 3 levels)."""
    kind = rng.randrange(11 if depth < 3 else 8)
    if kind == 0:
        return rng.randint(-(2**63), 2**64 - 1)
    if kind == 1:
        return rng.choice([math.nan, math.inf, -math.inf, 1e308, -0.0, rng.uniform(-1e9, 1e9)])
    if kind == 2:
        return rng.randint(-5, 5)
    if kind == 3:
        return "".join(chr(rng.randint(32, 0x2FFF)) for _ in range(rng.randint(0, 12)))
    if kind == 4:
        return rng.randbytes(rng.randint(0, 24))
    if kind == 5:
        return rng.choice([True, False, None])
    if kind == 6:
        return rng.random()
    if kind == 7:
        return "".join(rng.choice("vtkipuxsmlo") for _ in range(rng.randint(1, 3)))  # short keys, nonsense
    if kind in (8, 9):
        keys = [_random_value(rng, 3) if rng.random() < 0.2 else
                "".join(rng.choice("vtkipuxsmlo") for _ in range(rng.randint(1, 4))) for _ in range(rng.randint(0, 8))]
        return {k if isinstance(k, str | int) else str(k): _random_value(rng, depth + 1) for k in keys}
    return [_random_value(rng, depth + 1) for _ in range(rng.randint(0, 6))]


def garbage(rng: random.Random) -> bytes:
    """One garbage payload: random bytes, random msgpack, or a truncation of random msgpack."""
    kind = rng.randrange(3)
    if kind == 0:
        return rng.randbytes(rng.randint(0, 300))
    data: bytes = msgpack.packb(_random_value(rng), use_bin_type=True)
    return data if kind == 1 or len(data) < 2 else data[: rng.randint(1, len(data) - 1)]


def garbage_parameters(rng: random.Random) -> str:
    """Selector parameters no position queryable accepts (ASCII, so Zenoh can carry them)."""
    alphabet = "abcdefghijklmnopqrstuvwxyz0123456789=;&%+-._~ "
    while True:
        text = rng.choice(["tick=", "tick=-", "tick=x", "", "ping=", "k="]) + "".join(
            rng.choice(alphabet) for _ in range(rng.randint(0, 20)))
        if not VALID_QUERY.match(text):
            return text


def flooded_keys(keys: KeySpace, ids: Sequence[int]) -> list[str]:
    """Every key of run ``keys`` that one of its processes subscribes to (agents ``ids``)."""
    out = [keys.control, keys.world, keys.events]
    for i in ids:
        out += [keys.truth(i), keys.position(i), keys.command(i), keys.report(i), keys.telemetry(i)]
    for j in STRANGERS:
        out += [keys.command(j), keys.report(j), keys.telemetry(j)]
    return out


class Flood:
    """A garbage flood on run ``keys`` (agents ``ids``) through the router at ``endpoint``.

    ``logins``: the ``(user, password)`` pairs to try, in turn (None: anonymous). Start it with
    :meth:`start`, end it with :meth:`stop`, which returns the :class:`FloodReport`.
    """

    def __init__(self, endpoint: str, keys: KeySpace, ids: Sequence[int], *,
                 logins: Sequence[tuple[str, str] | None] = (None,), seed: int = 0) -> None:
        rng = random.Random(seed)
        once = client_options([endpoint], None).with_entries({"connect/timeout_ms": 0})  # one try, no retries
        self.options = [once if login is None else once.with_entries(client_entries(*login)) for login in logins]
        self.keys = keys
        self.ids = list(ids)
        self.put_keys = flooded_keys(keys, ids)
        self.pool = [garbage(rng) for _ in range(POOL)]
        self.oversize = rng.randbytes(70_000)
        self.parameters = [garbage_parameters(rng) for _ in range(256)]
        self.order = [rng.randrange(len(self.put_keys)) for _ in range(POOL)]  # the key of each pool entry
        self.done = threading.Event()
        self.thread = threading.Thread(target=self._run, name="flood", daemon=True)
        self.puts = self.queries = self.attempts = self.refused = 0
        self.connected = False
        self.started = self.ended = 0.0
        self.error: BaseException | None = None

    def start(self) -> Flood:
        self.started = time.monotonic()
        self.thread.start()
        return self

    def stop(self) -> FloodReport:
        """End the flood (waits for its thread and closes its session); what it did."""
        self.done.set()
        self.thread.join()
        if self.error is not None:
            raise self.error
        return FloodReport(self.puts, self.queries, self.attempts, self.refused, self.connected,
                           (self.ended or time.monotonic()) - self.started)

    def _run(self) -> None:
        try:
            while not self.done.is_set():
                options = self.options[self.attempts % len(self.options)]
                self.attempts += 1
                try:
                    session = open_session(options)
                except RunError:
                    self.refused += 1
                    continue
                self.connected = True
                with session:
                    self._flood(session)
        except BaseException as err:  # (reported by stop())
            self.error = err
        finally:
            self.ended = time.monotonic()

    def _flood(self, session: Any) -> None:
        pubs = [session.declare_publisher(key) for key in self.put_keys]
        order, pool, parameters, done = self.order, self.pool, self.parameters, self.done
        positions = [self.keys.position(i) for i in self.ids]
        flush = self.keys.recorder_flush
        ignore = lambda _reply: None  # noqa: E731 (the error replies are not waited for)
        n = 0
        while not done.is_set():
            for slot, payload in zip(order, pool, strict=True):
                pubs[slot].put(payload if n % OVERSIZE_EVERY else self.oversize)
                n += 1
                if n % QUERY_EVERY == 0:
                    q, odd = divmod(n // QUERY_EVERY, 2)
                    if odd:
                        session.get(f"{positions[q % len(positions)]}?{parameters[q % len(parameters)]}", ignore,
                                    timeout=QUERY_TIMEOUT_S)
                    else:
                        session.get(flush, ignore, payload=payload, timeout=QUERY_TIMEOUT_S)
                    self.queries += 1
                if n % 256 == 0:
                    self.puts = n
                    if done.is_set():
                        break
        self.puts = n
