"""Reading ``.rrd`` files back in the recording tests (``rerun.chunk.RrdReader``), and shared helpers.

Loopback ports of the recording tests: 27400-27999.
"""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tests.worker_ports import worker_ports
from transport.processes import alive as alive  # (re-exported)
from transport.processes import descendants

PORT_RANGE = worker_ports(27400, 27999)
ROOT = Path(__file__).resolve().parent.parent


def formation(*args: str) -> list[str]:
    """The ``formation`` command line with this interpreter."""
    return [sys.executable, "-m", "formation", *args]


def served_url(proc: subprocess.Popen[str]) -> str:
    """The first line ``formation view --web`` prints (its URL, once it serves); if it ended
    without one, the failure names its exit code and its error instead of comparing ``''``."""
    assert proc.stdout is not None
    line = proc.stdout.readline().strip()
    if not line:
        proc.wait(timeout=20)
        err = "" if proc.stderr is None else proc.stderr.read()
        raise AssertionError(f"formation view ended with {proc.returncode} before serving: {err.strip()!r}")
    return line


def run_cli(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    """``formation ARGS`` as a real child process."""
    return subprocess.run(formation(*args), capture_output=True, text=True, timeout=timeout, check=False,
                          cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})


def children_of(pid: int) -> set[int]:
    """All descendants of ``pid`` (from /proc)."""
    return set(descendants(pid))


@dataclass
class Recording:
    """The chunks of one ``.rrd`` file, grouped by entity path."""

    path: Path
    recording_ids: list[str]
    application_ids: list[str]
    blueprints: int
    batches: dict[str, list[Any]] = field(default_factory=dict)

    @property
    def entities(self) -> set[str]:
        return set(self.batches)

    def rows(self, entity: str, column: str) -> tuple[NDArray[np.int64], list[Any]]:
        """``(ticks, values)`` of every temporal row of ``entity`` that has ``column``, sorted by tick."""
        ticks: list[int] = []
        values: list[Any] = []
        for rb in self.batches.get(entity, []):
            names = rb.schema.names
            if "tick" not in names or column not in names:
                continue
            t = rb.column("tick").to_numpy(zero_copy_only=False)
            v = rb.column(column).to_pylist()
            for tick, value in zip(t, v, strict=True):
                if value is not None:
                    ticks.append(int(tick))
                    values.append(value)
        order = np.argsort(np.array(ticks, dtype=np.int64), kind="stable")
        return np.array(ticks, dtype=np.int64)[order], [values[i] for i in order]

    def static(self, entity: str, column: str) -> Any:
        """The static value of ``column`` on ``entity`` (``None`` if there is none)."""
        for rb in self.batches.get(entity, []):
            if "tick" in rb.schema.names or column not in rb.schema.names:
                continue
            return rb.column(column).to_pylist()[0]
        return None

    def last(self, entity: str, column: str) -> tuple[int, Any]:
        """The row with the largest tick."""
        ticks, values = self.rows(entity, column)
        assert ticks.size, f"{entity} has no temporal {column}"
        return int(ticks[-1]), values[-1]

    def at(self, entity: str, column: str, tick: int) -> Any:
        """The value logged exactly at ``tick`` (the last one if logged several times)."""
        ticks, values = self.rows(entity, column)
        hits = np.flatnonzero(ticks == tick)
        assert hits.size, f"{entity} has no {column} at tick {tick}"
        return values[hits[-1]]


def read_recording(path: Path) -> Recording:
    """Open ``path`` with the SDK's reader and collect the first recording store's chunks."""
    import rerun as rr

    reader = rr.chunk.RrdReader(path)
    stores = reader.recordings()
    rec = Recording(path, [s.recording_id for s in stores], [s.application_id for s in stores],
                    len(reader.blueprints()))
    assert stores, f"{path} holds no recording"
    for chunk in reader.stream(store=stores[0]):
        rec.batches.setdefault(str(chunk.entity_path), []).append(chunk.to_record_batch())
    return rec


def verify(path: Path) -> None:
    """``rerun rrd verify`` must pass."""
    from recording.verify import verify_recording

    verify_recording(path)
