#!/usr/bin/env python3
"""What the live ROS 2 bridge costs a lockstep run: ticks/s with ``formation run --ros2`` and without.

Usage::

    python bench/ros2_bridge.py [--spec specs/rectangle_2d.toml] [--ticks 3000] [--reps 3] [--json FILE]

Starts one ``formation router`` and a plain Zenoh client on it that subscribes to every ROS 2 data
key of the bridge's domain (a ROS 2 tool echoing every topic: the bridge's messages are sent, not
only built), then runs ``formation run SPEC --connect ROUTER`` without and with ``--ros2``,
interleaved (A B B A A B ...: the machine drifts), and reports the coordinator's ticks/s (min /
median / max) and the ratio of the medians. Each run with the bridge must deliver every tick's pose
of every agent to the subscriber. ``--json FILE`` writes the figures through ``bench/record.py``
(``bench/results/ros2_bridge.json`` is the committed one).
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
        self.session.declare_subscriber(f"{DOMAIN}/**", self._on_sample)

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
        for r in range(args.reps):
            for kind in (("without", "with") if r % 2 == 0 else ("with", "without")):
                counter.take()
                rate = run(spec, tmp / f"out-{r}-{kind}", endpoint, kind == "with")
                time.sleep(1.0)  # (the bridge's last samples may still be on their way)
                poses, samples = counter.take()
                if kind == "with" and poses != (args.ticks + 1) * agents:
                    raise RuntimeError(f"the subscriber got {poses} poses, expected {(args.ticks + 1) * agents}")
                rates[kind].append(rate)
                loads.append(os.getloadavg()[0])
                print(f"  run {r + 1} {kind:7} the bridge: {rate:7.1f} ticks/s, {samples} ROS samples "
                      f"(load {os.getloadavg()[0]:.1f})", flush=True)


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
    rates: dict[str, list[float]] = {"without": [], "with": []}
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
    ratio = statistics.median(rates["with"]) / statistics.median(rates["without"])
    results = {"spec": args.spec.name, "ticks": args.ticks, "reps": args.reps, "agents": agents,
               "ticks_per_s": rates, "ratio_of_medians": ratio, "load_average": loads}
    print(f"ticks/s without the bridge: {spread(rates['without'], '{:.1f}')}")
    print(f"ticks/s with the bridge:    {spread(rates['with'], '{:.1f}')}")
    print(f"with / without (medians):   {ratio:.3f}")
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
        f"{r['reps']} runs each, interleaved, with one plain Zenoh subscriber of every ROS 2 topic of the bridge "
        "(it received every pose of every tick). The bridge is a niced listener of the world batches the "
        "recorder gets (a few a second), so the target is at most 5 % off.",
        "",
        "| | ticks/s (min / median / max) |",
        "|---|---|",
        f"| without the bridge | {spread(r['ticks_per_s']['without'], '{:.1f}')} |",
        f"| with the bridge | {spread(r['ticks_per_s']['with'], '{:.1f}')} |",
        f"| ratio of the medians | {r['ratio_of_medians']:.3f} |",
        "",
        f"1-minute load average after the runs: {spread(r.get('load_average', []), '{:.1f}')} "
        f"({doc['machine']['cores']} cores; above the core count, other jobs shared the machine and the "
        "figures say more about them than about the bridge).",
    ])


if __name__ == "__main__":
    sys.exit(main())
