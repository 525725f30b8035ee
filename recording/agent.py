"""Each agent's own view in Rerun: :class:`AgentViewLog` (the recorder and the reference recorder use it).

What agent ``i`` believes at tick ``k``: the measured relative positions ``z_ij`` of its
neighbours in its own frame (noise, delay and held readings included, exactly what its control
law used) and its velocity command ``u_i`` (own frame). They are logged under the agent's frame
entity (:func:`recording.entities.view_path`), whose transform the coordinator logs, so the
viewer draws the beliefs at the right place in the world, and a view with that entity as origin
shows them as the agent sees them. Readings that were not delivered this tick (held from an
earlier one) are grey.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from formation.model import FormationModel
from recording import entities as ent
from recording.stream import Stream, line_strips, time_columns
from recording.world import scale_of

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


class AgentViewLog:
    """Logs one agent's measurements and commands into a recording stream."""

    def __init__(self, rec: Stream, model: FormationModel, agent_id: int) -> None:
        import rerun as rr

        self.rr = rr
        self.rec = rec
        self.agent_id = agent_id
        self.d = model.d
        self.neighbours = model.neighbour_ids(agent_id)
        self.k = len(self.neighbours)
        row = {int(a): r for r, a in enumerate(model.ids)}
        colours = np.array([ent.agent_colour(row[j]) for j in self.neighbours], dtype=np.uint8)
        colours[:, 3] = 210
        self.fresh_colours = ent.pack_rgba(colours)  # (k,) packed RGBA per neighbour
        self.held_colour = ent.pack_rgba(np.array(ent.HELD_COLOUR, dtype=np.uint8))
        self.Points: Any = rr.Points2D if self.d == 2 else rr.Points3D
        self.Lines: Any = rr.LineStrips2D if self.d == 2 else rr.LineStrips3D
        self.Arrows: Any = rr.Arrows2D if self.d == 2 else rr.Arrows3D
        self.scale = scale_of(model)
        self.own_colour = ent.agent_colour(row[agent_id])

    def log_static(self) -> None:
        """Labels (neighbour ids) and sizes."""
        s = self.scale
        labels = [f"{j} as seen by {self.agent_id}" for j in self.neighbours]
        self.rec.log(ent.view_path(self.agent_id), self.Points.from_fields(
            labels=labels, show_labels=False, radii=0.035 * s), static=True)
        self.rec.log(f"{ent.view_path(self.agent_id)}/rays", self.Lines.from_fields(radii=0.006 * s), static=True)
        self.rec.log(ent.command_path(self.agent_id), self.Arrows.from_fields(
            colors=[self.own_colour], radii=0.01 * s, labels=[f"u_{self.agent_id} (own frame)"],
            show_labels=False), static=True)

    def log_batch(self, ticks: NDArray[np.int64], sim_time: FloatArray, z: FloatArray, delivered: BoolArray,
                  commands: FloatArray) -> None:
        """``B`` ticks: ``z`` (B, k, d) m and ``delivered`` (B, k) in neighbour-id order, ``commands`` (B, d) m/s."""
        rec = self.rec
        B = ticks.shape[0]
        if B == 0:
            return
        k, d = self.k, self.d
        idx = time_columns(ticks, sim_time)
        flat = z.reshape(B * k, d).astype(np.float32)
        colours = np.where(delivered.reshape(B * k), np.tile(self.fresh_colours, B), self.held_colour)
        per_row = np.full(B, k)
        rec.send_columns(ent.view_path(self.agent_id), indexes=idx,
                         columns=self.Points.columns(positions=flat, colors=colours).partition(per_row))
        strips = np.stack([np.zeros_like(flat), flat], axis=1)  # (B k, 2, d) from the agent to each belief
        rec.send_columns(f"{ent.view_path(self.agent_id)}/rays", indexes=idx, columns=self.Lines.columns(
            strips=line_strips(strips, np.full(B * k, 2), d), colors=colours).partition(per_row))
        rec.send_columns(ent.command_path(self.agent_id), indexes=idx,
                         columns=self.Arrows.columns(vectors=commands.astype(np.float32)))
