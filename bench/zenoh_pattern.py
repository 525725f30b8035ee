#!/usr/bin/env python3
"""Benchmark of the bare lockstep query-and-reply pattern over Eclipse Zenoh.

Standalone: only zenoh, msgpack and the Python standard library.

Processes (all started with ``subprocess``; nothing forks after a session exists):

* router       -- a plain Python process with ``zenoh.open`` in mode "router",
                  listening on tcp/127.0.0.1:PORT (not started with ``--peer``);
* coordinator  -- per tick k puts agent i's position on ``bench/<run>/truth/<i>``
                  and waits for all N commands of tick k before starting k+1;
* N agents     -- on truth k: store it in a short history, answer (possibly
                  deferred) queries ``bench/<run>/agent/<i>/position?tick=k``,
                  query their 2-3 ring/chord neighbours for tick k in parallel,
                  wait for all replies, then put ``bench/<run>/agent/<i>/command``.

Two agent designs (``--design``), both deadlock free:

* ``inbox``    every zenoh callback (truth sample, incoming query,
               get reply, get completion) only pushes an item into one
               ``queue.Queue``; the agent's own thread is a state machine that
               drains it.  Queries for a tick not yet received are kept as
               pending ``Query`` objects, replied to and ``drop()``-ed later.
* ``channels`` (default) the queryable uses a ``FifoChannel`` drained by a responder
               thread (blocking ``recv()`` releases the GIL); the main thread
               blocks on the get reply channels.  Pending queries are shared
               under a lock and answered by whichever thread stores the truth.

Usage::

    python bench/zenoh_pattern.py --agents 4 --ticks 2000 [--peer] [--design inbox|channels]

The last stdout line is JSON: {"agents":..,"ticks":..,"ticks_per_s":..,...}.

Lockstep only: the real-time floor is ``bench/realtime_pattern.py`` (its minimal pattern replaced
the real-time push design that was here, which was heavier and no floor).
"""
from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import queue
import selectors
import signal
import socket
import statistics
import subprocess
import sys
import threading
import time
import uuid

import msgpack
import zenoh

HISTORY = 8                 # ticks of truth kept by an agent
GET_TIMEOUT = 2.0           # seconds, per neighbour query
RESEND_AFTER = 0.5          # coordinator re-puts missing truths after this (s)
TICK_TIMEOUT = 15.0         # coordinator gives up on a tick after this (s)
READY_TIMEOUT = 60.0        # all agents must be ready within this (s)
PING = -1                   # tick value answered immediately (discovery probe)


# --------------------------------------------------------------------------- #
# helpers
# --------------------------------------------------------------------------- #
def make_config(mode: str, listen=None, connect=None, lease_ms=None) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    if listen is not None:
        c.insert_json5("listen/endpoints", json.dumps(listen))
    if connect is not None:
        c.insert_json5("connect/endpoints", json.dumps(connect))
        # wait for the endpoint instead of failing at once in open()
        c.insert_json5("connect/timeout_ms", "-1")
        c.insert_json5("connect/retry", json.dumps(
            {"period_init_ms": 50, "period_max_ms": 500, "period_increase_factor": 2}))
    if lease_ms is not None:
        c.insert_json5("transport/link/tx/lease", json.dumps(int(lease_ms)))
    return c


GRAPH: list[list[int]] | None = None   # --graph FILE: neighbour lists (0-based), else the ring


