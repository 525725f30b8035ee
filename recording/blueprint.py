"""The default layout (Rerun blueprint) of a formation recording.

Left: a tab container with the world view (truth) and one tab per agent (the first
:data:`MAX_AGENT_TABS` agents) showing the scene *in that agent's own frame* together with what
the agent measured. Right: time series of the errors (distance, orientation, ``log10`` of the
errors, potential and ``|p - p*|``), the per-agent link statistics (and, under a robot model
with them, headings and speeds), and the text log.

2-D scenes: Rerun's 2-D views draw ``y`` downwards (image convention), so ``/world`` carries a
static y-flip and the world view's origin is ``/``; each agent frame has a flipped child
(:func:`upright_path`) that its tab uses as origin. The views are then the usual ``y``-up plots.
"""

from __future__ import annotations

from typing import Any

from formation.plugins import robot_of
from formation.spec import FormationSpec
from recording import entities as ent

#: Agents that get their own perspective tab in the default layout.
MAX_AGENT_TABS = 6

#: Panel names (the browser test and the README refer to them).
WORLD_VIEW = "World (truth)"
DISTANCE_VIEW = "Distance errors e_k (m)"
LOG10_VIEW = "log10 errors"
POTENTIAL_VIEW = "Potential V, |p - p*|"
ORIENTATION_VIEW = "Orientation error (deg)"
LATENCY_VIEW = "Latency (ms)"
READINGS_VIEW = "Stale / lost readings"
HEADING_VIEW = "Heading (deg)"
SPEED_VIEW = "Speed (m/s)"
LOG_VIEW = "Log"


def agent_view_name(agent_id: int) -> str:
    """Title of agent ``agent_id``'s perspective tab."""
    return f"Agent {agent_id} view"


def upright_path(agent_id: int) -> str:
    """2-D only: the y-flipped child of agent ``agent_id``'s frame, origin of its perspective tab."""
    return f"{ent.agent_path(agent_id)}/upright"


def _own_entities(agent_id: int) -> list[str]:
    return [f"{ent.view_path(agent_id)}/**", f"{ent.command_path(agent_id)}/**"]


def default_blueprint(spec: FormationSpec, focus_agent: int | None = None) -> Any:
    """The :class:`rerun.blueprint.Blueprint` of a recording of ``spec`` (2-D or 3-D).

    ``focus_agent`` opens with that agent's perspective tab instead of the world view.
    """
    robot = robot_of(spec)
    return layout(list(spec.ids), spec.dimension, bool(spec.orientation), focus_agent, heading=robot.heading,
                  speed=robot.state_length(spec.dimension) > 0)


def layout(ids: list[int], d: int, oriented: bool, focus_agent: int | None = None, *, heading: bool = False,
           speed: bool = False) -> Any:
    """The blueprint for agents ``ids`` in ``d`` dimensions (``oriented``: orientation edges exist;
    ``heading``, ``speed``: the robot model has headings, and a state beyond position, to plot).

    Raises :class:`ValueError` if ``focus_agent`` is not one of the first :data:`MAX_AGENT_TABS` ids.
    """
    import rerun.blueprint as rrb

    tabbed = ids[:MAX_AGENT_TABS]
    if focus_agent is not None and focus_agent not in tabbed:
        raise ValueError(f"agent {focus_agent} has no perspective tab (tabs for agents {tabbed})")
    Spatial = rrb.Spatial2DView if d == 2 else rrb.Spatial3DView
    everything_past = rrb.TimeRangeBoundary.infinite()
    cursor = rrb.TimeRangeBoundary.cursor_relative()
    trail = rrb.VisibleTimeRanges([
        rrb.VisibleTimeRange(timeline, start=everything_past, end=cursor)
        for timeline in (ent.TICK, ent.SIM_TIME, ent.WALL_TIME)
    ])
    hide_beliefs = [f"- {path}" for i in ids for path in _own_entities(i)]
    world = Spatial(
        origin="/" if d == 2 else ent.WORLD,
        contents=[f"{ent.WORLD}/**", *hide_beliefs],
        name=WORLD_VIEW,
        overrides={ent.TRAIL: trail},
    )
    agent_tabs = []
    for agent_id in tabbed:
        others = [f"- {path}" for j in ids if j != agent_id for path in _own_entities(j)]
        agent_tabs.append(Spatial(
            origin=upright_path(agent_id) if d == 2 else ent.agent_path(agent_id),
            contents=[f"{ent.WORLD}/**", *others],
            name=agent_view_name(agent_id),
            overrides={ent.TRAIL: trail},
        ))
    active = 0 if focus_agent is None else 1 + tabbed.index(focus_agent)
    space = rrb.Tabs(world, *agent_tabs, active_tab=active, name="Space")
    errors = rrb.Tabs(
        rrb.TimeSeriesView(origin=ent.LOG10, name=LOG10_VIEW),
        rrb.TimeSeriesView(origin=ent.DISTANCE_ERROR, name=DISTANCE_VIEW),
        rrb.TimeSeriesView(origin=ent.METRICS, contents=[ent.POTENTIAL, ent.TARGET_ERROR], name=POTENTIAL_VIEW),
        active_tab=0,
    )
    second = [
        rrb.TimeSeriesView(origin=ent.LATENCY, name=LATENCY_VIEW),
        rrb.TimeSeriesView(origin=ent.METRICS, contents=[f"{ent.STALE}/**", f"{ent.LOST}/**"], name=READINGS_VIEW),
    ]
    if oriented:
        second.insert(0, rrb.TimeSeriesView(origin=ent.ORIENTATION_ERROR, name=ORIENTATION_VIEW))
    if heading:
        second.append(rrb.TimeSeriesView(origin=ent.HEADING_DEG, name=HEADING_VIEW))
    if speed:
        second.append(rrb.TimeSeriesView(origin=ent.SPEED, name=SPEED_VIEW))
    right = rrb.Vertical(errors, rrb.Tabs(*second, active_tab=0),
                         rrb.TextLogView(origin=ent.LOG, name=LOG_VIEW), row_shares=[2, 2, 1])
    return rrb.Blueprint(
        rrb.Horizontal(space, right, column_shares=[3, 2]),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline=ent.SIM_TIME),
        auto_layout=False, auto_views=False,
    )
