"""Many runs of one formation at once: the reference simulator with the runs on a batch axis.

Runs that share the graph, the tick count and period, the control law (with its gains) and the
robot model are stacked: the agents of run ``b`` are rows ``b n .. b n + n - 1`` of every
``(B n, ...)`` array, and each neighbour slot points at a row of its own run. Everything else is
per run: initial positions, frames (a compass error, a seed's random frames), the law's tables,
the delay ``tau_b`` (one ring buffer of the largest delay; run ``b`` reads ``p(max(k - tau_b,
0))``), the noise ``sigma_b`` and the loss probability ``q_b``.

Bit for bit the reference (:func:`formation.reference.simulate`): every operation of a tick is
the reference's, element by element on a longer agent axis (a law and a robot model compute row
``i`` from row ``i`` only: :attr:`formation.registry.Plugin.batchable`); no sum crosses a run.
Each run draws its own random streams (:class:`formation.sensing.SensorStreams` from its seed and
the agent ids) in blocks of :func:`draw_block` ticks; a generator gives the same numbers drawn
at once or tick by tick (``tests/test_batch.py`` checks both methods used).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from formation.dynamics import BoundDynamics
from formation.law import Tables
from formation.model import FormationModel
from formation.sensing import DRAW_BLOCK, SensorStreams, gather_readings, hold_readings, measure
from formation.spec import FormationSpec

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]

#: Bytes of random numbers a batch keeps drawn ahead (all runs together).
DRAW_BYTES = 64 * 2**20


class NotBatchableError(Exception):
    """Runs that cannot share a batch; the message says why (one line)."""


@dataclass(frozen=True)
class BatchTrajectory:
    """``t`` (T,) s; ``p`` (B, T, n, d) world positions of each run, sampled every ``stride``
    ticks (``p[:, 0]`` the initial state, ``p[:, -1]`` the last); ``s`` (B, T, n, S) the state
    beyond position or None (S = 0); ``lost`` (B, n) readings lost per agent; ``aborted`` (B,)
    runs the guard stopped (their samples after that are meaningless); ``wall_time_s`` the loop's."""

    t: FloatArray
    p: FloatArray
    s: FloatArray | None
    lost: NDArray[np.int64]
    aborted: BoolArray
    ticks: int
    wall_time_s: float

    def run(self, b: int) -> tuple[FloatArray, FloatArray]:
        """``t`` and run ``b``'s ``p`` (T, n, d) as one C-contiguous array, as the reference gives it."""
        return self.t, np.ascontiguousarray(self.p[b])


def batch_key(spec: FormationSpec) -> tuple[Any, ...]:
    """What runs must share to be stacked (equal keys may batch): dimension, agents, graph,
    ticks, period, control (law, gains, speed limit) and robot model."""
    return (spec.dimension, spec.ids, tuple(e.agents for e in spec.edges), tuple(o.agents for o in spec.orientation),
            spec.run.ticks, spec.run.dt, spec.control, spec.dynamics)


def why_not_batchable(model: FormationModel) -> str | None:
    """None if runs of ``model``'s law and robot model may be stacked, else the reason."""
    law, robot = model.law.law, model.robot.dynamics
    if not type(law).batchable:
        return f"law {law.name!r} declares batchable = False"
    if not law.has_batch():
        return f"law {law.name!r} has only its per-agent form (the reference loops over its agents)"
    if not type(robot).batchable:
        return f"dynamics model {robot.name!r} declares batchable = False"
    return None