def neighbours(i: int, n: int) -> list[int]:
    """The --graph neighbours of i, else ring neighbours i-1, i+1 plus the chord i+n//2 (2-3)."""
    if GRAPH is not None:
        return sorted(GRAPH[i])
    s = {(i - 1) % n, (i + 1) % n}
    if n >= 4:
        s.add((i + n // 2) % n)
    s.discard(i)
    return sorted(s)


def truth_position(i: int, n: int, k: int) -> list[float]:
    a = 2 * math.pi * i / n + 0.001 * k
    return [10.0 * math.cos(a) + 0.01 * k, 10.0 * math.sin(a)]


class StopFlag:
    """SIGTERM/SIGINT -> threading.Event, plus wake-ups for threads blocked in recv().

    A thread blocked in a zenoh channel ``recv()`` (GIL released, inside Rust)
    does not run Python signal handlers.  ``signal.set_wakeup_fd`` makes the C
    handler write the signal number to a socket; a watcher thread reads it,
    sets the event and runs the registered wake functions (which do a
    session-local put onto the key the blocked thread is receiving from).
    """

    def __init__(self):
        self.event = threading.Event()
        self._wakers: list = []
        self._r, self._w = socket.socketpair()
        self._w.setblocking(False)
        signal.set_wakeup_fd(self._w.fileno(), warn_on_full_buffer=False)
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda signum, frame: self.event.set())
        threading.Thread(target=self._watch, daemon=True).start()
        threading.Thread(target=self._watch_parent, daemon=True).start()

    def _watch_parent(self):
        """Stop if the launcher disappears (we would be re-parented)."""
        parent = os.getppid()
        while not self.event.wait(0.5):
            if os.getppid() != parent:
                self.event.set()
                self.wake()
                return

    def _watch(self):
        try:
            self._r.recv(1)
        except OSError:
            return
        self.event.set()
        self.wake()

    def on_stop(self, fn) -> None:
        self._wakers.append(fn)
        if self.event.is_set():          # signal arrived before registration
            self.wake()

    def wake(self) -> None:
        for fn in self._wakers:
            with contextlib.suppress(Exception):  # session may already be closed
                fn()

    def is_set(self) -> bool:
        return self.event.is_set()

    def wait(self, t: float) -> bool:
        return self.event.wait(t)


def install_stop_flag() -> StopFlag:
    return StopFlag()


def local_wake(session, key: str):
    """A wake function: an empty sample delivered only to this session."""
    return lambda: session.put(key, b"", allowed_destination=zenoh.Locality.SESSION_LOCAL)


def keys(run: str):
    return {
        "truth": lambda i: f"bench/{run}/truth/{i}",
        "pos": lambda i: f"bench/{run}/agent/{i}/position",
        "cmd": lambda i: f"bench/{run}/agent/{i}/command",
        "cmd_all": f"bench/{run}/agent/*/command",
        "ready": lambda i: f"bench/{run}/ready/{i}",
        "ready_all": f"bench/{run}/ready/*",
    }


def session_config(args, role: str) -> zenoh.Config:
    ep = f"tcp/127.0.0.1:{args.port}"
    if role == "router":
        return make_config("router", listen=[ep], lease_ms=args.lease_ms)
    if not args.peer:
        return make_config("client", connect=[ep], lease_ms=args.lease_ms)
    if role == "coordinator":          # the peer everybody connects to first
        return make_config("peer", listen=[ep], lease_ms=args.lease_ms)
    # agents: listen on an ephemeral port so gossip lets the others connect
    return make_config("peer", listen=["tcp/127.0.0.1:0"], connect=[ep],
                       lease_ms=args.lease_ms)


# --------------------------------------------------------------------------- #
# router
# --------------------------------------------------------------------------- #
def run_router(args) -> int:
    stop = install_stop_flag()
    s = zenoh.open(session_config(args, "router"))
    try:
        print("READY", flush=True)
        while not stop.wait(0.1):
            pass
    finally:
        s.close()
    return 0


# --------------------------------------------------------------------------- #
# coordinator
# --------------------------------------------------------------------------- #
def run_coordinator(args) -> int:
    stop = install_stop_flag()
    n, K = args.agents, keys(args.run)
    s = zenoh.open(session_config(args, "coordinator"))
    try:
        # Commands arrive on a FifoChannel read with a blocking recv() by this
        # thread (much faster than callback -> queue.Queue).  A watchdog thread
        # wakes recv() with an empty session-local sample for resends/timeouts.
        csub = s.declare_subscriber(K["cmd_all"], zenoh.handlers.FifoChannel(4 * n + 64))
        wake = local_wake(s, f"bench/{args.run}/agent/_wake/command")
        stop.on_stop(wake)
        progress = [time.perf_counter(), False]   # [last progress time, running]

        def watchdog():
            while not stop.wait(0.05):
                if progress[1] and time.perf_counter() - progress[0] > RESEND_AFTER:
                    progress[0] = time.perf_counter()
                    wake()
        threading.Thread(target=watchdog, daemon=True).start()
        ready: set[int] = set()
        lost: set[int] = set()
        ready_ev = threading.Event()

        def on_ready(smp):                        # liveliness: PUT = up, DELETE = gone
            i = int(str(smp.key_expr).rsplit("/", 1)[1])
            if smp.kind == zenoh.SampleKind.PUT:
                ready.add(i)
                if len(ready) == n:
                    ready_ev.set()
            elif i in ready:
                lost.add(i)
                wake()

        s.liveliness().declare_subscriber(K["ready_all"], on_ready, history=True)
        pubs = [s.declare_publisher(K["truth"](i),
                                    congestion_control=zenoh.CongestionControl.BLOCK,
                                    express=args.express)
                for i in range(n)]
        print("READY", flush=True)

        t_ready = time.perf_counter()
        while not ready_ev.wait(0.1):
            if stop.is_set() or time.perf_counter() - t_ready > READY_TIMEOUT:
                print(f"coordinator: only {len(ready)}/{n} agents ready", file=sys.stderr)
                return 2
        t_ready = time.perf_counter() - t_ready

        resends = 0
        durations = []
        total = args.warmup + args.ticks
        t_start = None
        for k in range(total):
            if k == args.warmup:
                t_start = time.perf_counter()
            t0 = time.perf_counter()
            payloads = [msgpack.packb({"k": k, "p": truth_position(i, n, k)}) for i in range(n)]
            for i in range(n):
                pubs[i].put(payloads[i])
            got: set[int] = set()
            progress[0], progress[1] = t0, True
            while len(got) < n:
                data = csub.recv().payload.to_bytes()
                if not data:                       # wake-up from watchdog / signal
                    if stop.is_set():
                        return 3
                    if lost:
                        print(f"coordinator: agents {sorted(lost)} disappeared "
                              f"(liveliness DELETE) at tick {k}", file=sys.stderr)
                        return 5
                    if time.perf_counter() - t0 > TICK_TIMEOUT:
                        print(f"coordinator: tick {k} timed out, missing "
                              f"{sorted(set(range(n)) - got)}", file=sys.stderr)
                        return 4
                    for i in set(range(n)) - got:
                        pubs[i].put(payloads[i])
                        resends += 1
                    continue
                m = msgpack.unpackb(data)
                if m["k"] == k:
                    got.add(m["i"])
            progress[1] = False
            if k >= args.warmup:
                durations.append(time.perf_counter() - t0)
        elapsed = time.perf_counter() - t_start
        # tell the agents to stop (k = -2), then report
        for i in range(n):
            pubs[i].put(msgpack.packb({"k": -2, "p": [0.0, 0.0]}))
        durations.sort()
        res = {
            "agents": n,
            "ticks": args.ticks,
            "ticks_per_s": round(args.ticks / elapsed, 1),
            "mode": "peer" if args.peer else "router",
            "design": args.design,
            "indirect": args.indirect,
            "express": args.express,
            "tick_ms_median": round(1e3 * statistics.median(durations), 3),
            "tick_ms_p99": round(1e3 * durations[min(len(durations) - 1, int(0.99 * len(durations)))], 3),
            "truth_resends": resends,
            "ready_s": round(t_ready, 3),
        }
        print("RESULT " + json.dumps(res), flush=True)
        return 0
    finally:
        s.close()


class AgentBase:
    def __init__(self, args):
        self.args = args
        self.i = args.id
        self.n = args.agents
        self.K = keys(args.run)
        self.nbrs = neighbours(self.i, self.n)
        self.history: dict[int, bytes] = {}     # tick -> packed position reply
        self.pending: dict[int, list] = {}      # tick -> [Query, ...]
        self.lock = threading.Lock()            # used by the "channels" design
        self.retries = 0
        self.pos_key = self.K["pos"](self.i)

    # -- answering queries ------------------------------------------------- #
    def handle_query(self, q) -> None:
        """Reply now if possible, otherwise keep the Query pending."""
        try:
            tick = int(q.parameters.get("tick", "x"))
        except ValueError:
            q.reply_err(b"bad tick")
            q.drop()
            return
        if tick == PING:
            q.reply(self.pos_key, b"\xc0")      # msgpack nil
            q.drop()
            return
        data = self.history.get(tick)
        if data is not None:
            q.reply(self.pos_key, data)
            q.drop()
        elif self.history and tick < min(self.history):
            q.reply_err(b"tick too old")
            q.drop()
        else:
            self.pending.setdefault(tick, []).append(q)

    def store_truth(self, k: int, pos) -> None:
        data = msgpack.packb({"k": k, "i": self.i, "p": pos})
        self.history[k] = data
        for old in [t for t in self.history if t <= k - HISTORY]:
            del self.history[old]
        for q in self.pending.pop(k, ()):
            q.reply(self.pos_key, data)
            q.drop()

    def drop_all_pending(self) -> None:
        for qs in self.pending.values():
            for q in qs:
                try:
                    q.reply_err(b"agent stopping")
                    q.drop()
                except zenoh.ZError:
                    pass
        self.pending.clear()

    def command(self, k: int, own, nbr_pos: dict) -> bytes:
        ux = sum(p[0] - own[0] for p in nbr_pos.values()) / len(nbr_pos)
        uy = sum(p[1] - own[1] for p in nbr_pos.values()) / len(nbr_pos)
        return msgpack.packb({"k": k, "i": self.i, "u": [ux, uy]})

    def discover(self, s, stop) -> bool:
        """Ping every neighbour until its queryable answers (discovery)."""
        deadline = time.perf_counter() + READY_TIMEOUT
        todo = set(self.nbrs)
        while todo:
            if stop.is_set() or time.perf_counter() > deadline:
                return False
            for j in list(todo):
                for r in s.get(f"{self.K['pos'](j)}?tick={PING}", timeout=1.0):
                    if r.ok is not None:
                        todo.discard(j)
            if todo:
                time.sleep(0.02)
        return True


class InboxAgent(AgentBase):
    """All callbacks push into one queue; a single thread runs the state machine."""

    def run(self, s, stop) -> int:
        inbox: queue.Queue = queue.Queue()
        put = inbox.put
        ind = self.args.indirect
        def cb(f, d=None):
            return zenoh.handlers.Callback(f, d, indirect=ind)
        s.declare_subscriber(self.K["truth"](self.i), cb(lambda smp: put(("t", smp.payload.to_bytes()))))
        s.declare_queryable(self.pos_key, cb(lambda q: put(("q", q))))
        cmd_pub = s.declare_publisher(self.K["cmd"](self.i),
                                      congestion_control=zenoh.CongestionControl.BLOCK,
                                      express=self.args.express)
        queriers = {j: s.declare_querier(self.K["pos"](j), timeout=GET_TIMEOUT,
                                         consolidation=zenoh.ConsolidationMode.NONE)
                    for j in self.nbrs}
        # answer queries while discovering (discover() blocks this thread, so
        # use a temporary drainer for the ping queries of the others)
        disc_done = threading.Event()

        def early_drain():
            while not disc_done.is_set():
                try:
                    kind, item = inbox.get(timeout=0.02)
                except queue.Empty:
                    continue
                if kind == "q":
                    self.handle_query(item)
                else:                  # cannot happen before ready; keep it
                    put((kind, item))
                    time.sleep(0.001)
        th = threading.Thread(target=early_drain, daemon=True)
        th.start()
        ok = self.discover(s, stop)
        disc_done.set()
        th.join()
        if not ok:
            return 2
        token = s.liveliness().declare_token(self.K["ready"](self.i))  # noqa: F841

        cur_k = None           # tick of the round in progress
        own = None
        got: dict[int, list] = {}
        outstanding: set[int] = set()
        last_cmd = {}

        def issue(j, k):
            outstanding.add(j)
            queriers[j].get(cb(lambda r, j=j, k=k: put(("r", (k, j, r))),
                               lambda j=j, k=k: put(("d", (k, j)))),
                            parameters=f"tick={k}")

        while not stop.is_set():
            try:
                kind, item = inbox.get(timeout=0.2)
            except queue.Empty:
                continue
            if kind == "q":
                self.handle_query(item)
            elif kind == "t":
                m = msgpack.unpackb(item)
                k = m["k"]
                if k == -2:
                    break
                if k in self.history:            # re-sent truth
                    if k in last_cmd:
                        cmd_pub.put(last_cmd[k])
                    continue
                self.store_truth(k, m["p"])
                cur_k, own, got = k, m["p"], {}
                outstanding.clear()
                for j in self.nbrs:
                    issue(j, k)
            elif kind == "r":
                k, j, r = item
                if k == cur_k and r.ok is not None:
                    got[j] = msgpack.unpackb(r.ok.payload.to_bytes())["p"]
            elif kind == "d":
                k, j = item
                if k != cur_k:
                    continue
                outstanding.discard(j)
                if j not in got:                 # no answer: ask again
                    self.retries += 1
                    time.sleep(0.005)            # failure path only: no hot loop
                    issue(j, k)
                elif not outstanding and len(got) == len(self.nbrs):
                    c = self.command(k, own, got)
                    last_cmd = {k: c}
                    cmd_pub.put(c)
                    cur_k = None
        self.drop_all_pending()
        return 0


class ChannelsAgent(AgentBase):
    """FifoChannel queryable drained by a responder thread; main thread does gets."""

    def run(self, s, stop) -> int:
        tkey = self.K["truth"](self.i)
        tsub = s.declare_subscriber(tkey, zenoh.handlers.FifoChannel(64))
        stop.on_stop(local_wake(s, tkey))
        qable = s.declare_queryable(self.pos_key, zenoh.handlers.FifoChannel(256))
        cmd_pub = s.declare_publisher(self.K["cmd"](self.i),
                                      congestion_control=zenoh.CongestionControl.BLOCK,
                                      express=self.args.express)
        queriers = {j: s.declare_querier(self.K["pos"](j), timeout=GET_TIMEOUT,
                                         consolidation=zenoh.ConsolidationMode.NONE)
                    for j in self.nbrs}

        def responder():
            while True:
                try:
                    q = qable.recv()           # releases the GIL while blocked
                except zenoh.ZError:           # queryable undeclared / session closed
                    return
                with self.lock:
                    self.handle_query(q)

        th = threading.Thread(target=responder, daemon=True)
        th.start()
        if not self.discover(s, stop):
            return 2
        token = s.liveliness().declare_token(self.K["ready"](self.i))  # noqa: F841
        last_cmd = {}
        while not stop.is_set():
            data = tsub.recv().payload.to_bytes()
            if not data:                           # wake-up: stop requested
                continue
            m = msgpack.unpackb(data)
            k = m["k"]
            if k == -2:
                break
            with self.lock:
                dup = k in self.history
                if not dup:
                    self.store_truth(k, m["p"])
            if dup:
                if k in last_cmd:
                    cmd_pub.put(last_cmd[k])
                continue
            got = {}
            todo = list(self.nbrs)
            while todo and not stop.is_set():
                handlers = {j: queriers[j].get(parameters=f"tick={k}") for j in todo}
                for j, h in handlers.items():
                    # take the first good reply; do not wait for finalization
                    # (recv() raises ZError once the query ended without one)
                    while True:
                        try:
                            r = h.recv()
                        except zenoh.ZError:
                            break
                        if r.ok is not None:
                            got[j] = msgpack.unpackb(r.ok.payload.to_bytes())["p"]
                            break
                todo = [j for j in todo if j not in got]
                if todo:                       # failure path only: no hot loop
                    self.retries += len(todo)
                    time.sleep(0.005)
            if todo:
                break
            c = self.command(k, m["p"], got)
            last_cmd = {k: c}
            cmd_pub.put(c)
        with self.lock:
            self.drop_all_pending()
        return 0


class PushAgent(AgentBase):
    """Positions are published, not polled: on truth k the agent puts its position once on its
    own key; it subscribes to each neighbour's key and computes its command as soon as every
    neighbour's sample of tick k is in. ``push`` does all the work in the Zenoh callbacks (no
    thread hand-off); ``push-queue`` hands every sample to the main thread through a queue."""

    def run(self, s, stop) -> int:
        K = self.K
        block = zenoh.CongestionControl.BLOCK
        advanced = self.args.design == "push-advanced"
        if advanced:  # zenoh.ext (unstable in 1.10): a cache of recent samples, miss detection, late joiners
            from zenoh import ext
            pos_pub = ext.declare_advanced_publisher(
                s, self.pos_key, congestion_control=block, express=self.args.express,
                cache=ext.CacheConfig(max_samples=HISTORY),
                sample_miss_detection=ext.MissDetectionConfig(heartbeat=0.5), publisher_detection=True)
        else:
            pos_pub = s.declare_publisher(self.pos_key, congestion_control=block, express=self.args.express)
        cmd_pub = s.declare_publisher(K["cmd"](self.i), congestion_control=block, express=self.args.express)
        lock = threading.Lock()
        state = {"k": -1, "own": None, "last": None, "lost": 0, "readings": 0, "deadline": math.inf}
        got: dict[int, dict[int, list]] = {}     # tick -> {neighbour: position}
        nbrs = self.nbrs
        done = threading.Event()

        def send(k, have):
            c = self.command(k, state["own"], have)
            state["last"] = k
            state["deadline"] = math.inf
            cmd_pub.put(c)
            for old in [t for t in got if t < k]:
                del got[old]

        def maybe_command(k):
            if state["k"] != k or state["last"] == k:
                return
            have = got.get(k)
            if have is None or len(have) < len(nbrs):
                return
            send(k, have)

        def on_truth(data):
            m = msgpack.unpackb(data)
            k = m["k"]
            if k == -2:
                done.set()
                return
            if k <= state["k"]:                  # re-sent truth: our command was missed
                if k == state["last"]:
                    cmd_pub.put(self.command(k, state["own"], got.get(k, {})))
                return
            state["k"], state["own"] = k, m["p"]
            pos_pub.put(msgpack.packb({"k": k, "i": self.i, "p": m["p"], "ts": time.time()}))
            maybe_command(k)

        def on_position(data):
            m = msgpack.unpackb(data)
            k = m["k"]
            if k < state["k"]:
                return
            got.setdefault(k, {})[m["i"]] = m["p"]
            maybe_command(k)

        if self.args.design in ("push", "push-advanced"):
            def cb_truth(smp):
                with lock:
                    on_truth(smp.payload.to_bytes())

            def cb_pos(smp):
                with lock:
                    on_position(smp.payload.to_bytes())
        else:
            inbox: queue.SimpleQueue = queue.SimpleQueue()

            def cb_truth(smp):
                inbox.put((on_truth, smp.payload.to_bytes()))

            def cb_pos(smp):
                inbox.put((on_position, smp.payload.to_bytes()))
        subs = []
        for j in nbrs:
            if advanced:
                from zenoh import ext
                subs.append(ext.declare_advanced_subscriber(
                    s, K["pos"](j), cb_pos, history=ext.HistoryConfig(detect_late_publishers=True, max_samples=HISTORY),
                    recovery=ext.RecoveryConfig(heartbeat=True), subscriber_detection=True))
            else:
                s.declare_subscriber(K["pos"](j), cb_pos)
        s.declare_subscriber(K["truth"](self.i), cb_truth)
        qable = s.declare_queryable(self.pos_key, lambda q: (q.reply(self.pos_key, b"\xc0"), q.drop()))  # noqa: F841
        if not self.discover(s, stop):
            return 2
        token = s.liveliness().declare_token(self.K["ready"](self.i))  # noqa: F841
        stop.on_stop(done.set)
        if self.args.design in ("push", "push-advanced"):
            while not done.wait(0.2) and not stop.is_set():
                pass
        else:
            while not done.is_set() and not stop.is_set():
                try:
                    fn, data = inbox.get(timeout=0.2)
                except queue.Empty:
                    continue
                fn(data)
        return 0


def run_agent(args) -> int:
    stop = install_stop_flag()
    s = zenoh.open(session_config(args, "agent"))
    try:
        design = {"inbox": InboxAgent, "channels": ChannelsAgent, "push": PushAgent, "push-queue": PushAgent,
                  "push-advanced": PushAgent}
        agent = design[args.design](args)
        rc = agent.run(s, stop)
        if args.verbose:
            print(f"agent {args.id}: rc={rc} get retries={agent.retries} "
                  f"routers={len(s.info.routers_zid())} peers={len(s.info.peers_zid())}",
                  file=sys.stderr)
        return rc
    finally:
        s.close()


# --------------------------------------------------------------------------- #
# launcher
# --------------------------------------------------------------------------- #
def free_port() -> int:
    with socket.socket() as so:
        so.bind(("127.0.0.1", 0))
        return so.getsockname()[1]


def wait_line(proc: subprocess.Popen, prefix: str, timeout: float) -> str:
    """Read stdout lines of proc until one starts with prefix (bounded in time)."""
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    deadline = time.monotonic() + timeout
    buf = b""
    fd = proc.stdout.fileno()
    try:
        while True:
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                text = line.decode(errors="replace").strip()
                if text.startswith(prefix):
                    return text
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"no {prefix!r} line within {timeout}s")
            if sel.select(min(left, 0.5)):
                chunk = os.read(fd, 65536)
                if not chunk:
                    raise RuntimeError(f"process exited (rc={proc.poll()}) before {prefix!r}")
                buf += chunk
            elif proc.poll() is not None:
                raise RuntimeError(f"process exited (rc={proc.returncode}) before {prefix!r}")
    finally:
        sel.close()


