"""World truth of a run in Rerun: :class:`WorldLog` turns batches of true states into columns.

It is shared by the reference recorder (:mod:`recording.reference`, ``formation simulate``) and
the run's recorder (:mod:`recording.recorder`, ``formation recorder``), so both recordings hold
the same entities.

What is logged (entity paths in :mod:`recording.entities`): positions with labels, a trail,
the shape edges as lines (orientation edges in red, with their desired vectors as arrows from
``p_i``), the nearest target formation as a faint ghost, the centroid, each agent's local frame
as a transform with axes, the velocities as arrows (world frame), and the time series of every
edge's distance error, every orientation edge's angle error (degrees), the potential ``V``,
``|p - p*|`` and their ``log10``; per-agent latency/stale/lost counts; a text log.

Under a robot model with a state beyond position (:mod:`formation.dynamics`): a unicycle's heading
as an arrow from its wheel axle's centre (``/world/heading``), the frames of the agents without a
compass turning with it, and a heading series per agent (degrees, wrapped to (-180, 180]); a speed
series per agent (``|velocity|`` of the reported point, m/s) for every model but the single
integrator. The double integrator's velocity arrows are its velocity state.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from formation.metrics import distance_errors, orientation_errors_deg, potential
from formation.model import FormationModel
from recording import entities as ent
from recording.blueprint import upright_path
from recording.stream import Stream, line_strips, set_time, time_columns

FloatArray = NDArray[np.float64]

#: The static y-flip that makes Rerun's y-down 2-D views show the world y-up.
Y_FLIP = np.diag([1.0, -1.0, 1.0])


def frame_quaternions(frames: FloatArray) -> NDArray[np.float32]:
    """Unit quaternions ``(x, y, z, w)`` (n, 4) of the local frames ``R_i`` (n, d, d).

    2-D frames are rotations about the z axis of the 3-D scene the viewer draws them in.
    """
    from scipy.spatial.transform import Rotation

    n, d = frames.shape[0], frames.shape[1]
    full = np.tile(np.eye(3), (n, 1, 1))
    full[:, :d, :d] = frames
    quat: NDArray[np.float32] = Rotation.from_matrix(full).as_quat().astype(np.float32)
    return quat


def heading_quaternions(theta: FloatArray) -> NDArray[np.float32]:
    """Unit quaternions ``(x, y, z, w)`` (B, 4) of rotations by ``theta`` (B,) rad about the z axis."""
    half = 0.5 * theta
    zeros = np.zeros_like(half)
    out: NDArray[np.float32] = np.stack([zeros, zeros, np.sin(half), np.cos(half)], axis=-1).astype(np.float32)
    return out


def scale_of(model: FormationModel) -> float:
    """A length (m) to size markers by: the median desired edge length."""
    return float(np.median(model.distances))


def nearest_targets(model: FormationModel, target: FloatArray, positions: FloatArray) -> FloatArray:
    """:func:`formation.metrics.nearest_target` for a batch: ``positions`` (B, n, d) -> (B, n, d).

    With orientation control: the target translated to each centroid; without: the target moved
    by the best orthogonal map (reflections allowed) onto each configuration (batched Procrustes).
    """
    centroid = positions.mean(axis=1, keepdims=True)  # (B, 1, d)
    a = target - target.mean(axis=0)
    if model.orient_edges.shape[0]:
        out: FloatArray = a[None] + centroid
        return out
    b = positions - centroid
    u, _, vt = np.linalg.svd(np.einsum("na,bnc->bac", a, b))
    rot = u @ vt  # (B, d, d)
    moved: FloatArray = np.einsum("na,bac->bnc", a, rot) + centroid
    return moved


def _pad3(v: FloatArray) -> FloatArray:
    """(..., d) -> (..., 3) with zero z for 2-D."""
    if v.shape[-1] == 3:
        return v
    out: FloatArray = np.concatenate([v, np.zeros(v.shape[:-1] + (1,))], axis=-1)
    return out


class WorldLog:
    """Logs world truth of one formation into a recording stream (static layer + batches)."""

    def __init__(self, rec: Stream, model: FormationModel, target: FloatArray) -> None:
        import rerun as rr

        self.rr = rr
        self.rec = rec
        self.model = model
        self.target = target
        self.d = model.d
        self.ids = [int(i) for i in model.ids]
        self.edge_names = [ent.edge_name(self.ids[a], self.ids[b]) for a, b in model.edges]
        self.orient_names = [ent.edge_name(self.ids[a], self.ids[b]) for a, b in model.orient_edges]
        self.quats = frame_quaternions(model.frames)
        self.robot = model.robot
        self.heading = self.robot.dynamics.heading  # draw headings (arrows, turning frames, series)
        self.speed = self.robot.width > 0  # a speed series per agent
        self.Points: Any = rr.Points2D if self.d == 2 else rr.Points3D
        self.Lines: Any = rr.LineStrips2D if self.d == 2 else rr.LineStrips3D
        self.Arrows: Any = rr.Arrows2D if self.d == 2 else rr.Arrows3D
        self._trail_end: FloatArray | None = None  # last point of the trail logged so far (n, d)

    # ------------------------------------------------------------------ static layer

    def log_static(self) -> None:
        """Everything that does not change with time: labels, colours, sizes, series names."""
        rr, rec, model = self.rr, self.rec, self.model
        n = model.n
        s = scale_of(model)
        colours = ent.agent_colours(n)
        labels = [str(i) for i in self.ids]
        if self.d == 3:
            rec.log(ent.WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        else:  # Rerun's 2-D views draw y down: flip once so that the world is drawn y-up
            rec.log(ent.WORLD, rr.Transform3D(mat3x3=Y_FLIP), static=True)
        rec.log(ent.POSITIONS, self.Points.from_fields(colors=colours, labels=labels, radii=0.05 * s,
                                                     show_labels=True), static=True)
        rec.log(ent.TRAIL, self.Lines.from_fields(colors=colours, radii=0.006 * s), static=True)
        rec.log(ent.VELOCITY, self.Arrows.from_fields(colors=colours, radii=0.006 * s), static=True)
        rec.log(ent.CENTROID, self.Points.from_fields(colors=[ent.CENTROID_COLOUR], radii=0.025 * s,
                                                    labels=["centroid"], show_labels=False), static=True)
        # the ghost: in 2-D wide and drawn under everything; in 3-D (no draw order) thinner than the truth
        if self.d == 2:
            ghost_points = self.Points.from_fields(colors=[ent.TARGET_COLOUR], radii=0.06 * s, draw_order=-10.0)
            ghost_lines = self.Lines.from_fields(colors=[ent.TARGET_COLOUR], radii=0.02 * s, draw_order=-10.0)
        else:
            ghost_points = self.Points.from_fields(colors=[ent.TARGET_COLOUR], radii=0.03 * s)
            ghost_lines = self.Lines.from_fields(colors=[ent.TARGET_COLOUR], radii=0.004 * s)
        rec.log(ent.TARGET, ghost_points, static=True)
        rec.log(ent.TARGET_EDGES, ghost_lines, static=True)
        oriented = {frozenset((int(a), int(b))) for a, b in model.orient_edges}
        for name, (a, b) in zip(self.edge_names, model.edges, strict=True):
            is_o = frozenset((int(a), int(b))) in oriented
            rec.log(f"{ent.EDGES}/{name}", self.Lines.from_fields(
                colors=[ent.ORIENTATION_COLOUR if is_o else ent.EDGE_COLOUR], radii=(0.014 if is_o else 0.008) * s,
                labels=[name], show_labels=False), static=True)
            rec.log(f"{ent.DISTANCE_ERROR}/{name}", rr.SeriesLines(names=[f"e {name} (m)"]), static=True)
        for k, (name, vec) in enumerate(zip(self.orient_names, model.orient_vectors, strict=True)):
            rec.log(f"{ent.ORIENTATION}/{name}", self.Arrows.from_fields(
                vectors=[vec], colors=[(*ent.ORIENTATION_COLOUR[:3], 110)], radii=0.01 * s,
                labels=[f"desired {name}"], show_labels=False), static=True)
            rec.log(f"{ent.ORIENTATION_ERROR}/{name}", rr.SeriesLines(names=[f"angle error {name} (deg)"],
                                                                     colors=[ent.series_colour(k)]), static=True)
        axis = 0.3 * s
        for k, agent_id in enumerate(self.ids):
            path = ent.agent_path(agent_id)
            if self.d == 3:
                rec.log(path, rr.TransformAxes3D(axis_length=axis), static=True)
            else:
                rec.log(f"{path}/axes", rr.Arrows2D(origins=[[0.0, 0.0], [0.0, 0.0]],
                                                    vectors=[[axis, 0.0], [0.0, axis]],
                                                    colors=ent.AXIS_COLOURS[:2], radii=0.006 * s), static=True)
                rec.log(upright_path(agent_id), rr.Transform3D(mat3x3=Y_FLIP), static=True)
            colour = [ent.agent_colour(k)]
            rec.log(ent.agent_metric_path(ent.LATENCY, agent_id),
                    rr.SeriesLines(names=[f"agent {agent_id} latency (ms)"], colors=colour), static=True)
            rec.log(ent.agent_metric_path(ent.STALE, agent_id),
                    rr.SeriesLines(names=[f"agent {agent_id} stale"], colors=colour), static=True)
            rec.log(ent.agent_metric_path(ent.LOST, agent_id),
                    rr.SeriesLines(names=[f"agent {agent_id} lost"], colors=colour), static=True)
            if self.heading:
                rec.log(ent.agent_metric_path(ent.HEADING_DEG, agent_id),
                        rr.SeriesLines(names=[f"agent {agent_id} heading (deg)"], colors=colour), static=True)
            if self.speed:
                rec.log(ent.agent_metric_path(ent.SPEED, agent_id),
                        rr.SeriesLines(names=[f"agent {agent_id} speed (m/s)"], colors=colour), static=True)
        if self.heading:
            rec.log(ent.HEADING, self.Arrows.from_fields(colors=colours, radii=0.012 * s), static=True)
        rec.log(ent.POTENTIAL, rr.SeriesLines(names=["V (unit gains)"]), static=True)
        rec.log(ent.TARGET_ERROR, rr.SeriesLines(names=["|p - p*| (m)"]), static=True)
        rec.log(f"{ent.LOG10}/target_error",
                rr.SeriesLines(names=["log10 |p - p*|"], colors=[ent.LOG10_TARGET_COLOUR]), static=True)
        rec.log(f"{ent.LOG10}/max_distance_error",
                rr.SeriesLines(names=["log10 max |e_k|"], colors=[ent.LOG10_DISTANCE_COLOUR]), static=True)

    # ------------------------------------------------------------------ batches

    def log_batch(self, ticks: NDArray[np.int64], sim_time: FloatArray, positions: FloatArray,
                  velocities: FloatArray | None, wall_time: FloatArray | None = None,
                  ghost_every: int | None = None, trail_every: int | None = None,
                  states: FloatArray | None = None) -> None:
        """Log ``B`` ticks: ``ticks`` (B,), ``sim_time`` (B,) s, ``positions``/``velocities`` (B, n, d) world.

        ``wall_time`` (B,) Unix seconds or ``None``; ``velocities`` ``None`` logs no arrows. The
        target ghost is logged at every ``ghost_every``-th row (``None``: at the first row only), a
        trail segment (the path since the previous segment) every ``trail_every`` rows (``None``:
        one segment, at the last row). ``states`` (B, n, S) is the robot's state beyond position
        (needed when the model has one).
        """
        rr, rec, model = self.rr, self.rec, self.model
        B, n, d = positions.shape
        if B == 0:
            return
        idx = time_columns(ticks, sim_time, wall_time)
        flat = positions.reshape(B * n, d).astype(np.float32)
        per_row = np.full(B, n)
        rec.send_columns(ent.POSITIONS, indexes=idx, columns=self.Points.columns(positions=flat).partition(per_row))
        self._log_trail(ticks, sim_time, positions, wall_time, trail_every)
        if velocities is not None:
            rec.send_columns(ent.VELOCITY, indexes=idx, columns=self.Arrows.columns(
                origins=flat, vectors=velocities.reshape(B * n, d).astype(np.float32)).partition(per_row))
        rec.send_columns(ent.CENTROID, indexes=idx, columns=self.Points.columns(positions=positions.mean(axis=1)))
        for name, (a, b) in zip(self.edge_names, model.edges, strict=True):
            strips = np.stack([positions[:, a], positions[:, b]], axis=1)  # (B, 2, d)
            rec.send_columns(f"{ent.EDGES}/{name}", indexes=idx,
                             columns=self.Lines.columns(strips=line_strips(strips, np.full(B, 2), d)))
        for name, (a, _b) in zip(self.orient_names, model.orient_edges, strict=True):
            rec.send_columns(f"{ent.ORIENTATION}/{name}", indexes=idx,
                             columns=self.Arrows.columns(origins=positions[:, a].astype(np.float32)))
        translations = _pad3(positions).astype(np.float32)
        turning = self.robot.turning
        theta = self.robot.dynamics.heading_of(states) if self.heading and states is not None else None  # (B, n)
        for k, agent_id in enumerate(self.ids):
            quats = (heading_quaternions(theta[:, k]) if theta is not None and turning[k]
                     else np.repeat(self.quats[k][None], B, axis=0))
            rec.send_columns(ent.agent_path(agent_id), indexes=idx, columns=rr.Transform3D.columns(
                translation=translations[:, k], quaternion=quats))
        if theta is not None and states is not None:
            self._log_headings(idx, positions, states, theta)
        if self.speed and velocities is not None:
            speeds = np.linalg.norm(velocities, axis=2)  # (B, n)
            for k, agent_id in enumerate(self.ids):
                rec.send_columns(ent.agent_metric_path(ent.SPEED, agent_id), indexes=idx,
                                 columns=rr.Scalars.columns(scalars=speeds[:, k]))
        # time series
        errs = distance_errors(model, positions)  # (B, m)
        for j, name in enumerate(self.edge_names):
            rec.send_columns(f"{ent.DISTANCE_ERROR}/{name}", indexes=idx,
                             columns=rr.Scalars.columns(scalars=errs[:, j]))
        if self.orient_names:
            phi = orientation_errors_deg(model, positions)  # (B, mo)
            for j, name in enumerate(self.orient_names):
                rec.send_columns(f"{ent.ORIENTATION_ERROR}/{name}", indexes=idx,
                                 columns=rr.Scalars.columns(scalars=phi[:, j]))
        rec.send_columns(ent.POTENTIAL, indexes=idx, columns=rr.Scalars.columns(scalars=potential(model, positions)))
        near = nearest_targets(model, self.target, positions)
        terr = np.linalg.norm((positions - near).reshape(B, n * d), axis=1)
        rec.send_columns(ent.TARGET_ERROR, indexes=idx, columns=rr.Scalars.columns(scalars=terr))
        tiny = np.finfo(float).tiny
        rec.send_columns(f"{ent.LOG10}/target_error", indexes=idx,
                         columns=rr.Scalars.columns(scalars=np.log10(np.maximum(terr, tiny))))
        worst = np.max(np.abs(errs), axis=1)
        rec.send_columns(f"{ent.LOG10}/max_distance_error", indexes=idx,
                         columns=rr.Scalars.columns(scalars=np.log10(np.maximum(worst, tiny))))
        # the ghost of the nearest target formation, every ``ghost_every`` rows (default: the first row)
        rows = np.arange(0, B, ghost_every or B)
        ghosts = near[rows]  # (G, n, d)
        gidx = time_columns(ticks[rows], sim_time[rows], None if wall_time is None else wall_time[rows])
        G, m = rows.size, model.edges.shape[0]
        rec.send_columns(ent.TARGET, indexes=gidx, columns=self.Points.columns(
            positions=ghosts.reshape(G * n, d).astype(np.float32)).partition(np.full(G, n)))
        gstrips = np.stack([ghosts[:, model.edges[:, 0]], ghosts[:, model.edges[:, 1]]], axis=2)  # (G, m, 2, d)
        rec.send_columns(ent.TARGET_EDGES, indexes=gidx, columns=self.Lines.columns(
            strips=line_strips(gstrips, np.full(G * m, 2), d)).partition(np.full(G, m)))

    def _log_headings(self, idx: Any, positions: FloatArray, states: FloatArray, theta: FloatArray) -> None:
        """Heading arrows from each robot's body (B, n) and the heading series (degrees, wrapped)."""
        rr, rec = self.rr, self.rec
        B, n, d = positions.shape
        body = self.robot.dynamics.body_points(positions, states)
        nose = 0.3 * scale_of(self.model) * np.stack([np.cos(theta), np.sin(theta)], axis=-1)
        rec.send_columns(ent.HEADING, indexes=idx, columns=self.Arrows.columns(
            origins=body.reshape(B * n, d).astype(np.float32),
            vectors=nose.reshape(B * n, d).astype(np.float32)).partition(np.full(B, n)))
        degrees = np.degrees(np.arctan2(np.sin(theta), np.cos(theta)))
        for k, agent_id in enumerate(self.ids):
            rec.send_columns(ent.agent_metric_path(ent.HEADING_DEG, agent_id), indexes=idx,
                             columns=rr.Scalars.columns(scalars=degrees[:, k]))

    def _log_trail(self, ticks: NDArray[np.int64], sim_time: FloatArray, positions: FloatArray,
                   wall_time: FloatArray | None, every: int | None) -> None:
        """Trail segments: each row holds, per agent, the path since the previous row's segment.

        The blueprint shows every segment up to the time cursor, which draws the whole trail.
        """
        B, n, _ = positions.shape
        ends = np.arange((every or B) - 1, B, every or B)
        if ends.size == 0 or ends[-1] != B - 1:
            ends = np.append(ends, B - 1)
        strips: list[FloatArray] = []  # per segment (n, L, d): each agent's path
        lengths: list[int] = []
        start = 0
        for end in ends:
            seg = positions[start:end + 1]  # (L, n, d)
            if self._trail_end is not None:
                seg = np.concatenate([self._trail_end[None], seg], axis=0)
            strips.append(seg.transpose(1, 0, 2))
            lengths.extend([seg.shape[0]] * n)
            self._trail_end = positions[end].copy()
            start = end + 1
        idx = time_columns(ticks[ends], sim_time[ends], None if wall_time is None else wall_time[ends])
        points = np.concatenate([s.reshape(-1, self.d) for s in strips])
        self.rec.send_columns(ent.TRAIL, indexes=idx, columns=self.Lines.columns(
            strips=line_strips(points, np.array(lengths, dtype=np.int64), self.d)).partition(np.full(ends.size, n)))

    def log_event(self, text: str, level: str, tick: int, sim_time: float, wall_time: float | None) -> None:
        """A text log line at ``tick``."""
        set_time(self.rec, tick, sim_time, wall_time)
        self.rec.log(ent.LOG, self.rr.TextLog(text, level=level))
