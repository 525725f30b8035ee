#!/usr/bin/env python3
"""What the live ROS 2 bridge costs a lockstep run: ticks/s with ``formation run --ros2`` and without.

Usage::

    python bench/ros2_bridge.py [--spec specs/rectangle_2d.toml] [--ticks 3000] [--reps 3] [--json FILE]

Starts one ``formation router`` and a plain Zenoh client on it, then runs ``formation run SPEC
--connect ROUTER`` three ways, interleaved (each kind in each position in turn: the machine
drifts): without ``--ros2``; with it while the client subscribes to every ROS 2 data key of the
bridge's domain (a ROS 2 tool echoing every topic: every message is built and sent); and with it
while nobody listens (the bridge builds nothing). It reports the coordinator's ticks/s (min /
median / max) and each bridged median over the median without. Each run with the subscriber must
deliver every tick's pose of every agent to it. ``--json FILE`` writes the figures through
``bench/record.py`` (``bench/results/ros2_bridge.json`` is the committed one).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from record import ROOT, spread, write

DOMAIN = 42
#: The three kinds of run: no bridge; the bridge and a subscriber of all its topics; the bridge alone.
KINDS = ("without", "with", "idle")
LABELS = {"without": "without the bridge:", "with": "with the bridge and a subscriber:",
          "idle": "with the bridge, nobody listening:"}
#: How long (s) the router gets to start listening.
ROUTER_START_S = 30.0


def start_router(endpoint: str) -> subprocess.Popen[bytes]:
    proc = subprocess.Popen([sys.executable, "-m", "formation", "router", "--listen", endpoint], stderr=subprocess.PIPE)
    assert proc.stderr is not None
    deadline = time.monotonic() + ROUTER_START_S
    line = b""
    while b"listening" not in line:
        line = proc.stderr.readline()
        if not line or time.monotonic() > deadline:
            proc.kill()
            raise RuntimeError("the router did not start")
    return proc


class Counter:
    """A plain Zenoh client counting the samples on every key of the ROS domain."""

    def __init__(self, endpoint: str) -> None:
        import zenoh

        cfg = zenoh.Config()
        cfg.insert_json5("mode", '"client"')
        cfg.insert_json5("connect/endpoints", json.dumps([endpoint]))
        cfg.insert_json5("scouting/multicast/enabled", "false")
        self.session = zenoh.open(cfg)
        self.lock = threading.Lock()
        self.poses = 0
        self.samples = 0
        self.subscriber: Any = None

    def listen(self, on: bool) -> None:
        """Subscribe to every data key of the domain (``on``), or to none."""
        if on and self.subscriber is None:
            self.subscriber = self.session.declare_subscriber(f"{DOMAIN}/**", self._on_sample)
        elif not on and self.subscriber is not None:
            self.subscriber.undeclare()
            self.subscriber = None
        time.sleep(0.5)  # (the router propagates the (un)declaration to the bridge's matching status)

    def _on_sample(self, sample: Any) -> None:
        with self.lock:
            self.samples += 1
            if str(sample.key_expr).split("/")[-2].endswith("PoseStamped_"):
                self.poses += 1

    def take(self) -> tuple[int, int]:
        with self.lock:
            out = self.poses, self.samples
            self.poses = self.samples = 0
        return out


def run(spec: Path, out: Path, endpoint: str, ros2: bool) -> float:
    cmd = [sys.executable, "-m", "formation", "run", str(spec), "--out", str(out), "--connect", endpoint, "--quiet"]
    if ros2:
        cmd += ["--ros2", "--ros2-domain", str(DOMAIN)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=1800)
    if done.returncode != 0:
        raise RuntimeError(f"formation run failed ({done.returncode}): {done.stderr.strip()[-400:]}")
    return float(json.loads((out / "summary.json").read_text())["ticks_per_s"])


def measure(args: argparse.Namespace, text: str, dt: float, agents: int, endpoint: str, counter: Counter,
            rates: dict[str, list[float]], loads: list[float]) -> None:
    """The interleaved runs, their ticks/s into ``rates`` and the 1-minute load average after each
    into ``loads``; each bridged run must deliver every pose."""
    with tempfile.TemporaryDirectory(prefix="bench-ros2-") as tmp_dir:
        tmp = Path(tmp_dir)
        spec = tmp / "spec.toml"
        spec.write_text(re.sub(r"(?m)^duration\s*=.*$", f"duration = {args.ticks * dt!r}", text))
        kinds = list(KINDS)
        for r in range(args.reps):
            for kind in kinds:
                counter.listen(kind != "idle")
                counter.take()
                rate = run(spec, tmp / f"out-{r}-{kind}", endpoint, kind != "without")
                time.sleep(1.0)  # (the bridge's last samples may still be on their way)
                poses, samples = counter.take()
                if kind == "with" and poses != (args.ticks + 1) * agents:
                    raise RuntimeError(f"the subscriber got {poses} poses, expected {(args.ticks + 1) * agents}")
                rates[kind].append(rate)
                loads.append(os.getloadavg()[0])
                print(f"  run {r + 1} {LABELS[kind]:36} {rate:7.1f} ticks/s, {samples} ROS samples "
                      f"(load {os.getloadavg()[0]:.1f})", flush=True)
            kinds = kinds[1:] + kinds[:1]  # (each kind in each position: the machine drifts)


def main() -> int:
    from transport.processes import free_port

    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--spec", type=Path, default=ROOT / "specs" / "rectangle_2d.toml")
    parser.add_argument("--ticks", type=int, default=3000, help="ticks per run (default 3000)")
    parser.add_argument("--reps", type=int, default=3, help="runs of each kind (default 3)")
    parser.add_argument("--json", metavar="FILE", help="write the figures to FILE (bench/record.py)")
    args = parser.parse_args()
    for flag, value in (("--ticks", args.ticks), ("--reps", args.reps)):
        if value < 1:
            parser.error(f"{flag}: expected an integer >= 1, got {value}")
    text = args.spec.read_text()
    dt = float(re.search(r"(?m)^dt\s*=\s*([0-9.eE+-]+)", text).group(1))  # type: ignore[union-attr]
    agents = len(re.findall(r"(?m)^\[\[agents\]\]", text))
    rates: dict[str, list[float]] = {kind: [] for kind in KINDS}
    loads: list[float] = []
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = start_router(endpoint)
    try:
        counter = Counter(endpoint)
        try:
            measure(args, text, dt, agents, endpoint, counter, rates, loads)
        finally:
            counter.session.close()  # type: ignore[no-untyped-call]
    finally:
        router.terminate()
        router.wait(30)
    base = statistics.median(rates["without"])
    ratios = {kind: statistics.median(rates[kind]) / base for kind in ("with", "idle")}
    results = {"spec": args.spec.name, "ticks": args.ticks, "reps": args.reps, "agents": agents,
               "ticks_per_s": rates, "ratio_of_medians": ratios, "load_average": loads}
    for kind in KINDS:
        ratio = f", {ratios[kind]:.3f} of the median without" if kind in ratios else ""
        print(f"{LABELS[kind]:36} {spread(rates[kind], '{:.1f}')} ticks/s{ratio}")
    if args.json:
        print(f"wrote {write(args.json, 'ros2_bridge', results)}")
    return 0


def markdown(doc: dict[str, Any]) -> str:
    """The section of docs/performance.md for a results document of this benchmark."""
    r = doc["results"]
    return "\n".join([
        "## The live ROS 2 bridge's cost on lockstep speed",
        "",
        f"`formation run {r['spec']}` ({r['agents']} agents, {r['ticks']} lockstep ticks) without and with `--ros2`, "
        f"{r['reps']} runs of each kind, interleaved: with one plain Zenoh subscriber of every ROS 2 topic of the "
        "bridge (it received every pose of every tick), and with nobody listening (the bridge then builds "
        "nothing). The subscriber runs on the same cores, so its own work (a Python callback per sample, 12 "
        "a tick) is part of the first bridged figure; a ROS 2 host usually listens from another machine. "
        "The bridge is a niced listener of the world batches the recorder gets (at most ten a "
        "second); the target is at most 5 % slower.",
        "",
        "| | ticks/s (min / median / max) | median / median without |",
        "|---|---|---|",
        f"| without the bridge | {spread(r['ticks_per_s']['without'], '{:.1f}')} | 1 |",
        f"| with the bridge and a subscriber of every topic | {spread(r['ticks_per_s']['with'], '{:.1f}')} | "
        f"{r['ratio_of_medians']['with']:.3f} |",
        f"| with the bridge, nobody listening | {spread(r['ticks_per_s']['idle'], '{:.1f}')} | "
        f"{r['ratio_of_medians']['idle']:.3f} |",
        "",
        f"1-minute load average after the runs: {spread(r.get('load_average', []), '{:.1f}')} "
        f"({doc['machine']['cores']} cores; above the core count, other jobs shared the machine and the "
        "figures say more about them than about the bridge).",
    ])


if __name__ == "__main__":
    sys.exit(main())
