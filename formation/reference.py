"""The centralised reference simulator: the discrete-time semantics of every backend, vectorised.

One tick ``k`` (see the README, "Discrete-time semantics")::

    fresh_ij  = p_j(max(k - tau, 0)), e_j(max(k - tau, 0))   neighbour data, tau = delay.steps
    x_ij      = fresh_ij if delivered else x_ij(k-1)          loss with hold-last-value (all delivered at k = 0)
    z_ij      = R_i^T (x_ij - p_i(k)) + sigma w_ij            measurement in agent i's local frame
    u_i, e_i(k+1) = law(z_i, e_i(k), held e_j)                the spec's control law (formation.law)
    p_i(k+1), s_i(k+1) = dynamics(p_i, s_i, u_i, R_i(k))     ground truth (formation.dynamics; the single
                                                              integrator: p_i + dt sat(R_i u_i))

``e_i`` is the law's exchange vector (most laws have none): it travels with the position
reading, so it is delayed and held with it. ``s_i`` is the robot's state beyond position (the
unicycle's heading, the double integrator's velocity; none for the single integrator); ``R_i(k)``
is the agent's frame at tick ``k``, constant except where the model turns it with the heading.

The random numbers are the agents' own streams (:class:`formation.sensing.SensorStreams`),
drawn in blocks, so a distributed lockstep run reproduces this trajectory to rounding.

A lost agent can be replayed too (what a distributed run does under ``on_agent_loss =
"freeze"``): ``frozen_from`` stops agents from a tick on, and ``silent_from`` stops a neighbour's
readings of an agent from a tick on (it holds the last one it received, counted as lost).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from formation.law import Tables
from formation.model import FormationModel
from formation.sensing import DRAW_BLOCK, SensorStreams, gather_readings, hold_readings, measure

FloatArray = NDArray[np.float64]

#: Ticks of random numbers drawn per block (as the agents' sensors do).
BLOCK = DRAW_BLOCK


@dataclass(frozen=True)
class Trajectory:
    """``t`` (T,) seconds, ``p`` (T, n, d) world positions, sampled every ``stride`` ticks.

    ``p[0]`` is the initial state and ``p[-1]`` the state after the last tick, whatever the stride.
    ``lost`` (n,) counts neighbour readings lost per agent; ``wall_time_s`` the loop's time.
    ``s`` (T, n, S) the robot's state beyond position at the same samples (S = 0 for the single
    integrator).
    """

    t: FloatArray
    p: FloatArray
    ticks: int
    lost: NDArray[np.int64]
    wall_time_s: float
    s: FloatArray | None = None

    @property
    def state(self) -> FloatArray:
        """``s``, or an empty (T, n, 0) array."""
        return self.s if self.s is not None else np.zeros(self.p.shape[:2] + (0,))


class _Randoms:
    """Per-agent streams scattered into padded (BLOCK, n, K, ...) arrays."""

    def __init__(self, model: FormationModel) -> None:
        spec = model.spec
        self.model = model
        self.sigma = spec.noise.position_sigma
        self.loss = spec.loss.probability
        self.streams = [
            SensorStreams(spec.run.seed, int(agent_id), int(k), model.d, self.sigma, self.loss)
            for agent_id, k in zip(model.ids, model.degrees, strict=True)
        ]
        n, K, d = model.slot_index.shape + (model.d,)
        self.noise = np.zeros((n, K, d, BLOCK), order="F")  # tick last: noise[..., b] is contiguous
        self.lost = np.zeros((n, K, BLOCK), dtype=bool, order="F")

    @property
    def active(self) -> bool:
        return self.sigma > 0.0 or self.loss > 0.0

    def refill(self) -> None:
        for i, s in enumerate(self.streams):
            noise, lost = s.draw(BLOCK)
            self.noise[i, : s.k] = noise.transpose(1, 2, 0)
            self.lost[i, : s.k] = lost.T


def _fault_ticks(model: FormationModel, T: int, frozen_from: Mapping[int, int] | None,
                 silent_from: Mapping[tuple[int, int], int] | None) -> tuple[NDArray[np.int64] | None,
                                                                            NDArray[np.int64] | None]:
    """``frozen_from`` as a tick per agent row (n,) and ``silent_from`` as a tick per reading slot
    (n, K); ``T + 1`` (never) where nothing is given, None when the mapping is empty."""

    def row(agent_id: int, what: str) -> int:
        try:
            return model.index_of(agent_id)
        except KeyError:
            raise ValueError(f"{what}: agent {agent_id} is not in the spec") from None

    frozen = silent = None
    if frozen_from:
        frozen = np.full(model.n, T + 1, dtype=np.int64)
        for agent_id, tick in frozen_from.items():
            frozen[row(agent_id, "frozen_from")] = tick
    if silent_from:
        silent = np.full(model.slot_index.shape, T + 1, dtype=np.int64)
        for (reader, source), tick in silent_from.items():
            i, j = row(reader, "silent_from"), row(source, "silent_from")
            slots = np.flatnonzero(model.slot_valid[i] & (model.slot_index[i] == j))
            if slots.size == 0:
                raise ValueError(f"silent_from: agent {source} is not a neighbour of agent {reader}")
            if tick < 1:
                raise ValueError(f"silent_from: tick {tick} of ({reader}, {source}); every reading of tick 0 arrives")
            silent[i, slots[0]] = tick
    return frozen, silent


def simulate(
    model: FormationModel,
    ticks: int | None = None,
    stride: int = 1,
    progress: Callable[[int, FloatArray], None] | None = None,
    progress_every: int = 100,
    clock: Callable[[], float] = time.perf_counter,
    *,
    frozen_from: Mapping[int, int] | None = None,
    silent_from: Mapping[tuple[int, int], int] | None = None,
) -> Trajectory:
    """Run the reference for ``ticks`` periods (default: the spec's) and return the trajectory.

    ``progress(k, p)`` is called every ``progress_every`` ticks with the current positions.

    ``frozen_from`` maps agent ids to the tick ``K`` from which the agent stays in place: its
    velocity is zero at tick ``K`` and after, so ``p(k) = p(K)`` for every ``k >= K`` (the
    coordinator's handling of a lost agent under ``on_agent_loss = "freeze"``).
    ``silent_from`` maps ``(reader, source)`` agent ids to the first tick (>= 1) whose reading of
    ``source`` does not reach ``reader``: from then on ``reader`` holds the last one it received,
    and each held reading counts in ``lost`` like an emulated loss (what the neighbours of a lost
    agent do). Neither changes the random numbers drawn.
    """
    spec = model.spec
    T = spec.run.ticks if ticks is None else ticks
    tau = spec.delay.steps
    dt = spec.run.dt
    # per-agent arrays in Fortran order (formation.sensing.gather_readings): the same numbers, faster
    fortran = np.asfortranarray
    idx, valid = model.slot_index, fortran(model.slot_valid)
    law = replace(model.law, tables=Tables({k: fortran(v) for k, v in model.law.tables.slots.items()},
                                           {k: fortran(v) for k, v in model.law.tables.agents.items()}), valid=valid)
    robot = replace(model.robot, frames0=fortran(model.robot.frames0), initial=fortran(model.robot.initial))
    frames = robot.frames0  # R_i(0): the model's frames
    turns = robot.turns
    s = robot.initial.copy(order="K")  # (n, S) the state beyond position
    randoms = _Randoms(model)
    frozen_tick, silent_tick = _fault_ticks(model, T, frozen_from, silent_from)

    p = fortran(model.positions0.copy())
    history = np.empty((tau + 1,) + p.shape)  # ring buffer of the last tau+1 states
    history[0] = p
    held = gather_readings(p, idx)
    exchange = law.initial  # (n, L): x_i(k); L = 0 for a law without exchanged state
    exchanged = law.exchange_width > 0
    x_history = np.empty((tau + 1,) + exchange.shape)
    x_history[0] = exchange
    x_held = np.zeros(idx.shape + (law.exchange_width,), order="F")  # the neighbours' x_j as held, 0 in padding
    lost_total = np.zeros(model.n, dtype=np.int64)
    samples = [p.copy()]
    states = [s.copy()]
    times = [0.0]
    no_noise = np.zeros(idx.shape + (model.d,), order="F")
    start = clock()
    for k in range(T):
        source = max(k - tau, 0) % (tau + 1)
        fresh = gather_readings(history[source] if tau else p, idx)
        x_fresh = np.where(valid[..., None], gather_readings(x_history[source], idx), 0.0) if exchanged else x_held
        if randoms.active or silent_tick is not None:
            if randoms.active:
                b = k % BLOCK
                if b == 0:
                    randoms.refill()
                noise = randoms.noise[..., b]
                delivered = ~randoms.lost[..., b] if k > 0 else np.ones(idx.shape, dtype=bool)
            else:
                noise, delivered = no_noise, np.ones(idx.shape, dtype=bool)
            if silent_tick is not None:
                delivered = delivered & (k < silent_tick)
            lost_total += np.sum(~delivered & valid, axis=1)
            held = hold_readings(held, fresh, delivered)
            x_held = hold_readings(x_held, x_fresh, delivered) if exchanged else x_held
        else:
            noise, held, x_held = no_noise, fresh, x_fresh
        z = np.where(valid[..., None], measure(frames, p, held, noise), 0.0)
        u, exchange = law.command(z, exchange, x_held)  # the control law: the only call
        p, s = robot.step(p, s, u, frames, None if frozen_tick is None else k >= frozen_tick)
        if turns:
            frames = robot.frames(s)
        if tau:
            history[(k + 1) % (tau + 1)] = p
        if exchanged:
            x_history[(k + 1) % (tau + 1)] = exchange
        if (k + 1) % stride == 0 or k + 1 == T:
            samples.append(p.copy())
            if robot.width:
                states.append(s.copy())
            times.append((k + 1) * dt)
        if progress is not None and (k + 1) % progress_every == 0:
            progress(k + 1, p)
    wall = clock() - start
    return Trajectory(np.array(times), np.array(samples), T, lost_total, wall,
                      np.array(states) if robot.width else None)
