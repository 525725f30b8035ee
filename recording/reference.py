"""The recording of a reference run (``formation simulate``): ``DIR/recording.rrd``.

World truth comes from the trajectory. When every tick was kept (``--stride 1``) each agent's
own view is recomputed exactly as the reference simulator computed it (same sensor functions,
same per-agent random streams, hold-last-value on loss, delay), so the recording has the same
content as a distributed run's: the measurements ``z_ij`` in each agent's frame, its commands,
and the world-frame velocities. With a larger stride only the kept samples are logged and the
velocities are finite differences between them.
"""

from __future__ import annotations

import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rerun as rr  # at import: the recorder entry point fails to load, before any output, without rerun
from numpy.typing import NDArray

from formation.analysis import Analysis
from formation.kinematics import saturate
from formation.metrics import distance_errors, orientation_errors_deg, target_errors
from formation.model import FormationModel
from formation.outputs import atomic_output
from formation.reference import Trajectory
from formation.sensing import SensorStreams, measure
from formation.spec import FormationSpec
from recording import entities as ent
from recording.agent import AgentViewLog
from recording.blueprint import default_blueprint
from recording.segments import remove_later_segments
from recording.stream import open_stream, time_columns
from recording.world import WorldLog

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

RECORDING = "recording.rrd"
#: Ticks per batch sent to Rerun (fewer, larger batches are cheaper) ...
CHUNK = 500
#: ... unless a batch of agent views would hold more than this many numbers (memory bound).
CHUNK_VALUES = 4_000_000


