"""Wire fuzzing: thousands of hostile payloads during a lockstep run change nothing.

A separate Zenoh client publishes random and malformed payloads on every key the coordinator
and the agents listen to (``transport/keys.py``: the command and report keys, each agent's truth
feed, the control key) and sends malformed queries to every agent's position queryable, while a
lockstep run of the rectangle spec is in progress. Every payload is built so that the tables
of ``docs/protocol.md`` say it must be refused (random bytes, truncated or extended records,
msgpack maps where a record is due, a wrong schema version, kind or dimension, NaN/inf/huge
numbers, an agent id that does not match the key, ticks far in the past or the future; for the
msgpack messages, maps of the wrong shape or with wrong fields), so the expected
counts follow from the generator alone: ``summary.json["rejected_messages"]`` must hold exactly
the number of messages each process was sent, and the trajectory must equal the reference
simulator's (an independent, vectorised implementation) to 1e-9.
"""

from __future__ import annotations

import random
import signal
import subprocess
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest

from formation.model import compile_model
from formation.plugins import load_spec
from formation.reference import simulate
from tests import wire_support as wire
from tests.distributed_support import (
    formation,
    new_run_id,
    router,
    stop,
    summary,
    trajectory,
    write_spec,
)
from tests.worker_ports import worker_ports
from transport.keys import KeySpace
from transport.session import client_options, open_session

pytestmark = pytest.mark.slow

PORTS = worker_ports(22400, 22999)  # this file's loopback range
TICKS = 100_000  # far more than the test lets the run do: it is interrupted after the flood
START_AT = 60  # tick at which the flood starts (history of tick 0 has expired by then)
SETTLE_TICKS = 200  # ticks the run goes on after the flood before it is interrupted
FUTURE = TICKS + 10_000  # a tick no receiver can accept (beyond the run)
PAST = 0  # far in the past once the run is past tick START_AT
IDS = (1, 2, 3, 4)


