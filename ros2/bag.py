"""``formation bag``: a finished run as a ROS 2 bag (rosbag2, MCAP storage, CDR, ROS 2 Jazzy types).

The bag is written with ``rosbags``' rosbag2 writer (its typestore gives the message definitions
and RIHS01 hashes stored in the file) into a temporary bag directory, and its one ``.mcap`` file
becomes ``--out`` through the project's atomic-write helper: a failed or interrupted write leaves
nothing behind. Each message is logged at its simulated time (ns from 0: the run's start is the
bag's start), the same as its header stamp.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from formation.errors import UsageError
from formation.outputs import atomic_output
from formation.run_files import Run
from ros2.messages import DEFAULT_PREFIX, TickMessages, serialize, stamp_ns

#: Tolerance (s) when thinning to --rate: an instant this close to the next due time is kept.
RATE_SLACK_S = 1e-9


@dataclass(frozen=True)
class BagReport:
    """What was written: the path, the instants kept and the messages per topic."""

    path: Path
    instants: int
    messages: dict[str, int]


def kept_rows(t: np.ndarray, rate_hz: float | None) -> list[int]:
    """The rows of ``t`` (s, increasing) kept at ``rate_hz`` (None: all): the first, then each one
    at least ``1 / rate_hz`` after the last kept, and always the last."""
    if rate_hz is None:
        return list(range(len(t)))
    period = 1.0 / rate_hz
    rows, due = [], -np.inf
    for r, tr in enumerate(t):
        if tr >= due - RATE_SLACK_S:
            rows.append(r)
            due = float(tr) + period
    if rows[-1] != len(t) - 1:
        rows.append(len(t) - 1)
    return rows


def write_bag(run: Run, out: Path, rate_hz: float | None = None, prefix: str = DEFAULT_PREFIX) -> BagReport:
    """Write ``run`` to ``out`` (a ``.mcap`` file); returns what was written.

    ``cmd`` at row ``r`` is ``(p[r + 1] - p[r]) / (t[r + 1] - t[r])``, the world velocity applied
    over that step of the trajectory (the last row has none)."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    from ros2.messages import typestore

    if out.exists() and out.is_dir():
        raise UsageError(f"--out: {out} is a directory (expected a file name ending in .mcap)")
    if not out.parent.is_dir():
        raise UsageError(f"--out: {out.parent} is not a directory")
    factory = TickMessages(run.model, prefix)
    rows = kept_rows(run.t, rate_hz)
    counts: dict[str, int] = {}
    work = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        with atomic_output(out, suffix=".mcap") as tmp:
            bag_dir = work / out.stem  # (rosbags names the file after it: the metadata inside names out)
            writer = Writer(bag_dir, version=9, storage_plugin=StoragePlugin.MCAP)
            with writer:
                connections = {ch.topic: writer.add_connection(ch.topic, ch.msgtype, typestore=typestore())
                               for ch in factory.channels}
                last = len(run.t) - 1
                for r in rows:
                    velocity = (run.p[r + 1] - run.p[r]) / (run.t[r + 1] - run.t[r]) if r < last else None
                    state = run.state[r] if run.state is not None else None
                    ns = stamp_ns(float(run.t[r]))
                    for channel, msg in factory.messages(float(run.t[r]), run.p[r], state, velocity):
                        writer.write(connections[channel.topic], ns, serialize(msg, channel.msgtype))
                        counts[channel.topic] = counts.get(channel.topic, 0) + 1
            files = sorted(bag_dir.glob("*.mcap"))
            if len(files) != 1:
                raise RuntimeError(f"rosbags wrote {len(files)} .mcap files, expected 1")
            os.replace(files[0], tmp)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return BagReport(path=out, instants=len(rows), messages=counts)