def draw_block(runs_agents: int, slots: int, d: int, ticks: int) -> int:
    """Ticks of random numbers drawn at once for ``runs_agents`` streams of ``slots`` readings:
    at least the reference's :data:`formation.sensing.DRAW_BLOCK`, as many as
    :data:`DRAW_BYTES` allows, at most the whole run."""
    per_tick = max(runs_agents * slots * (8 * d + 1), 1)
    return int(min(max(DRAW_BLOCK, DRAW_BYTES // per_tick), max(ticks, 1)))


def _stack_tables(tables: Sequence[Tables], n: int) -> Tables:
    def stack(parts: list[NDArray[Any]], name: str) -> NDArray[Any]:
        if any(a.ndim == 0 or a.shape[0] != n for a in parts):
            raise NotBatchableError(f"law table {name!r} is not one row per agent")
        return np.concatenate(parts, axis=0)

    first = tables[0]
    try:
        slots = {k: stack([t.slots[k] for t in tables], k) for k in first.slots}
        agents = {k: stack([t.agents[k] for t in tables], k) for k in first.agents}
    except (KeyError, ValueError) as err:
        raise NotBatchableError(f"law tables differ between runs ({err})") from None
    return Tables(slots, agents)


def fortran(a: NDArray[Any]) -> NDArray[Any]:
    """``a`` in Fortran (component-major) order (a copy only if needed)."""
    return np.asfortranarray(a)


def simulate_models(
    models: Sequence[FormationModel], ticks: int | None = None, stride: int = 1, *,
    guard: Callable[[int, FloatArray], BoolArray] | None = None, guard_every: int = 10,
    progress: Callable[[int], None] | None = None, progress_every: int = 100,
    clock: Callable[[], float] = time.perf_counter,
) -> BatchTrajectory:
    """Run every model's spec for ``ticks`` periods (default: the specs', all equal) at once.

    ``guard(k, p)`` is called every ``guard_every`` ticks (where the reference calls its progress
    callback) with ``p`` (B, n, d) and returns the runs (B,) to stop there (they are marked
    ``aborted``; what they compute on is ignored). Raises :class:`NotBatchableError` when the
    models cannot share a batch (:func:`batch_key`, :func:`why_not_batchable`).
    """
    if not models:
        raise ValueError("no runs")
    first = models[0]
    key = batch_key(first.spec)
    for mdl in models[1:]:
        if batch_key(mdl.spec) != key:
            raise NotBatchableError("the runs differ in graph, ticks, dt, control or robot model")
    reason = why_not_batchable(first)
    if reason is not None:
        raise NotBatchableError(reason)
    B, n, d = len(models), first.n, first.d
    K = first.slot_index.shape[1]
    spec = first.spec
    T = spec.run.ticks if ticks is None else ticks
    dt = spec.run.dt
    laws = [mdl.law for mdl in models]
    robots = [mdl.robot for mdl in models]
    law = laws[0].law
    if any(r.width != robots[0].width for r in robots) or any(b.exchange_width != laws[0].exchange_width
                                                                for b in laws):
        raise NotBatchableError("the runs' laws or robot states differ in shape")
    # Every per-agent array is kept component-major (Fortran order: the agent axis fastest), so
    # that the laws' slot and coordinate slices are contiguous: the same operations on the same
    # numbers (so the same bits), 3-5x faster on a long agent axis.
    tables = _stack_tables([b.tables for b in laws], n)
    tables = Tables({k: fortran(v) for k, v in tables.slots.items()},
                    {k: fortran(v) for k, v in tables.agents.items()})
    offsets = (np.arange(B, dtype=np.int64) * n)[:, None, None]
    idx = (first.slot_index[None] + offsets).reshape(B * n, K)
    valid = fortran(np.tile(first.slot_valid, (B, 1)))
    robot = BoundDynamics(robots[0].dynamics, fortran(np.concatenate([r.frames0 for r in robots])),
                          np.concatenate([r.turning for r in robots]),
                          fortran(np.concatenate([r.initial for r in robots])), robots[0].dt, robots[0].max_speed)
    frames = robot.frames0
    s = robot.initial.copy(order="K")
    taus = np.array([mdl.spec.delay.steps for mdl in models], dtype=np.int64)
    H = int(taus.max()) + 1  # ring buffer of the last H states (the largest delay's)
    sigmas = [mdl.spec.noise.position_sigma for mdl in models]
    losses = [mdl.spec.loss.probability for mdl in models]
    active = [b for b in range(B) if sigmas[b] > 0.0 or losses[b] > 0.0]
    lossy = any(q > 0.0 for q in losses)
    streams = {b: [SensorStreams(models[b].spec.run.seed, int(agent_id), int(k), d, sigmas[b], losses[b])
                   for agent_id, k in zip(models[b].ids, models[b].degrees, strict=True)] for b in active}
    block = draw_block(len(active) * n, K, d, T) if active else 1
    noise_block = np.zeros((B * n, K, d, block), order="F")  # tick last: noise_block[..., b] is contiguous
    lost_block = np.zeros((B * n, K, block), dtype=bool, order="F")
    everyone = np.ones((B * n, K), dtype=bool, order="F")
    turns = robot.turns

    p = fortran(np.concatenate([mdl.positions0 for mdl in models]))
    history = np.empty((H,) + p.shape)
    history[0] = p
    held = gather_readings(p, idx)
    exchange = fortran(np.concatenate([b.initial for b in laws]))  # (B n, L)
    exchanged = laws[0].exchange_width > 0
    x_history = np.empty((H,) + exchange.shape)
    x_history[0] = exchange
    x_held = np.zeros(idx.shape + (laws[0].exchange_width,), order="F")
    lost_total = np.zeros(B * n, dtype=np.int64)
    samples_at = [k for k in range(1, T + 1) if k % stride == 0 or k == T]
    P = np.empty((len(samples_at) + 1, B * n, d))
    P[0] = p
    S = np.empty((len(samples_at) + 1,) + s.shape) if robot.width else None
    if S is not None:
        S[0] = s
    times = [0.0] + [k * dt for k in samples_at]
    aborted = np.zeros(B, dtype=bool)
    row = 1
    source: IntArray | None = None
    start = clock()
    for k in range(T):
        if H > 1:
            source = np.repeat(np.maximum(k - taus, 0) % H, n)[idx]  # (B n, K) the ring row each slot reads
            fresh = gather_readings(history, idx, source)
        else:
            fresh = gather_readings(p, idx)
        if exchanged:
            gathered = gather_readings(x_history, idx, source) if H > 1 else gather_readings(exchange, idx)
            x_fresh = np.where(valid[..., None], gathered, 0.0)
        else:
            x_fresh = x_held
        if active:
            b = k % block
            if b == 0:
                for r in active:
                    for i, stream in enumerate(streams[r]):
                        noise, lost = stream.draw(min(block, T - k))
                        row_i = r * n + i
                        noise_block[row_i, : stream.k, :, : noise.shape[0]] = noise.transpose(1, 2, 0)
                        lost_block[row_i, : stream.k, : lost.shape[0]] = lost.T
                if lossy:  # the block's lost readings, counted at once (none at tick 0: all delivered)
                    first_tick, ticks_drawn = (1 if k == 0 else 0), min(block, T - k)
                    lost_total += np.sum(lost_block[..., first_tick:ticks_drawn] & valid[..., None], axis=(1, 2))
            noise = noise_block[..., b]
            if lossy:
                delivered = ~lost_block[..., b] if k > 0 else everyone
                held = hold_readings(held, fresh, delivered)
                x_held = hold_readings(x_held, x_fresh, delivered) if exchanged else x_held
            else:  # every reading delivered: holding changes nothing
                held, x_held = fresh, x_fresh
        else:
            noise, held, x_held = noise_block[..., 0], fresh, x_fresh
        z = np.where(valid[..., None], measure(frames, p, held, noise), 0.0)
        u, exchange = law.batch(tables, z, valid, exchange, x_held)
        p, s = robot.step(p, s, u, frames, None)
        if turns:
            frames = robot.frames(s)
        if H > 1:
            history[(k + 1) % H] = p
            if exchanged:
                x_history[(k + 1) % H] = exchange
        if (k + 1) % stride == 0 or k + 1 == T:
            P[row] = p
            if S is not None:
                S[row] = s
            row += 1
        if guard is not None and (k + 1) % guard_every == 0:
            aborted |= guard(k + 1, np.reshape(p, (B, n, d), order="C"))
        if progress is not None and (k + 1) % progress_every == 0:
            progress(k + 1)
    wall = clock() - start
    out_p = P.reshape(P.shape[0], B, n, d).transpose(1, 0, 2, 3)
    out_s = None if S is None else S.reshape(S.shape[0], B, n, -1).transpose(1, 0, 2, 3)
    return BatchTrajectory(np.array(times), out_p, out_s, lost_total.reshape(B, n), aborted, T, wall)
