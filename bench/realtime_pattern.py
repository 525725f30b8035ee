#!/usr/bin/env python3
"""The minimal real-time push pattern over Zenoh: the floor the emulator is compared with.

Standalone apart from the project's process helpers (``transport.processes``): zenoh, ``struct``
and the standard library; no numpy, no validation, no protocol core. Processes, all started with
``subprocess`` (nothing forks after a session exists):

* the **router**: with ``--router own`` (default ``coordinator``) a plain Python process in mode
  ``router``; otherwise the coordinator's own session is the router;
* the **coordinator**: every period ``dt`` (s), at ``t0 + (k + 1) dt`` of wall-clock time, it
  integrates ``p += dt u`` (2-D, m) with each agent's newest command, counts a *stale command* for
  every agent whose newest command is older than tick ``k``, and puts each agent's truth of tick
  ``k + 1`` on the agent's own key;
* **N agents**: the main thread blocks on its truth (``zenoh.handlers.RingChannel(4)``: the
  newest wins, the main thread takes the newest there is), puts its position of that tick, and
  waits on a condition for its neighbours' positions of that tick, which light subscriber
  callbacks fill in; at most 60 % of the period after its truth arrived, then it puts its
  command (consensus: ``u = sum_j (p_j - p_i)``, m/s). A reading is *lost* when nothing newer
  than the last one taken of that neighbour came.

Usage::

    python bench/realtime_pattern.py --graph G.json --ticks 1500 [--dt 0.01] [--router own|coordinator]

``--graph``: JSON neighbour lists, 0-based (``bench/lockstep.py``'s ``graph_file``). The first
``--warmup`` ticks (50) are not counted. The last stdout line is JSON: ``stale_command_fraction``
(stale integrations / integrations, over agents and counted ticks), ``lost_reading_fraction``
(lost readings / readings), their counts, ``command_latency_ms`` (median, p99) and ``startup_s``.
"""

from __future__ import annotations

import argparse
import functools
import json
import statistics
import struct
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import zenoh

from transport.processes import die_with_parent, free_port

#: An agent waits for its neighbours' positions at most this fraction of a period after its truth arrived.
WAIT_WITHIN = 0.6
#: tick (int64), x, y (m), sent (wall-clock s): the truth, a position and a command share it.
RECORD = struct.Struct("<q3d")
#: The tick of the truth that ends the run.
END = -1
#: How long the coordinator waits for the agents to come up, and then for their reports (s).
READY_TIMEOUT_S = 120.0
REPORT_TIMEOUT_S = 10.0


def config(mode: str, listen: list[str] | None = None, connect: list[str] | None = None) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    if listen:
        c.insert_json5("listen/endpoints", json.dumps(listen))
    if connect:
        c.insert_json5("connect/endpoints", json.dumps(connect))
        c.insert_json5("connect/timeout_ms", "-1")
        c.insert_json5("connect/retry", json.dumps({"period_init_ms": 50, "period_max_ms": 500,
                                                    "period_increase_factor": 2}))
    return c


def run_router(endpoint: str) -> None:
    stop = threading.Event()
    import signal
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with zenoh.open(config("router", listen=[endpoint])):
        stop.wait()


