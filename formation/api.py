"""A small public Python API for notebooks and scripts (the core: no networking).

    import formation

    spec = formation.load_spec("specs/rectangle_2d.toml")
    result = formation.simulate(spec)                 # the reference simulator
    result.summary["converged"], result.trajectory.p  # summary.json's content, (T, n, d) positions

    formation.register_law("my-law", MyLaw)           # a formation.law.Law subclass
    result = formation.simulate(formation.with_law(spec, "my-law"))
    formation.check_law("my-law").ok                  # the conformance checks of `formation check-law`

    out = formation.simulate_batch(spec, seeds=range(20), overrides={"noise": [0.0, 0.01]})
    out.p                                             # (40, T, n, d): every run, stacked
    out.metrics["rms_distance_error"]                 # (40,): one value per run (out.runs says which)

Running distributed is the adapters' business: ``coordinator.launcher.run_distributed``.
A law registered here exists in this process only; a distributed run starts new processes, so
there name it by its dotted path (``"my_pkg.laws:MyLaw"``) or file (``"my_law.py:MyLaw"``).
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from formation.analysis import Analysis
from formation.errors import SpecError
from formation.law import LAWS
from formation.law_check import LawReport, check_law
from formation.plugins import load_spec, parse_spec, register_law, with_dynamics, with_law
from formation.reference import Trajectory
from formation.spec import FormationSpec
from formation.summary import Summary

__all__ = ["BatchSimulation", "Simulation", "check_law", "list_dynamics", "list_laws", "load_spec", "parse_spec",
           "register_law", "simulate", "simulate_batch"]


@dataclass(frozen=True)
class Simulation:
    """A reference run: its ``analysis`` (target, predicted rates), ``trajectory`` and ``summary``
    (the content of ``summary.json``)."""

    spec: FormationSpec
    analysis: Analysis
    trajectory: Trajectory
    summary: Summary


def _loaded(spec: FormationSpec | str | Path, analysis: Analysis | None = None) -> tuple[FormationSpec, Analysis]:
    """``spec`` (loaded if a path) and its analysis (``analysis`` if given); a bad spec file's
    :class:`~formation.errors.SpecError` names the file."""
    from formation.analysis import analyse

    if not isinstance(spec, FormationSpec):
        path = str(spec)
        spec = load_spec(path)
        try:
            return spec, analyse(spec)
        except SpecError as err:
            raise err.with_source(path) from None
    return spec, analysis if analysis is not None else analyse(spec)


def simulate(spec: FormationSpec | str | Path, *, ticks: int | None = None, stride: int = 1,
             progress: Callable[[int, NDArray[np.float64]], None] | None = None,
             progress_every: int = 100, analysis: Analysis | None = None) -> Simulation:
    """Analyse ``spec`` (a spec or a spec file) and run the reference simulator on it
    (``ticks`` default the spec's; every ``stride``-th state is kept; ``progress(k, p)`` is called
    every ``progress_every`` ticks). ``analysis`` is ``spec``'s analysis if already made.

    Raises :class:`~formation.errors.SpecError` for a bad or ill-posed spec.
    """
    from formation.metrics import summarise
    from formation.reference import simulate as reference

    spec, analysis = _loaded(spec, analysis)
    model = analysis.model
    traj = reference(model, ticks=ticks, stride=stride, progress=progress, progress_every=progress_every)
    summary = summarise(
        model, analysis.target, traj.t, traj.p, backend="reference",
        predicted_rate=analysis.rates.continuous, predicted_rate_discrete=analysis.rates.discrete,
        reflected=analysis.reflected, wall_time_s=traj.wall_time_s, ticks=traj.ticks,
    )
    summary["lost_readings"] = {str(int(i)): int(c) for i, c in zip(model.ids, traj.lost, strict=True)}
    return Simulation(spec, analysis, traj, summary)


#: The axes :func:`simulate_batch` takes in ``overrides`` (what each value is).
BATCH_AXES = {"noise": "position_sigma, m", "delay": "ticks", "loss": "probability", "gain": "factor on both gains",
              "law": "a control law's name", "dynamics": "a robot model's name"}


@dataclass(frozen=True)
class BatchSimulation:
    """Many reference runs of one spec at once (:func:`simulate_batch`).

    ``runs`` (B,) each run's axis values and ``seed`` (a dict); ``specs`` (B,) the spec each ran;
    ``t`` (T,) s; ``p`` (B, T, n, d) world positions; ``s`` (B, T, n, S) the state beyond
    position (None when S = 0); ``lost`` (B, n) readings lost per agent; ``metrics``: name ->
    (B,) array, per run: ``converged`` (bool, summary.json's criterion), ``max_distance_error``
    (m, final), ``final_target_error`` (m), ``rms_distance_error`` (m, RMS of ``|z| - d`` over
    edges and the last 20 % of the samples), ``time_to_1pct`` (s, first time the target error is
    at most 1 % of the initial one; NaN if never) and ``measured_rate`` (1/s, of converged runs;
    NaN otherwise).
    """

    runs: tuple[dict[str, Any], ...]
    specs: tuple[FormationSpec, ...]
    analysis: Analysis
    t: NDArray[np.float64]
    p: NDArray[np.float64]
    s: NDArray[np.float64] | None
    lost: NDArray[np.int64]
    metrics: dict[str, NDArray[Any]]


def _apply(spec: FormationSpec, seed: int, duration: float | None, values: Mapping[str, Any]) -> FormationSpec:
    from formation.spec import DelaySpec, LossSpec, NoiseSpec

    if "law" in values and values["law"] != spec.control.law:
        spec = with_law(spec, str(values["law"]))
    if "dynamics" in values and values["dynamics"] != spec.dynamics.model:
        spec = with_dynamics(spec, str(values["dynamics"]))
    sections: dict[str, Any] = {"run": replace(spec.run, seed=seed, duration=spec.run.duration if duration is None
                                               else duration)}
    if "noise" in values:
        sections["noise"] = NoiseSpec(float(values["noise"]))
    if "delay" in values:
        sections["delay"] = DelaySpec(int(values["delay"]))
    if "loss" in values:
        sections["loss"] = LossSpec(float(values["loss"]))
    if "gain" in values:
        c = spec.control
        sections["control"] = replace(c, shape_gain=float(values["gain"]) * c.shape_gain,
                                      orientation_gain=float(values["gain"]) * c.orientation_gain)
    return spec.with_overrides(**sections)


def simulate_batch(spec: FormationSpec | str | Path, *, seeds: Iterable[int] = (0,),
                   overrides: Mapping[str, Sequence[Any]] | None = None, duration: float | None = None,
                   stride: int = 1) -> BatchSimulation:
    """Run ``spec`` for every seed at every point of the grid ``overrides`` (axis name -> values,
    the cartesian product; axes: :data:`BATCH_AXES`) with the batched reference
    (:func:`formation.batch.simulate_models`: the numbers of :func:`simulate` on each run).

    Runs that cannot share one batch (another law or robot model, another gain) are simulated
    batch by batch and stacked in the result. ``duration`` (s) overrides the spec's; every
    ``stride``-th state is kept. Raises :class:`~formation.errors.SpecError` for a bad spec or a
    bad value, ValueError for an unknown axis.
    """
    from formation.batch import NotBatchableError, batch_key, simulate_models
    from formation.metrics import distance_errors, measured_rate, summarise, target_errors
    from formation.model import compile_model
    from formation.reference import simulate as reference

    spec, analysis = _loaded(spec)
    axes = dict(overrides or {})
    unknown = sorted(set(axes) - set(BATCH_AXES))
    if unknown:
        raise ValueError(f"overrides: unknown axis {unknown[0]!r}; expected one of {', '.join(BATCH_AXES)}")
    names = list(axes)
    runs: list[dict[str, Any]] = []
    specs: list[FormationSpec] = []
    for values in itertools.product(*(axes[k] for k in names)):
        point = dict(zip(names, values, strict=True))
        for seed in seeds:
            runs.append({**point, "seed": int(seed)})
            specs.append(_apply(spec, int(seed), duration, point))
    if not specs:
        raise ValueError("no runs: seeds and every overrides axis need at least one value")
    models = [compile_model(s) for s in specs]
    ticks = {s.run.ticks for s in specs}
    if len(ticks) > 1:
        raise ValueError(f"the runs have different tick counts {sorted(ticks)}: they cannot be stacked")
    groups: dict[tuple[Any, ...], list[int]] = {}
    for b, s in enumerate(specs):
        groups.setdefault(batch_key(s), []).append(b)
    p_parts: dict[int, NDArray[np.float64]] = {}
    s_parts: dict[int, NDArray[np.float64] | None] = {}
    lost = np.zeros((len(specs), models[0].n), dtype=np.int64)
    t: NDArray[np.float64] = np.zeros(0)
    with np.errstate(all="ignore"):
        for rows in groups.values():
            group = [models[b] for b in rows]
            try:
                traj = simulate_models(group, stride=stride)
                t = traj.t
                for j, b in enumerate(rows):
                    p_parts[b] = traj.p[j]
                    s_parts[b] = None if traj.s is None else traj.s[j]
                    lost[b] = traj.lost[j]
            except NotBatchableError:
                for b in rows:
                    one = reference(models[b], stride=stride)
                    t, p_parts[b], s_parts[b], lost[b] = one.t, one.p, one.s, one.lost
    p = np.stack([p_parts[b] for b in range(len(specs))])
    widths = {0 if s_parts[b] is None else s_parts[b].shape[-1] for b in range(len(specs))}  # type: ignore[union-attr]
    s_all = None
    if widths != {0} and len(widths) == 1:
        s_all = np.stack([s_parts[b] for b in range(len(specs))])  # type: ignore[misc]
    target = analysis.target
    metrics: dict[str, list[Any]] = {k: [] for k in ("converged", "max_distance_error", "final_target_error",
                                                     "rms_distance_error", "time_to_1pct", "measured_rate")}
    tail = np.flatnonzero(t >= t[-1] - 0.2 * (t[-1] - t[0]))
    nan = float("nan")
    with np.errstate(all="ignore"):
        for b, model in enumerate(models):
            pb = np.ascontiguousarray(p[b])
            summary = summarise(model, target, t[[0, -1]], pb[[0, -1]], backend="reference", predicted_rate=0.0,
                                predicted_rate_discrete=0.0, reflected=None, wall_time_s=0.0, ticks=0)  # (converged)
            errors = target_errors(model, target, pb)
            de = distance_errors(model, pb[tail])
            reached = np.flatnonzero(errors <= 0.01 * errors[0]) if errors[0] > 0 else np.array([0])
            metrics["converged"].append(bool(summary["converged"]))
            metrics["max_distance_error"].append(summary["max_distance_error"])
            metrics["final_target_error"].append(float(errors[-1]))
            metrics["rms_distance_error"].append(float(np.sqrt(np.mean(de * de))))
            metrics["time_to_1pct"].append(float(t[reached[0]]) if reached.size else nan)
            rate = measured_rate(t, errors) if summary["converged"] else None
            metrics["measured_rate"].append(nan if rate is None else rate)
    out_metrics = {k: np.array(v, dtype=bool if k == "converged" else np.float64) for k, v in metrics.items()}
    return BatchSimulation(tuple(runs), tuple(specs), analysis, t, p, s_all, lost, out_metrics)


def list_laws() -> list[str]:
    """The ids of the registered laws (built in, registered, installed entry points)."""
    return LAWS.ids()


def list_dynamics() -> list[str]:
    """The ids of the registered robot models (built in, registered, installed entry points)."""
    from formation.dynamics import DYNAMICS

    return DYNAMICS.ids()


_ = (check_law, register_law, LawReport, parse_spec)