def stop_all(procs: list[subprocess.Popen], grace: float = 5.0, term_grace: float = 5.0) -> None:
    """Let children exit (grace), then SIGTERM (term_grace), then SIGKILL. Always reaps."""
    deadline = time.monotonic() + grace
    for p in procs:
        with contextlib.suppress(subprocess.TimeoutExpired):
            p.wait(max(0.0, deadline - time.monotonic()))
    for p in procs:
        if p.poll() is None:
            p.terminate()
    deadline = time.monotonic() + term_grace
    for p in procs:
        with contextlib.suppress(subprocess.TimeoutExpired):
            p.wait(max(0.0, deadline - time.monotonic()))
    for p in procs:
        if p.poll() is None:
            p.kill()
            p.wait()
    for p in procs:
        if p.stdout:
            p.stdout.close()


def run_launcher(args) -> int:
    def on_term(signum, frame):                 # make SIGTERM run the finally below
        raise KeyboardInterrupt
    signal.signal(signal.SIGTERM, on_term)
    run = args.run or uuid.uuid4().hex[:8]
    port = args.port or free_port()
    me = [sys.executable, os.path.abspath(__file__)]
    common = ["--agents", str(args.agents), "--ticks", str(args.ticks),
              "--warmup", str(args.warmup), "--run", run, "--port", str(port),
              "--design", args.design]
    if args.graph:
        common += ["--graph", args.graph]
    if args.peer:
        common.append("--peer")
    if not args.indirect:
        common.append("--direct")
    if args.express:
        common.append("--express")
    if args.lease_ms:
        common += ["--lease-ms", str(args.lease_ms)]
    if args.verbose:
        common.append("--verbose")
    procs: list[subprocess.Popen] = []
    router = coord = None
    agents: list[subprocess.Popen] = []
    result = None
    try:
        if not args.peer:
            router = subprocess.Popen(me + ["--role", "router"] + common, stdout=subprocess.PIPE)
            procs.append(router)
            wait_line(router, "READY", 20)
        coord = subprocess.Popen(me + ["--role", "coordinator"] + common, stdout=subprocess.PIPE)
        procs.append(coord)
        wait_line(coord, "READY", 20)
        for i in range(args.agents):
            a = subprocess.Popen(me + ["--role", "agent", "--id", str(i)] + common,
                                 stdout=subprocess.DEVNULL)
            agents.append(a)
            procs.append(a)
        budget = READY_TIMEOUT + TICK_TIMEOUT + (args.ticks + args.warmup) * 0.5
        line = wait_line(coord, "RESULT", budget)
        result = json.loads(line[len("RESULT "):])
    except (RuntimeError, TimeoutError) as e:
        print(f"zenoh_pattern: run failed: {e}", file=sys.stderr)
    finally:
        # no second signal may interrupt the cleanup
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        # agents and coordinator first (after a normal run they exit on their
        # own; after an abort they get SIGTERM at once), the router last
        stop_all(agents + ([coord] if coord else []), grace=5.0 if result else 0.0)
        if router is not None:
            stop_all([router], grace=0.0)
    if result is None:
        return 1
    result["child_rcs"] = sorted({p.returncode for p in procs})
    print(json.dumps(result), flush=True)
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--agents", type=int, default=4)
    ap.add_argument("--ticks", type=int, default=2000)
    ap.add_argument("--warmup", type=int, default=50, help="untimed ticks before measuring")
    ap.add_argument("--peer", action="store_true", help="peer-to-peer, no router")
    ap.add_argument("--design", choices=["channels", "inbox", "push", "push-queue", "push-advanced"],
                    default="channels",
                    help="query designs (channels, inbox) or the push designs (push: work in the callbacks; "
                         "push-queue: callbacks hand samples to the main thread; push-advanced: push on "
                         "zenoh.ext's AdvancedPublisher/AdvancedSubscriber, with a cache, history and recovery)")
    ap.add_argument("--graph", metavar="FILE",
                    help="JSON list of 0-based neighbour lists (default: ring plus chord)")
    ap.add_argument("--direct", dest="indirect", action="store_false",
                    help="Callback(indirect=False): run callbacks on zenoh's own thread (unstable)")
    ap.add_argument("--express", action="store_true", help="express=True on publishers")
    ap.add_argument("--lease-ms", type=int, default=None)
    ap.add_argument("--verbose", action="store_true")
    ap.add_argument("--role", choices=["launcher", "router", "coordinator", "agent"],
                    default="launcher", help=argparse.SUPPRESS)
    ap.add_argument("--id", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--run", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--port", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.agents < 3:
        ap.error("--agents must be >= 3")
    if args.graph:
        global GRAPH
        with open(args.graph) as f:
            GRAPH = json.load(f)
        if len(GRAPH) != args.agents:
            ap.error(f"--graph: {len(GRAPH)} neighbour lists for {args.agents} agents")
    role = args.role
    if role == "launcher":
        return run_launcher(args)
    if role == "router":
        return run_router(args)
    if role == "coordinator":
        return run_coordinator(args)
    return run_agent(args)


if __name__ == "__main__":
    sys.exit(main())