def run_agent(args: argparse.Namespace) -> None:
    me, run, dt = args.id, args.run, args.dt
    neighbours = json.loads(Path(args.graph).read_text())[me]
    block = zenoh.CongestionControl.BLOCK
    newest: dict[int, tuple[int, float, float]] = {}  # neighbour -> (tick, x, y)
    cond = threading.Condition()
    want = [-2]
    unpack = RECORD.unpack

    def on_position(j: int, sample: zenoh.Sample) -> None:
        tick, x, y, _ = unpack(sample.payload.to_bytes())
        with cond:
            if tick > newest.get(j, (-1, 0.0, 0.0))[0]:
                newest[j] = (tick, x, y)
                if tick == want[0] and all(newest.get(n, (-1,))[0] >= tick for n in neighbours):
                    cond.notify()

    with zenoh.open(config("client", connect=[args.connect])) as s:
        pos = s.declare_publisher(f"bench/{run}/pos/{me}", congestion_control=block)
        cmd = s.declare_publisher(f"bench/{run}/cmd/{me}", congestion_control=block)
        subs = [s.declare_subscriber(f"bench/{run}/pos/{j}", functools.partial(on_position, j)) for j in neighbours]
        truth = s.declare_subscriber(f"bench/{run}/truth/{me}", zenoh.handlers.RingChannel(4))
        token = s.liveliness().declare_token(f"bench/{run}/alive/{me}")
        used = {j: -1 for j in neighbours}
        readings = lost = 0
        warmup = args.warmup
        while True:
            sample = truth.recv()
            while (later := truth.try_recv()) is not None:
                sample = later
            arrived = time.perf_counter()
            k, x, y, _ = unpack(sample.payload.to_bytes())
            if k == END:
                break
            pos.put(RECORD.pack(k, x, y, time.time()))
            deadline = arrived + WAIT_WITHIN * dt
            with cond:
                want[0] = k
                while not all(newest.get(n, (-1,))[0] >= k for n in neighbours):
                    left = deadline - time.perf_counter()
                    if left <= 0 or not cond.wait(left):
                        break
                taken = {j: newest.get(j) for j in neighbours}
            ux = uy = 0.0
            for j, got in taken.items():
                if got is None:
                    continue
                if k >= warmup:
                    readings += 1
                    lost += got[0] <= used[j]
                used[j] = got[0]
                ux += got[1] - x
                uy += got[2] - y
            cmd.put(RECORD.pack(k, ux, uy, time.time()))
        s.put(f"bench/{run}/report/{me}", json.dumps({"readings": readings, "lost": lost}))
        token.undeclare()  # type: ignore[no-untyped-call]
        for sub in subs:
            sub.undeclare()  # type: ignore[no-untyped-call]
        truth.undeclare()  # type: ignore[no-untyped-call]


