"""Malformed messages during a lockstep run are dropped and counted; the result is unchanged.

The run is far longer than the test: it is interrupted once every message is out and the run
has gone on for a while, and its outputs so far are checked (no race with a fixed end).

The payloads are built by hand from the field table of ``docs/protocol.md`` (not with the
project's encoder), published from a separate Zenoh session on the keys the coordinator and
the agents listen to while a run is in progress.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
from dataclasses import replace
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest

from tests import wire_support as wire
from tests.distributed_support import (
    TruthWatcher,
    formation,
    new_run_id,
    reference,
    router,
    stop,
    summary,
    trajectory,
    write_spec,
)
from transport.keys import KeySpace
from transport.session import client_options, open_session

pytestmark = pytest.mark.slow

TICKS = 20_000  # far more than the test lets the run do: it is interrupted once the messages are in
SETTLE_TICKS = 200  # ticks the run goes on after the last message before it is interrupted


def pack(doc: Any) -> bytes:
    data: bytes = msgpack.packb(doc)
    return data


def bad_commands(tick: int) -> list[tuple[int, bytes]]:
    """(agent id of the key, payload) pairs that the coordinator must reject."""
    good = wire.command(1, tick, (0.1, 0.2), ts=0.0)
    return [
        (1, os.urandom(40)),
        (1, good.pack()[:-3]),  # truncated
        (1, pack({"v": 2, "t": "command", "k": tick, "i": 1, "u": [0.1, 0.2], "ts": 0.0})),  # a map, not a record
        (1, wire.with_version(good, 1)),  # an older schema version
        (1, wire.with_byte(good, 1, wire.TRUTH)),  # wrong kind
        (1, replace(good, values=(math.nan, 0.0)).pack()),
        (1, replace(good, values=(1e300, 0.0)).pack()),  # huge
        (1, wire.command(1, tick, (0.1, 0.2, 0.3)).pack()),  # wrong dimension
        (1, replace(good, agent=2).pack()),  # wrong agent id for the key
        (1, replace(good, tick=tick + 100_000).pack()),  # far future
        (1, replace(good, tick=0).pack()),  # far past
        (99, replace(good, agent=99).pack()),  # an agent that is not in the spec
        (1, b""),
    ]


def bad_truths(tick: int) -> list[bytes]:
    """Payloads on agent 2's truth feed that it must reject."""
    good = wire.truth(2, tick, (0.0, 0.0), ts=0.0)
    return [
        os.urandom(64),
        wire.with_version(good, 0),
        replace(good, values=(math.inf, 0.0)).pack(),
        replace(good, agent=3).pack(),
        replace(good, tick=tick + 50_000).pack(),
        replace(good, tick=0).pack(),
        replace(good, tail=(7, 0)).pack(),  # no such timing mode
        wire.truth(2, tick, (0.0, 0.0), lost=(0,)).pack(),  # agent id 0 is no agent
        pack("truth"),
    ]


def bad_positions(tick: int) -> list[bytes]:
    """Payloads on agent 3's position key that each of its neighbours must reject."""
    good = wire.position(3, tick, (0.0, 0.0), ts=0.0)
    return [
        os.urandom(48),
        wire.with_version(good, 1),
        replace(good, values=(math.nan, 0.0)).pack(),
        wire.position(3, tick, (0.0, 0.0, 0.0)).pack(),
        replace(good, agent=4).pack(),  # another agent's position on 3's key
        replace(good, tick=tick + 50_000).pack(),  # far future
        replace(good, ts=math.nan).pack(),
        wire.with_byte(good, 1, wire.COMMAND),
    ]


def bad_controls() -> list[bytes]:
    """Payloads on the control key that every agent must reject."""
    return [os.urandom(16), pack({"v": 2, "t": "control", "op": "explode", "k": 1, "ids": [], "reason": ""}),
            pack({"v": 2, "t": "control", "op": "end", "k": -1, "ids": [], "reason": ""})]


BAD_QUERIES = ["tick=abc", "tick=-5", "tick=99999999", "tick=0", ""]  # "tick=0" has expired from the history


def test_malformed_messages_are_dropped_counted_and_change_nothing(tmp_path: Path) -> None:
    import zenoh

    spec = write_spec(tmp_path, "rectangle_2d", ticks=TICKS, noise={"position_sigma": 0.01})
    out = tmp_path / "out"
    run_id = new_run_id("fuzz")
    keys = KeySpace(run_id)
    with router() as endpoint:
        watcher = TruthWatcher(endpoint, run_id)
        run = subprocess.Popen(formation("run", str(spec), "--out", str(out), "--connect", endpoint, "--run-id", run_id,
                                         "--no-record", "--quiet"), stderr=subprocess.PIPE, text=True)
        try:
            with open_session(client_options([endpoint], None)) as s:
                now = watcher.wait_tick(100)
                block = zenoh.CongestionControl.BLOCK
                commands = bad_commands(now)
                for agent, payload in commands:
                    s.put(keys.command(agent), payload, congestion_control=block)
                truths = bad_truths(now)
                for payload in truths:
                    s.put(keys.truth(2), payload, congestion_control=block)
                positions = bad_positions(now)
                for payload in positions:
                    s.put(keys.position(3), payload, congestion_control=block)
                controls = bad_controls()
                for payload in controls:
                    s.put(keys.control, payload, congestion_control=block)
                refused = 0
                for params in BAD_QUERIES:
                    for reply in s.get(f"{keys.position(3)}?{params}", timeout=5.0):
                        refused += reply.err is not None
                # the puts are through the router within milliseconds; SETTLE_TICKS of the run (a
                # few hundred ms at the least) are far more, on any load
                watcher.wait_tick(watcher.tick + SETTLE_TICKS)
            run.send_signal(signal.SIGINT)
            _, err = run.communicate(timeout=120)
        finally:
            watcher.close()
            stop(run)
    assert run.returncode == 130, err
    assert refused == len(BAD_QUERIES)
    doc = summary(out)
    assert doc["status"] == "interrupted"
    _, p, _ = trajectory(out)
    assert p.shape[0] == doc["ticks"] + 1
    np.testing.assert_array_equal(p, reference(spec).p[: p.shape[0]])  # the run's result is unchanged, bit for bit
    rejected = doc["rejected_messages"]
    n_control, n_position = len(controls), len(positions)  # agent 3's neighbours are 1, 2 and 4
    assert rejected == {
        "coordinator": len(commands),
        "agent-1": n_control + n_position,
        "agent-2": len(truths) + n_control + n_position,
        "agent-3": len(BAD_QUERIES) + n_control,
        "agent-4": n_control + n_position,
    }
