"""A small public Python API for notebooks and scripts (the core: no networking).

    import formation

    spec = formation.load_spec("specs/rectangle_2d.toml")
    result = formation.simulate(spec)                 # the reference simulator
    result.summary["converged"], result.trajectory.p  # summary.json's content, (T, n, d) positions

    formation.register_law("my-law", MyLaw)           # a formation.law.Law subclass
    result = formation.simulate(formation.with_law(spec, "my-law"))
    formation.check_law("my-law").ok                  # the conformance checks of `formation check-law`

Running distributed is the adapters' business: ``coordinator.launcher.run_distributed``.
A law registered here exists in this process only; a distributed run starts new processes, so
there name it by its dotted path (``"my_pkg.laws:MyLaw"``) or file (``"my_law.py:MyLaw"``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from formation.analysis import Analysis
from formation.errors import SpecError
from formation.law import LAWS
from formation.law_check import LawReport, check_law
from formation.plugins import load_spec, parse_spec, register_law
from formation.reference import Trajectory
from formation.spec import FormationSpec
from formation.summary import Summary

__all__ = ["Simulation", "check_law", "list_dynamics", "list_laws", "load_spec", "parse_spec", "register_law",
           "simulate"]


@dataclass(frozen=True)
class Simulation:
    """A reference run: its ``analysis`` (target, predicted rates), ``trajectory`` and ``summary``
    (the content of ``summary.json``)."""

    spec: FormationSpec
    analysis: Analysis
    trajectory: Trajectory
    summary: Summary


def simulate(spec: FormationSpec | str | Path, *, ticks: int | None = None, stride: int = 1,
             progress: Callable[[int, NDArray[np.float64]], None] | None = None,
             progress_every: int = 100, analysis: Analysis | None = None) -> Simulation:
    """Analyse ``spec`` (a spec or a spec file) and run the reference simulator on it
    (``ticks`` default the spec's; every ``stride``-th state is kept; ``progress(k, p)`` is called
    every ``progress_every`` ticks). ``analysis`` is ``spec``'s analysis if already made.

    Raises :class:`~formation.errors.SpecError` for a bad or ill-posed spec.
    """
    from formation.analysis import analyse
    from formation.metrics import summarise
    from formation.reference import simulate as reference

    if not isinstance(spec, FormationSpec):
        path = str(spec)
        spec = load_spec(path)
        try:
            analysis = analyse(spec)
        except SpecError as err:
            raise err.with_source(path) from None
    elif analysis is None:
        analysis = analyse(spec)
    model = analysis.model
    traj = reference(model, ticks=ticks, stride=stride, progress=progress, progress_every=progress_every)
    summary = summarise(
        model, analysis.target, traj.t, traj.p, backend="reference",
        predicted_rate=analysis.rates.continuous, predicted_rate_discrete=analysis.rates.discrete,
        reflected=analysis.reflected, wall_time_s=traj.wall_time_s, ticks=traj.ticks,
    )
    summary["lost_readings"] = {str(int(i)): int(c) for i, c in zip(model.ids, traj.lost, strict=True)}
    return Simulation(spec, analysis, traj, summary)


def list_laws() -> list[str]:
    """The ids of the registered laws (built in, registered, installed entry points)."""
    return LAWS.ids()


def list_dynamics() -> list[str]:
    """The ids of the registered robot models (built in, registered, installed entry points)."""
    from formation.dynamics import DYNAMICS

    return DYNAMICS.ids()


_ = (check_law, register_law, LawReport, parse_spec)