def chunk_ticks(model: FormationModel, ticks: int) -> int:
    """Ticks per batch: all of them for small formations, fewer for big ones (at least 100)."""
    per_tick = model.n * model.slot_index.shape[1] * model.d
    return int(min(max(ticks, 1), max(100, CHUNK_VALUES // per_tick)))
#: The target ghost is logged every this many ticks, a trail segment every ``TRAIL_EVERY``.
GHOST_EVERY = 50
TRAIL_EVERY = 5


@dataclass(frozen=True)
class AgentViews:
    """What every agent measured and commanded on a run of ticks ``k0 .. k0 + C - 1``.

    ``z`` (C, n, K, d) local-frame measurements (padded slots are 0), ``delivered`` (C, n, K),
    ``commands`` (C, n, d) local frame, ``velocities`` (C, n, d) world frame (saturated).
    """

    k0: int
    z: FloatArray
    delivered: BoolArray
    commands: FloatArray
    velocities: FloatArray


def agent_views(model: FormationModel, p: FloatArray, chunk: int = CHUNK,
                state: FloatArray | None = None) -> Iterator[AgentViews]:
    """Replay the reference simulator's sensing and control on a full trajectory ``p`` (T+1, n, d)
    with the robot's state beyond position ``state`` (T+1, n, S; needed when the model has one).

    Yields the views of ticks ``0 .. T-1`` in chunks. Follows :mod:`formation.reference` step by step: neighbour data
    ``p_j(max(k - tau, 0))``, loss with hold-last-value (all delivered at ``k = 0``), Gaussian
    noise in the local frame (the frame of tick ``k``: a unicycle's turns), from the agents' own
    streams. The velocities are the world velocities the single integrator was commanded, the
    double integrator's velocity state, or else the reported points' displacement per period.
    """
    spec = model.spec
    T1 = p.shape[0] - 1  # ticks that sensed and moved
    tau = spec.delay.steps
    idx, valid = model.slot_index, model.slot_valid
    n, K = idx.shape
    sigma, loss = spec.noise.position_sigma, spec.loss.probability
    streams = [SensorStreams(spec.run.seed, int(a), int(k), model.d, sigma, loss)
               for a, k in zip(model.ids, model.degrees, strict=True)]
    vmax = spec.control.max_speed
    law = model.law
    robot = model.robot
    xs = np.zeros((T1 + 1, n, law.exchange_width))  # the law's exchange vectors x(k), replayed too
    xs[0] = law.initial
    last_src = np.zeros((n, K), dtype=np.int64)  # tick whose reading each slot currently holds
    for k0 in range(0, T1, chunk):
        C = min(chunk, T1 - k0)
        noise = np.zeros((C, n, K, model.d))
        lost = np.zeros((C, n, K), dtype=bool)
        if sigma > 0.0 or loss > 0.0:
            for i, s in enumerate(streams):
                nz, ls = s.draw(C)
                noise[:, i, : s.k] = nz
                lost[:, i, : s.k] = ls
        ticks = np.arange(k0, k0 + C)
        delivered = ~lost
        if k0 == 0:
            delivered[0] = True
        src = np.where(delivered, ticks[:, None, None], -1)
        src[0] = np.where(delivered[0], src[0], last_src)
        src = np.maximum.accumulate(src, axis=0)
        last_src = src[-1]
        held = p[np.maximum(src - tau, 0), idx[None]]  # (C, n, K, d) world positions as received
        frames = (np.stack([robot.frames(state[k]) for k in range(k0, k0 + C)]) if robot.turns and state is not None
                  else model.frames)
        z = np.where(valid[..., None], measure(frames, p[k0:k0 + C], held, noise), 0.0)
        u = np.empty((C, n, model.d))
        for c in range(C):  # the law tick by tick, as the reference calls it (its exchange is sequential)
            x_held = np.where(valid[..., None], xs[np.maximum(src[c] - tau, 0), idx], 0.0)
            u[c], xs[k0 + c + 1] = law.command(z[c], xs[k0 + c], x_held)
        if not robot.width:
            v = saturate(np.einsum("nab,cnb->cna", model.frames, u), vmax)
        elif robot.dynamics.state_is_velocity and state is not None:
            v = state[k0:k0 + C]
        else:
            v = (p[k0 + 1:k0 + C + 1] - p[k0:k0 + C]) / spec.run.dt
        yield AgentViews(k0, z, delivered & valid, u, v)


def record_trajectory(spec: FormationSpec, analysis: Analysis, traj: Trajectory, out_dir: Path,
                      recording_id: str | None = None) -> Path:
    """Write ``out_dir/recording.rrd`` (atomically) for the reference trajectory ``traj`` and return its path."""
    model = analysis.model
    dt = spec.run.dt
    out_dir = Path(out_dir)
    final = out_dir / RECORDING
    rid = recording_id or str(uuid.uuid4())
    with atomic_output(final, suffix=".rrd") as tmp:
        rec = open_stream(rid, tmp, default_blueprint(spec))
        rec.send_recording_name(f"{spec.name} (reference)")
        world = WorldLog(rec, model, analysis.target)
        world.log_static()
        ticks = np.rint(traj.t / dt).astype(np.int64)
        full = traj.p.shape[0] == traj.ticks + 1
        effects = [f"noise sigma {spec.noise.position_sigma} m"] if spec.noise.position_sigma else []
        effects += [f"delay {spec.delay.steps} ticks"] if spec.delay.steps else []
        effects += [f"loss probability {spec.loss.probability}"] if spec.loss.probability else []
        world.log_event(f"run start: spec {spec.name!r} (reference simulator), {model.n} agents, {model.d}-D, "
                        f"dt = {dt} s, {traj.ticks} ticks" + (f"; {', '.join(effects)}" if effects else ""),
                        "INFO", 0, 0.0, None)
        states = traj.s
        if full:
            _log_full(rec, world, model, traj.p, ticks, traj.t, states)
        else:
            world.log_event(f"stride > 1: {traj.p.shape[0]} samples kept, agent views not recorded; "
                            "velocities are finite differences", "WARN", 0, 0.0, None)
            v = np.diff(traj.p, axis=0) / np.diff(traj.t)[:, None, None]
            v = np.concatenate([v, v[-1:]], axis=0)
            stride = max(1, int(ticks[1] - ticks[0])) if ticks.size > 1 else 1
            for s in range(0, ticks.size, CHUNK):
                sl = slice(s, s + CHUNK)  # a strided trajectory is short: a fixed size is fine
                world.log_batch(ticks[sl], traj.t[sl], traj.p[sl], v[sl], ghost_every=max(1, GHOST_EVERY // stride),
                                trail_every=max(1, TRAIL_EVERY // stride),
                                states=None if states is None else states[sl])
        last = traj.p[-1]
        errs = np.abs(distance_errors(model, last))
        text = (f"run end: {traj.ticks} ticks in {traj.wall_time_s:.3g} s; max |e| = {errs.max():.3e} m; "
                f"|p - p*| = {target_errors(model, analysis.target, last[None])[0]:.3e} m")
        if model.orient_edges.shape[0]:
            text += "; orientation error " + ", ".join(
                f"{x:.3e}" for x in orientation_errors_deg(model, last)) + " deg"
        world.log_event(text, "INFO", int(ticks[-1]), float(traj.t[-1]), None)
        rec.flush()
        rec.disconnect()
    remove_later_segments(final)  # (of an earlier, longer run into the same directory)
    return final


def _log_full(rec: object, world: WorldLog, model: FormationModel, p: FloatArray, ticks: NDArray[np.int64],
              t: FloatArray, s: FloatArray | None) -> None:
    """Every tick: world truth with exact velocities, each agent's view, and the loss counters
    (``s`` (T+1, n, S) the robot's state beyond position, None when it has none)."""
    assert isinstance(rec, rr.RecordingStream)
    views = {int(a): AgentViewLog(rec, model, int(a)) for a in model.ids}
    for v in views.values():
        v.log_static()
    lost_total = np.zeros(model.n, dtype=np.int64)
    for av in agent_views(model, p, chunk_ticks(model, p.shape[0] - 1), s):
        C = av.z.shape[0]
        sl = slice(av.k0, av.k0 + C)
        world.log_batch(ticks[sl], t[sl], p[sl], av.velocities, ghost_every=GHOST_EVERY, trail_every=TRAIL_EVERY,
                        states=None if s is None else s[sl])
        held = model.slot_valid[None] & ~av.delivered  # (C, n, K) readings held this tick
        held_now = held.sum(axis=2)
        lost_cum = lost_total + np.cumsum(held_now, axis=0)
        lost_total = lost_cum[-1]
        idx = time_columns(ticks[sl], t[sl])
        for i, agent_id in enumerate(int(a) for a in model.ids):
            k = views[agent_id].k
            views[agent_id].log_batch(ticks[sl], t[sl], av.z[:, i, :k], av.delivered[:, i, :k], av.commands[:, i])
            rec.send_columns(ent.agent_metric_path(ent.STALE, agent_id), indexes=idx,
                             columns=rr.Scalars.columns(scalars=held_now[:, i]))
            rec.send_columns(ent.agent_metric_path(ent.LOST, agent_id), indexes=idx,
                             columns=rr.Scalars.columns(scalars=lost_cum[:, i]))
    # the final state (after the last tick): positions only, nothing was sensed or commanded there
    world.log_batch(ticks[-1:], t[-1:], p[-1:], None, ghost_every=1, trail_every=1,
                    states=None if s is None else s[-1:])