class TickWatcher:
    """Follows agent 1's truth feed; counts only the coordinator's genuine truths (the fuzzer's
    carry ``ts = 0`` or do not decode), so the flood cannot fake progress."""

    def __init__(self, endpoint: str, run_id: str) -> None:
        import zenoh

        from protocol.codec import MessageError, decode_truth

        self.tick = -1
        self.session = open_session(client_options([endpoint], None))

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                msg = decode_truth(sample.payload.to_bytes(), 2, 1)
            except MessageError:
                return
            if msg.sent > 1e9 and msg.tick <= TICKS:
                self.tick = max(self.tick, msg.tick)

        self.session.declare_subscriber(KeySpace(run_id).truth(1), on_sample)

    def wait_tick(self, tick: int, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while self.tick < tick:
            if time.monotonic() > deadline:
                raise TimeoutError(f"the run did not reach tick {tick} (at {self.tick})")
            time.sleep(0.01)

    def close(self) -> None:
        self.session.close()  # type: ignore[no-untyped-call]


def pack(doc: Any) -> bytes:
    data: bytes = msgpack.packb(doc, use_bin_type=True)
    return data


def _garbage(rng: random.Random) -> bytes:
    """Random bytes that are neither a record (the first byte is not the schema version) nor a
    msgpack map with ``v == 2`` (checked by decoding here)."""
    while True:
        data = rng.randbytes(rng.randint(0, 200))
        if data[:1] == bytes([wire.VERSION]):
            continue
        try:
            doc = msgpack.unpackb(data, raw=False)
        except Exception:
            return data
        if not (isinstance(doc, dict) and doc.get("v") == wire.VERSION):
            return data


def _mutations(good: dict[str, Any], ids_field: str | None) -> list[Callable[[random.Random], bytes]]:
    """Ways to spoil the valid msgpack message ``good`` (the control key); each must be refused."""
    def with_(**changes: Any) -> Callable[[random.Random], bytes]:
        return lambda _rng: pack({**good, **changes})

    def without(field: str) -> Callable[[random.Random], bytes]:
        return lambda _rng: pack({k: v for k, v in good.items() if k != field})

    def truncated(rng: random.Random) -> bytes:
        data = pack(good)
        return data[: rng.randint(0, len(data) - 1)]

    out: list[Callable[[random.Random], bytes]] = [
        _garbage, truncated, without("v"), without("t"), without("k"),
        lambda rng: pack([rng.random() for _ in range(rng.randint(0, 5))]),  # msgpack, wrong shape
        lambda rng: pack(rng.random()), lambda _rng: pack("command"), lambda _rng: pack(None),
        lambda _rng: pack({1: 2, 3: 4}),  # non-string keys
        with_(v=0), with_(v=1), with_(v=True), with_(v="2"),  # wrong schema version
        with_(t="nonsense"), with_(k=-1), with_(k=FUTURE), with_(k=2**64 - 1), with_(k=1.5), with_(k=True),
        with_(k="12"),
    ]
    if ids_field:
        out += [with_(**{ids_field: ["x"]}), with_(**{ids_field: [0]}), with_(**{ids_field: 7})]
    return out


def _records(good: wire.Record, other_agent: int) -> list[Callable[[random.Random], bytes]]:
    """Ways to spoil the valid record ``good`` (``tests/wire_support.py``: each breaks one rule of
    the record table), plus msgpack maps and a record of the past, which a receiver also refuses."""
    return [*wire.mutations(good, other_agent, far_tick=FUTURE), _garbage,
            lambda _rng: replace(good, tick=PAST).pack(),
            lambda _rng: pack({"v": 2, "t": "truth", "k": 5, "i": good.agent, "p": [0.0, 0.0]})]


def truth_payloads(agent: int) -> list[Callable[[random.Random], bytes]]:
    # a valid record with an impossible tick (beyond the run): refused by the agent as well
    return _records(wire.truth(agent, FUTURE, (0.0, 0.0), ts=0.0), agent % 4 + 1)


def command_payloads(agent: int) -> list[Callable[[random.Random], bytes]]:
    return _records(wire.command(agent, FUTURE, (0.5, 0.5), ts=0.0), agent % 4 + 1)


def control_payloads() -> list[Callable[[random.Random], bytes]]:
    good = {"v": 2, "t": "control", "op": "explode", "k": 1, "ids": [], "reason": ""}
    return [*_mutations(good, "ids"), lambda _rng: pack({**good, "op": "end", "k": -1}),
            lambda _rng: pack({**good, "op": "abort", "reason": "x" * 501}),
            lambda _rng: pack({**good, "op": None}), lambda _rng: pack({**good, "op": "lost", "ids": "3"})]


def report_payloads(agent: int) -> list[Callable[[random.Random], bytes]]:
    good = {"v": 2, "t": "report", "i": agent, "pid": 1, "ppid": 1, "host": "h", "rejected": 0, "lost_readings": 0,
            "stats": {"x": 1}, "part": None}
    return [_garbage, lambda _rng: pack({**good, "v": 3}), lambda _rng: pack({**good, "stats": [1]}),
            lambda _rng: pack({**good, "pid": -1}), lambda _rng: pack({**good, "i": agent % 4 + 1}),
            lambda _rng: pack({**good, "stats": {"a": {"b": {"c": {"d": 1}}}}}),
            lambda _rng: pack({**good, "part": 5}), lambda _rng: pack({**good, "rejected": "0"})]


BAD_QUERY_PARAMS = ["tick=abc", "tick=-5", "tick=99999999999", f"tick={FUTURE}", "tick=0", "", "tick=", "tick=1e3",
                    "tick=+7", "tick=0x10", "tick=3.5", "x=1", "tick=%20"]


def plan(rng: random.Random, keys: KeySpace, n: int) -> tuple[list[tuple[str, bytes]], Counter[str]]:
    """``n`` (key, payload) puts spread over every listened-to key, and the rejections each
    process must count for them (``coordinator``, ``agent-<i>``)."""
    targets: list[tuple[str, Callable[[random.Random], bytes], tuple[str, ...]]] = []
    everyone = tuple(f"agent-{i}" for i in IDS)
    for i in IDS:
        targets += [(keys.truth(i), f, (f"agent-{i}",)) for f in truth_payloads(i)]
        targets += [(keys.command(i), f, ("coordinator",)) for f in command_payloads(i)]
        targets += [(keys.report(i), f, ("coordinator",)) for f in report_payloads(i)]
    targets += [(keys.control, f, everyone) for f in control_payloads()]
    # keys of agents that are not in the spec: refused by the coordinator whatever the payload
    targets += [(keys.command(j), f, ("coordinator",)) for j in (5, 99, 123456) for f in command_payloads(j)[:6]]
    targets += [(keys.report(77), f, ("coordinator",)) for f in report_payloads(77)[:3]]
    puts: list[tuple[str, bytes]] = []
    expected: Counter[str] = Counter()
    for _ in range(n):
        key, make, counted_by = rng.choice(targets)
        puts.append((key, make(rng)))
        expected.update(counted_by)
    return puts, expected


def test_thousands_of_hostile_messages_are_counted_and_change_nothing(tmp_path: Path) -> None:
    """The run is far longer than the flood; once the flood is out and the run has gone
    ``SETTLE_TICKS`` further, it is interrupted (SIGINT) and its outputs so far are checked. No
    wall-clock bound: a slow flood (a loaded machine) only makes the test take longer."""
    import zenoh

    spec = write_spec(tmp_path, "rectangle_2d", ticks=TICKS, noise={"position_sigma": 0.01}, delay={"steps": 2})
    out = tmp_path / "out"
    run_id = new_run_id("wirefuzz")
    keys = KeySpace(run_id)
    rng = random.Random(20171215)
    puts, expected = plan(rng, keys, 3000)
    queries = [(i, rng.choice(BAD_QUERY_PARAMS)) for i in IDS for _ in range(60)]
    expected.update(f"agent-{i}" for i, _ in queries)
    with router(PORTS) as endpoint:
        watcher = TickWatcher(endpoint, run_id)
        run = subprocess.Popen(formation("run", str(spec), "--out", str(out), "--connect", endpoint, "--run-id", run_id,
                                         "--no-record", "--quiet"), stderr=subprocess.PIPE, text=True)
        try:
            with open_session(client_options([endpoint], None)) as s:
                watcher.wait_tick(START_AT, timeout=60)
                t0 = time.monotonic()
                block = zenoh.CongestionControl.BLOCK
                refused = 0
                for n, (key, payload) in enumerate(puts):
                    s.put(key, payload, congestion_control=block)
                    if n % 250 == 0:  # interleave the malformed queries (in parallel batches)
                        batch = queries[: len(queries) // 12 + 1]
                        del queries[: len(batch)]
                        handlers = [s.get(f"{keys.position(i)}?{params}", timeout=5.0) for i, params in batch]
                        refused += sum(reply.err is not None for h in handlers for reply in h)
                for i, params in queries:
                    refused += sum(reply.err is not None for reply in s.get(f"{keys.position(i)}?{params}",
                                                                            timeout=5.0))
                flood_s = time.monotonic() - t0
                at = watcher.tick
                # the last puts are through the router within milliseconds; SETTLE_TICKS of the run
                # (a few hundred ms at the least) are far more, on any load
                watcher.wait_tick(at + SETTLE_TICKS, timeout=120)
            run.send_signal(signal.SIGINT)
            _, err = run.communicate(timeout=180)
        finally:
            watcher.close()
            stop(run)
    assert run.returncode == 130, err
    assert refused == 4 * 60  # every malformed query got an error reply, none a position
    doc = summary(out)
    assert doc["status"] == "interrupted"
    assert doc["ticks"] >= at + SETTLE_TICKS
    _, p, _ = trajectory(out)
    ref = simulate(compile_model(load_spec(spec)), ticks=doc["ticks"])  # the reference, as far as the run got
    assert p.shape == ref.p.shape
    np.testing.assert_array_equal(p, ref.p)  # the run's result is unchanged, bit for bit
    print(f"flood {flood_s:.2f} s, ended at tick {at}, interrupted at {doc['ticks']}, rejected {dict(expected)}")
    assert doc["rejected_messages"] == {"coordinator": expected["coordinator"],
                                      **{f"agent-{i}": expected[f"agent-{i}"] for i in IDS}}
    assert min(expected.values()) > 300  # every process was really flooded
