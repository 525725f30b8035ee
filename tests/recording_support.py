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

from tests.distributed_support import free_port as shared_free_port

PORT_RANGE = (27400, 27999)
ROOT = Path(__file__).resolve().parent.parent


def free_port() -> int:
    """A free loopback TCP port in the recording tests' range."""
    return shared_free_port(PORT_RANGE)


def formation(*args: str) -> list[str]:
    """The ``formation`` command line with this interpreter."""
    return [sys.executable, "-m", "formation", *args]


def run_cli(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    """``formation ARGS`` as a real child process."""
    return subprocess.run(formation(*args), capture_output=True, text=True, timeout=timeout, check=False,
                          cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})


def children_of(pid: int) -> set[int]:
    """All descendants of ``pid`` (from /proc)."""
    out: set[int] = set()
    todo = [pid]
    while todo:
        p = todo.pop()
        try:
            tasks = os.listdir(f"/proc/{p}/task")
        except FileNotFoundError:
            continue
        for t in tasks:
            try:
                with open(f"/proc/{p}/task/{t}/children") as f:
                    kids = {int(x) for x in f.read().split()}
            except FileNotFoundError:
                continue
            new = kids - out
            out |= new
            todo.extend(new)
    return out


def alive(pid: int) -> bool:
    """Whether ``pid`` exists and is not a zombie."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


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
    from recording.merge import verify_recording

    verify_recording(path)


def _child_world(spec_path: str, traj: str, out: str, rid: str, mode: str) -> None:
    """One coordinator-like process: replays ``traj`` into a WorldRecorder."""
    import time

    from formation.analysis import analyse
    from formation.spec import load_spec
    from recording.world import WorldRecorder

    spec = load_spec(spec_path)
    analysis = analyse(spec)
    with np.load(traj) as data:
        p = data["p"]
    dt = spec.run.dt
    rec = WorldRecorder(spec, analysis, Path(out), rid, mode, batch_ticks=16)
    for agent in spec.ids:
        rec.event(f"agent {agent} joined")
    T = p.shape[0] - 1
    for k in range(T + 1):
        v = (p[k + 1] - p[k]) / dt if k < T else np.zeros_like(p[k])
        rec.tick(k, k * dt, p[k], v, time.time() if mode == "realtime" else None)
        if k % 10 == 0:
            for agent in spec.ids:
                rec.agent_stats(agent, None if k == 0 else 0.25 + 0.001 * agent, k % 3, k // 10, k, k * dt)
    rec.event("run end: test", "INFO")
    print(rec.close())


def _child_agent(spec_path: str, traj: str, out: str, rid: str, agent: str) -> None:
    """One agent-like process: logs z = R_i^T (p_j - p_i) from ``traj``; every 7th reading is held."""
    from formation.model import compile_model
    from formation.spec import load_spec
    from recording.agent import AgentRecorder

    model = compile_model(load_spec(spec_path))
    agent_id = int(agent)
    i = model.index_of(agent_id)
    nbrs = model.neighbourhood(agent_id).ids
    cols = [model.index_of(j) for j in nbrs]
    with np.load(traj) as data:
        p = data["p"]
    rec = AgentRecorder(model.spec, agent_id, Path(out), rid, batch_ticks=16)
    for k in range(p.shape[0] - 1):
        z = (p[k][cols] - p[k][i]) @ model.frames[i]  # R_i^T (p_j - p_i), row-wise
        delivered = np.array([(k + s) % 7 != 0 for s in range(len(nbrs))])
        rec.sense(k, k * model.spec.run.dt, z, nbrs, delivered, np.full(model.d, 0.1 * agent_id))
    print(rec.close())


if __name__ == "__main__":
    role, *rest = sys.argv[1:]
    {"world": _child_world, "agent": _child_agent}[role](*rest)