def run_coordinator(args: argparse.Namespace, started: float) -> dict[str, Any]:
    n, run, dt, ticks, warmup = args.agents, args.run, args.dt, args.ticks, args.warmup
    cfg = (config("router", listen=[args.connect]) if args.router == "coordinator"
           else config("client", connect=[args.connect]))
    cmd_tick = [-1] * n
    u = [(0.0, 0.0)] * n
    latency: list[float] = []
    reports: dict[int, dict[str, int]] = {}
    alive: set[str] = set()
    lock = threading.Lock()
    everyone = threading.Event()
    reported = threading.Event()
    counting = [False]

    def on_command(sample: zenoh.Sample) -> None:
        r = int(str(sample.key_expr).rsplit("/", 1)[1])
        tick, ux, uy, sent = RECORD.unpack(sample.payload.to_bytes())
        with lock:
            if tick > cmd_tick[r]:
                cmd_tick[r], u[r] = tick, (ux, uy)
                if counting[0]:
                    latency.append(1e3 * (time.time() - sent))

    def on_token(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            alive.add(str(sample.key_expr))
            if len(alive) == n:
                everyone.set()

    def on_report(sample: zenoh.Sample) -> None:
        reports[int(str(sample.key_expr).rsplit("/", 1)[1])] = json.loads(sample.payload.to_bytes())
        if len(reports) == n:
            reported.set()

    with zenoh.open(cfg) as s:
        block = zenoh.CongestionControl.BLOCK
        truth = [s.declare_publisher(f"bench/{run}/truth/{i}", congestion_control=block) for i in range(n)]
        s.declare_subscriber(f"bench/{run}/cmd/*", on_command)
        s.declare_subscriber(f"bench/{run}/report/*", on_report)
        s.liveliness().declare_subscriber(f"bench/{run}/alive/*", on_token, history=True)
        if not everyone.wait(READY_TIMEOUT_S):
            raise SystemExit(f"realtime_pattern: only {len(alive)} of {n} agents came up")
        time.sleep(0.5)  # their neighbour subscriptions reach the router too (before tick 0 counts)
        startup = time.perf_counter() - started
        p = [(float(i), 0.5 * (i % 3)) for i in range(n)]
        stale = integrations = 0
        t0 = time.perf_counter()
        pack = RECORD.pack
        for r in range(n):
            truth[r].put(pack(0, *p[r], time.time()))
        for k in range(ticks):
            instant = t0 + (k + 1) * dt
            left = instant - time.perf_counter()
            if left > 0:
                time.sleep(left)
            with lock:
                counting[0] = k + 1 >= warmup
                if k >= warmup:
                    integrations += n
                    stale += sum(1 for r in range(n) if cmd_tick[r] < k)
                p = [(x + dt * ux, y + dt * uy) for (x, y), (ux, uy) in zip(p, u, strict=True)]
            wall = time.time()
            for r in range(n):
                truth[r].put(pack(k + 1, *p[r], wall))
        for r in range(n):
            truth[r].put(pack(END, 0.0, 0.0, time.time()))
        reported.wait(REPORT_TIMEOUT_S)
    readings = sum(r["readings"] for r in reports.values())
    lost = sum(r["lost"] for r in reports.values())
    q = statistics.quantiles(latency, n=100) if len(latency) > 1 else [float("nan")] * 99
    return {"agents": n, "ticks": ticks, "counted_ticks": ticks - warmup, "dt": dt, "router": args.router,
            "stale_commands": stale, "integrations": integrations,
            "stale_command_fraction": stale / integrations if integrations else None,
            "lost_readings": lost, "readings": readings, "reports": len(reports),
            "lost_reading_fraction": lost / readings if readings else None,
            "command_latency_ms": {"median": statistics.median(latency) if latency else None, "p99": q[98]},
            "startup_s": startup}


def launch(args: argparse.Namespace) -> dict[str, Any]:
    started = time.perf_counter()
    graph = json.loads(Path(args.graph).read_text())
    args.agents = len(graph)
    args.run = uuid.uuid4().hex[:8]
    args.connect = f"tcp/127.0.0.1:{free_port()}"
    me = [sys.executable, __file__, "--graph", args.graph, "--dt", str(args.dt), "--warmup", str(args.warmup),
          "--run", args.run, "--connect", args.connect]
    children: list[subprocess.Popen[bytes]] = []
    try:
        if args.router == "own":
            children.append(subprocess.Popen([*me, "--role", "router"], preexec_fn=die_with_parent))
        children += [subprocess.Popen([*me, "--role", "agent", "--id", str(i)], preexec_fn=die_with_parent)
                     for i in range(args.agents)]
        result = run_coordinator(args, started)
        for c in children[1:] if args.router == "own" else children:
            try:
                c.wait(10.0)
            except subprocess.TimeoutExpired:
                c.kill()
        return result
    finally:
        for c in children:
            if c.poll() is None:
                c.terminate()
        for c in children:
            try:
                c.wait(5.0)
            except subprocess.TimeoutExpired:
                c.kill()
                c.wait()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    ap.add_argument("--graph", required=True, help="JSON neighbour lists, 0-based")
    ap.add_argument("--ticks", type=int, default=1500)
    ap.add_argument("--dt", type=float, default=0.01, help="the period (s)")
    ap.add_argument("--warmup", type=int, default=50, help="ticks not counted at the start")
    ap.add_argument("--router", choices=["coordinator", "own"], default="coordinator",
                    help="the router in the coordinator's process (default) or in its own")
    ap.add_argument("--role", choices=["launcher", "router", "agent"], default="launcher", help=argparse.SUPPRESS)
    ap.add_argument("--id", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--run", default="", help=argparse.SUPPRESS)
    ap.add_argument("--connect", default="", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.role == "router":
        run_router(args.connect)
    elif args.role == "agent":
        run_agent(args)
    else:
        if args.ticks <= args.warmup:
            ap.error(f"--ticks: expected more than --warmup ({args.warmup}), got {args.ticks}")
        print(json.dumps(launch(args)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
