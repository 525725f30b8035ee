"""``DIR/report.md`` and its figures: every row of ``DIR/results.csv`` against the theory.

Sections (each only when the rows allow it; other axes are held at their *baseline*, the swept
value nearest the spec's own, no compass error, the smallest noise):

1. **Noise**: RMS distance error against the noise std-dev, one curve per delay (mean over seeds,
   band = min..max over seeds; with 20 or more seeds per point the median, the 5-95 % band and the
   theory's predicted 5-95 % band), the slope fitted through the origin at small noise
   (``sigma <= 0.02 x`` the shortest edge) and the linear-response slope of the theory.
2. **Delay and stability**: the convergence/divergence map over delay x gain (or delay x dt) with
   the predicted boundary (``rho = 1`` of the delayed loop), the measured boundary per delay
   (bracketed by the grid), the critical delay per gain, and the convergence rate against delay.
3. **Compass error**: orientation error (the formation's rotation) and drift speed against the
   compass error, per pattern, with the relative equilibrium of the theory (Newton) and its first
   order.
4. **Loss**, **backends** (Zenoh vs reference on common runs) and **runs and timing**.
5. **Laws compared** (a sweep with ``--law`` of several laws): each law's final distance error
   and drift speed against the compass error, and its final distance error against the delay,
   under the same frames, noise and loss (tables and a figure). Sections 1-3 compare the rows of
   the spec's own law with the theory, which is the paper's law's.
6. **Robot models compared** (a sweep with ``--dynamics`` of several models): per delay, each
   model's convergence and its measured rate against its predicted one. Sections 1-5 use the
   rows of the spec's own model; the closed forms of section 2 (critical delay and gain, where
   only ``dt x gain`` enters) are the single integrator's, which the unicycle's projected points
   share to first order; under the double integrator section 2 shows its per-run predictions only.

Tolerances used for "agrees" are stated next to each table.
"""

from __future__ import annotations

import math
import statistics
from collections import defaultdict
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from experiments.grid import NO_PATTERN, PATTERNS, Point, apply_point, misalign
from experiments.measure import TAIL, headline_orientation
from experiments.results import KEY_COLUMNS, parse_bool, parse_float, read_results, read_timings
from formation.analysis import Analysis
from formation.metrics import orientation_errors_deg
from formation.model import compile_model
from formation.outputs import atomic_output, atomic_write_bytes
from formation.plugins import robot_of
from formation.spec import FormationSpec
from formation.stability import (
    critical_delay,
    critical_scale,
    decay_rate,
    flip_scales,
    linear_misalignment,
    misaligned_equilibrium,
    model_loop,
    spectral_radius,
)

FloatArray = NDArray[np.float64]

REPORT = "report.md"
#: Noise levels up to this fraction of the shortest edge enter the fitted slope.
SMALL_NOISE = 0.02
#: Agreement tolerances (see the report text).
RATE_TOL = 0.05  # relative
ORIENT_TOL_DEG = 1e-3  # plus ORIENT_TOL_REL of the prediction
ORIENT_TOL_REL = 0.01
DRIFT_TOL = 1e-4  # m/s, plus DRIFT_TOL_REL of the prediction
DRIFT_TOL_REL = 0.01
#: The spec's own critical delay is searched up to at least this many ticks.
CRITICAL_DELAY_SEARCH = 20
#: Relative precision of the predicted boundaries.
BOUNDARY_TOL = 1e-5


@dataclass(frozen=True)
class Row:
    """A typed row of ``results.csv``."""

    backend: str
    noise: float
    delay: int
    loss: float
    misalign_deg: float
    misalign_pattern: str
    gain: float
    dt: float
    law: str
    dynamics: str
    duration: float
    seed: int
    converged: bool
    stable: bool | None
    diverged: bool
    rms: float
    max_error: float
    orientation: float | None
    drift: float | None
    time_1pct: float | None
    rate: float | None
    p_rate: float
    p_rho: float
    p_stable: bool | None
    p_rms: float
    p_orientation: float | None
    p_drift: float | None
    wall_time_s: float | None = None
    worker: str | None = None  # who ran it (timings.csv); None if not recorded

    @property
    def key(self) -> tuple[Any, ...]:
        """The run's key without the backend (equal for the same run on two backends)."""
        return tuple(getattr(self, c) for c in KEY_COLUMNS if c != "backend")


def _req_float(cell: str) -> float:
    value = parse_float(cell)
    return math.nan if value is None else value


def parse_row(cells: dict[str, str], wall: float | None = None, worker: str | None = None) -> Row:
    """A :class:`Row` from the cells of ``results.csv``."""
    return Row(
        backend=cells["backend"], noise=float(cells["noise"]), delay=int(cells["delay"]), loss=float(cells["loss"]),
        misalign_deg=float(cells["misalign_deg"]), misalign_pattern=cells["misalign_pattern"],
        gain=float(cells["gain"]), dt=float(cells["dt"]), law=cells["law"], dynamics=cells["dynamics"],
        duration=float(cells["duration"]),
        seed=int(cells["seed"]),
        converged=bool(parse_bool(cells["converged"])), stable=parse_bool(cells["stable"]),
        diverged=bool(parse_bool(cells["diverged"])), rms=_req_float(cells["rms_distance_error"]),
        max_error=_req_float(cells["max_distance_error"]), orientation=parse_float(cells["orientation_error_deg"]),
        drift=parse_float(cells["drift_speed"]), time_1pct=parse_float(cells["time_to_1pct"]),
        rate=parse_float(cells["measured_rate"]), p_rate=_req_float(cells["predicted_rate"]),
        p_rho=_req_float(cells["predicted_rho"]), p_stable=parse_bool(cells["predicted_stable"]),
        p_rms=_req_float(cells["predicted_rms_distance_error"]),
        p_orientation=parse_float(cells["predicted_orientation_error_deg"]),
        p_drift=parse_float(cells["predicted_drift_speed"]), wall_time_s=wall, worker=worker,
    )


def load_rows(directory: Path) -> list[Row]:
    """Every row of the sweep in ``directory`` with its wall time and worker (if recorded)."""
    timings = {tuple(t[c] for c in KEY_COLUMNS): t for t in read_timings(directory)}
    rows = []
    for cells in read_results(directory):
        timing = timings.get(tuple(cells[c] for c in KEY_COLUMNS))
        if timing is None:
            rows.append(parse_row(cells))
        else:
            rows.append(parse_row(cells, float(timing["wall_time_s"]), timing["worker"] or None))
    return rows


# --------------------------------------------------------------------------- helpers


def nearest(values: Iterable[float], wanted: float) -> float:
    """The value closest to ``wanted`` (ties: the smaller)."""
    return min(values, key=lambda v: (abs(v - wanted), v))


def select(rows: Iterable[Row], **fixed: Any) -> list[Row]:
    """The rows whose attributes equal ``fixed``."""
    return [r for r in rows if all(getattr(r, k) == v for k, v in fixed.items())]


def by(rows: Iterable[Row], attr: str) -> dict[Any, list[Row]]:
    """Rows grouped by one attribute, keys sorted."""
    out: dict[Any, list[Row]] = defaultdict(list)
    for r in rows:
        out[getattr(r, attr)].append(r)
    return dict(sorted(out.items()))


def fmt(x: float | None, digits: int = 4) -> str:
    """A number for a table (``-`` when missing)."""
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    if isinstance(x, float) and math.isinf(x):
        return "inf"
    return f"{x:.{digits}g}"


def table(header: Sequence[str], rows: Iterable[Sequence[str]]) -> list[str]:
    """A Markdown table."""
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return out + [""]


def mean_of(values: Iterable[float | None]) -> float | None:
    xs = [v for v in values if v is not None and math.isfinite(v)]
    return statistics.fmean(xs) if xs else None


def majority(values: Iterable[bool | None]) -> bool | None:
    xs = [v for v in values if v is not None]
    if not xs:
        return None
    return sum(xs) * 2 > len(xs)


def dominant_duration(rows: Sequence[Row]) -> list[Row]:
    """The rows of the most common run duration (ties: the longest), so sections never mix durations."""
    if not rows:
        return []
    counts: dict[float, int] = defaultdict(int)
    for r in rows:
        counts[r.duration] += 1
    duration = max(counts, key=lambda d: (counts[d], d))
    return [r for r in rows if r.duration == duration]


@dataclass(frozen=True)
class Baseline:
    """The value every axis is held at when it is not the one plotted."""

    noise: float
    delay: int
    loss: float
    gain: float
    dt: float

    @staticmethod
    def of(rows: Sequence[Row], spec: FormationSpec) -> Baseline:
        return Baseline(
            noise=min(r.noise for r in rows),
            delay=int(nearest([r.delay for r in rows], spec.delay.steps)),
            loss=nearest([r.loss for r in rows], spec.loss.probability),
            gain=nearest([r.gain for r in rows], 1.0),
            dt=nearest([r.dt for r in rows], spec.run.dt),
        )


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, path: Path) -> None:
    fig.tight_layout()
    try:
        with atomic_output(path, suffix=".png") as tmp:
            fig.savefig(tmp, dpi=110, format="png")
    finally:
        _pyplot().close(fig)


# --------------------------------------------------------------------------- sections


#: With at least this many seeds at every point the noise figure draws 5-95 % percentile bands
#: around the median (and the theory's predicted band); below, min..max around the mean.
PERCENTILE_MIN_SEEDS = 20


def _noise_band(spec: FormationSpec, analysis: Analysis, r: Row) -> tuple[float, float] | None:
    """The theory's 5-95 % band of the measured RMS at ``r``'s point (:func:`experiments.predict.noise_band`)."""
    from experiments.predict import noise_band

    point = Point(r.noise, r.delay, r.loss, 0.0, NO_PATTERN, r.gain, r.dt, r.law, r.dynamics)
    run = apply_point(spec, point, r.seed, r.duration)
    samples = int(TAIL * run.run.ticks) + 1  # the steady-state window of experiments.measure
    try:
        return noise_band(run, analysis.target, samples)
    except (ArithmeticError, ValueError, np.linalg.LinAlgError):
        return None


def noise_section(rows: list[Row], spec: FormationSpec, b: Baseline, out: Path,
                  analysis: Analysis | None = None) -> list[str]:
    lines = ["## 1. Noise", ""]
    sl = dominant_duration([r for r in rows if r.loss == b.loss and r.misalign_deg == 0.0 and r.gain == b.gain
                            and r.dt == b.dt])
    noises = sorted({r.noise for r in sl})
    if len(noises) < 2 or not any(n > 0 for n in noises):
        return [*lines, "Not swept (give `--noise` with at least two levels, one > 0).", ""]
    d_min = min(e.distance for e in spec.edges)
    small = SMALL_NOISE * d_min
    fit_levels = [s for s in noises if 0 < s <= small] or [min(s for s in noises if s > 0)]
    counts = [len(g) for rs in by(sl, "delay").values() for g in by(rs, "noise").values()]
    percentiles = min(counts) >= PERCENTILE_MIN_SEEDS
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.5))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    results = []
    spread_rows: list[tuple[str, ...]] = []
    for k, (delay, rs) in enumerate(by(sl, "delay").items()):
        groups = by(rs, "noise")
        xs = np.array(list(groups))
        ys = [[r.rms for r in g if math.isfinite(r.rms)] for g in groups.values()]
        if percentiles:
            centre = np.array([float(np.median(y)) if y else math.nan for y in ys])
            lo = np.array([float(np.percentile(y, 5)) if y else math.nan for y in ys])
            hi = np.array([float(np.percentile(y, 95)) if y else math.nan for y in ys])
        else:
            centre = np.array([statistics.fmean(y) if y else math.nan for y in ys])
            lo = np.array([min(y) if y else math.nan for y in ys])
            hi = np.array([max(y) if y else math.nan for y in ys])
        mean = np.array([statistics.fmean(y) if y else math.nan for y in ys])
        colour = colours[k % len(colours)]
        ax.plot(xs, centre, "o-", color=colour, label=f"delay {delay} ticks ({delay * b.dt:g} s)")
        ax.fill_between(xs, lo, hi, color=colour, alpha=0.2)
        fit = np.array([s in fit_levels for s in xs]) & np.isfinite(mean)
        slope = float(np.sum(xs[fit] * mean[fit]) / np.sum(xs[fit] ** 2)) if fit.any() else math.nan
        predicted = [r.p_rms / r.noise for r in rs if r.noise > 0 and math.isfinite(r.p_rms)]
        p_slope = predicted[0] if predicted else math.nan
        if math.isfinite(p_slope):
            grid = np.linspace(0.0, float(xs.max()), 50)
            ax.plot(grid, p_slope * grid, "--", color=colour, lw=1)
        if percentiles and analysis is not None:
            bands = [(_noise_band(spec, analysis, g[0]) if s > 0 else None) for s, g in groups.items()]
            band_x = [s for s, bd in zip(xs, bands, strict=True) if bd is not None]
            if band_x:
                ax.plot(band_x, [bd[0] for bd in bands if bd is not None], ":", color=colour, lw=1)
                ax.plot(band_x, [bd[1] for bd in bands if bd is not None], ":", color=colour, lw=1)
            for (s, g), y, bd in zip(groups.items(), ys, bands, strict=True):
                if s > 0 and y:
                    spread_rows.append((str(delay), f"{s:g}", str(len(g)), fmt(float(np.median(y))),
                                        f"{fmt(float(np.percentile(y, 5)))} .. {fmt(float(np.percentile(y, 95)))}",
                                        fmt(g[0].p_rms), "-" if bd is None else f"{fmt(bd[0])} .. {fmt(bd[1])}"))
        ratios = " ".join(f"{y / s:.3g}" for s, y in zip(xs, mean, strict=True) if s > 0 and math.isfinite(y))
        per_point = sorted({len(g) for g in groups.values()})
        results.append((delay, slope, p_slope, ratios, "/".join(str(c) for c in per_point)))
    band = ("band: 5-95 % of the seeds around the median; dotted: the theory's 5-95 %" if percentiles
            else "band: min..max over seeds")
    ax.set_xlabel("noise std-dev sigma (m)")
    ax.set_ylabel("steady-state RMS distance error (m)")
    ax.set_title(f"{spec.name}: distance error vs noise\n({band}; dashed: linear theory)", fontsize=10)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    _save(fig, out / "noise.png")
    lines += [
        "![RMS distance error against noise](noise.png)", "",
        f"Steady state = last 20 % of each run. Loss {b.loss:g}, gain factor {b.gain:g}, dt {b.dt:g} s, no compass "
        f"error. The slope is fitted through the origin to the seed means at sigma <= {small:.3g} m "
        f"({SMALL_NOISE:g} x the shortest edge: levels {', '.join(f'{s:g}' for s in fit_levels)}). The theory "
        "is the stationary response of the linearised delayed loop to white measurement noise "
        "(`formation.stability.noise_gain`); it ignores loss and the O(sigma^2) bias of the squared-distance error.",
        "",
        (f"Every point holds at least {PERCENTILE_MIN_SEEDS} runs, so the band is the 5-95 % range of the seeds "
         "around their median, and the theory gives its own 5-95 % range of a run's measured RMS: the stationary "
         "distance errors are Gaussian with lag covariances from the same loop, so the mean square over the "
         "window has a known variance (`formation.stability.noise_spread`, Gaussian approximation)."
         if percentiles else
         f"The band is min..max over the seeds (with {PERCENTILE_MIN_SEEDS} or more seeds per point it becomes "
         "the 5-95 % range around the median, beside the theory's predicted range)."),
        "",
    ]
    lines += table(
        ["delay (ticks)", "runs per point", "fitted slope (m/m)", "predicted slope", "fitted / predicted",
         "error / sigma at each level"],
        [(str(d), n, fmt(s), fmt(p), fmt(s / p if p else math.nan), r) for d, s, p, r, n in results])
    if spread_rows:
        lines += ["", "Spread over the seeds against the theory's (RMS distance error, m):", ""]
        lines += table(["delay (ticks)", "sigma (m)", "runs", "median", "5 .. 95 %", "predicted",
                        "predicted 5 .. 95 %"], spread_rows)
    return lines


@dataclass(frozen=True)
class MapAxis:
    name: str  # "gain" or "dt"
    label: str
    fixed: dict[str, float]


def _map_axis(rows: list[Row], b: Baseline) -> MapAxis:
    gains = {r.gain for r in rows if r.dt == b.dt}
    dts = {r.dt for r in rows if r.gain == b.gain}
    if len(gains) <= 1 and len(dts) > 1:
        return MapAxis("dt", "control period dt (s)", {"gain": b.gain})
    return MapAxis("gain", "gain factor (both gains)", {"dt": b.dt})


def _classify(rs: list[Row]) -> str:
    if any(r.diverged for r in rs):
        return "diverged"
    if all(r.converged for r in rs):
        return "converged"
    stable = majority(r.stable for r in rs)
    return "stable" if stable else "not settling"


def delay_section(rows: list[Row], spec: FormationSpec, analysis: Analysis, b: Baseline, out: Path) -> list[str]:
    lines = ["## 2. Delay and stability", ""]
    noise0 = min(r.noise for r in rows)
    sl = dominant_duration([r for r in rows if r.noise == noise0 and r.loss == b.loss and r.misalign_deg == 0.0])
    if noise0 > 0:
        lines += ["(No noise-free runs: the stability columns are only measured without noise.)", ""]
    base_model = analysis.model
    loop = model_loop(base_model, analysis.target)
    dt0 = spec.run.dt

    # the spec's own loop
    delays = sorted({r.delay for r in sl}) or [spec.delay.steps]
    search = max(CRITICAL_DELAY_SEARCH, max(delays))
    tau_c = critical_delay(loop, dt0, search)
    g_c0 = critical_scale(loop, dt0, 0, BOUNDARY_TOL)
    even, odd = flip_scales(loop, dt0)
    worst = min(critical_scale(loop, dt0, t, BOUNDARY_TOL) for t in delays)
    lines += [
        "Theory (`formation.stability`): with delay tau the sampled loop linearised at the target is "
        "x(k+1) = x(k) - dt (A x(k) + B x(k - tau)) (own position current, neighbours delayed; A + B = F); its "
        "stability is the spectral radius rho of the companion matrix without the trivial (translation) modes. "
        "Only dt x gain enters, so a gain factor s and a period s dt are the same loop.",
        "",
        f"For `{spec.name}` as specified (gains {spec.control.shape_gain:g}/{spec.control.orientation_gain:g}, "
        f"dt {dt0:g} s): " + (
            f"**critical delay {tau_c} ticks** ({tau_c * dt0:g} s)." if tau_c is not None else
            f"**no critical delay**: rho < 1 for every delay 0..{search} ticks checked "
            f"(rho at {search} ticks = {spectral_radius(loop, dt0, search):.6f}; it tends to 1 because the slowest "
            "mode slows down, not because a mode leaves the unit circle)."),
        f"The critical gain factor is {g_c0:.5g} without delay (= dt_max/dt = {analysis.rates.dt_max / dt0:.5g}, "
        f"check) and {worst:.5g} at worst over the swept delays. Closed forms for a period-2 mode (eigenvalue -1): "
        f"2/(dt lambda_max(F)) = {even:.5g} for even delays, 2/(dt lambda_max(A - B)) = {odd:.5g} for odd ones. "
        "The own-position term is never delayed, so delay alone cannot destabilise a loop whose gain is below "
        "these bounds by more than the small margin between them (numerically, for the delays checked).",
        "",
    ]
    if not sl:
        return lines
    axis = _map_axis(sl, b)
    ms = [r for r in sl if all(getattr(r, k) == v for k, v in axis.fixed.items())]
    points: dict[tuple[int, float], list[Row]] = defaultdict(list)
    for r in ms:
        points[(r.delay, getattr(r, axis.name))].append(r)
    values = sorted({v for _, v in points})
    if len(values) > 1 or len(delays) > 1:
        lines += _stability_map(points, values, axis, loop, b, spec, out)
    lines += _rate_vs_delay(sl, b, loop, out)
    return lines


def _boundary(loop: Any, axis: MapAxis, b: Baseline, delay: int) -> float:
    if axis.name == "gain":
        return critical_scale(loop, b.dt, delay, BOUNDARY_TOL)
    return critical_scale(loop.scaled(b.gain), b.dt, delay, BOUNDARY_TOL) * b.dt


def _stability_map(points: dict[tuple[int, float], list[Row]], values: list[float], axis: MapAxis, loop: Any,
                   b: Baseline, spec: FormationSpec, out: Path) -> list[str]:
    plt = _pyplot()
    delays = sorted({d for d, _ in points})
    curve = {d: _boundary(loop, axis, b, d) for d in delays}
    lo_c, hi_c = min(curve.values()), max(curve.values())
    near = [v for v in values if 0.97 * lo_c <= v <= 1.03 * hi_c]
    zoom = len(near) >= 2 and (max(values) > 1.05 * hi_c or min(values) < 0.95 * lo_c)
    fig, axes = plt.subplots(1, 2 if zoom else 1, figsize=(12 if zoom else 7, 4.5), squeeze=False)
    styles = {"converged": ("o", "tab:green"), "stable": ("o", "tab:olive"), "not settling": ("x", "tab:red"),
              "diverged": ("X", "black")}
    for n_ax, ax in enumerate(axes[0]):
        seen: set[str] = set()
        for (d, v), rs in sorted(points.items()):
            if n_ax == 1 and v not in near:
                continue
            cls = _classify(rs)
            marker, colour = styles[cls]
            ax.plot([d], [v], marker, color=colour, ms=8, mfc="none" if cls == "stable" else colour,
                    label=cls if cls not in seen else None)
            seen.add(cls)
        ax.plot(list(curve), list(curve.values()), "s-", color="tab:blue", lw=1.5, ms=4,
                label="predicted boundary (rho = 1) at the swept delays")
        ax.set_xlabel("delay (ticks)")
        ax.set_ylabel(axis.label)
        ax.grid(alpha=0.3)
        if n_ax == 0:
            ax.legend(fontsize=8)
    fixed = ", ".join(f"{k} {v:g}" for k, v in axis.fixed.items())
    axes[0][0].set_title(f"{spec.name}: convergence map ({fixed})")
    if zoom:
        axes[0][1].set_title(f"near the boundary ({min(near):g}..{max(near):g})")
    _save(fig, out / "stability_map.png")

    lines = ["![Convergence map](stability_map.png)", "",
             "Measured class per point (majority over seeds): *converged* (the summary's tolerance), *stable* (the "
             "motion settles: the relative-velocity envelope over the last 5 % of the run is at most 0.9 of that at "
             "80-85 %), *not settling* (sustained oscillation or slow growth), *diverged* (blew up). "
             "A point agrees with the theory when it is stable (converged or stable) exactly when rho < 1. "
             "The measured boundary at a delay is bracketed by the largest stable and the smallest unstable swept "
             f"{axis.name}; it **agrees** when the predicted boundary lies in that bracket (within one grid step).", ""]
    rows_out = []
    mismatches = []
    agree_all = True
    for d in delays:
        pts = {v: rs for (dd, v), rs in points.items() if dd == d}
        stable_vals = [v for v, rs in pts.items() if _classify(rs) in ("converged", "stable")]
        unstable_vals = [v for v, rs in pts.items() if _classify(rs) in ("not settling", "diverged")]
        for v, rs in pts.items():
            measured = _classify(rs) in ("converged", "stable")
            if measured != rs[0].p_stable:
                mismatches.append(f"delay {d}, {axis.name} {v:g}: measured {_classify(rs)}, rho = {rs[0].p_rho:.6f}")
        predicted = curve[d]
        lo = max((v for v in stable_vals if not unstable_vals or v < min(unstable_vals)), default=None)
        hi = min(unstable_vals, default=None)
        agree = (lo is None or predicted >= lo) and (hi is None or predicted <= hi)
        agree_all &= agree
        rows_out.append((str(d), f"{predicted:.5g}", fmt(lo), fmt(hi), "yes" if agree else "**no**"))
    lines += table(["delay (ticks)", f"predicted critical {axis.name}", f"largest stable {axis.name}",
                    f"smallest unstable {axis.name}", "agrees"], rows_out)
    lines.append(f"Boundary agreement: {'all delays agree' if agree_all else 'some delays disagree'}; "
                 f"{len(points) - len(mismatches)} of {len(points)} points classified as predicted"
                 + (": mismatches " + "; ".join(mismatches) if mismatches else "") + ".")
    lines.append("")

    # the critical delay at each swept value of the axis
    crit_rows = []
    for v in values:
        pts = {d: rs for (d, vv), rs in points.items() if vv == v}
        swept = sorted(pts)
        scaled = loop.scaled(v) if axis.name == "gain" else loop.scaled(b.gain)
        dt = b.dt if axis.name == "gain" else v
        pred = critical_delay(scaled, dt, int(max(swept)))
        unstable = [d for d in swept if _classify(pts[d]) in ("not settling", "diverged")]
        meas = unstable[0] if unstable else None
        if meas is None:
            agree = pred is None
        else:
            before = max((d for d in swept if d < meas), default=-1)
            agree = pred is not None and before < pred <= meas
        crit_rows.append((f"{v:g}", "none" if pred is None else str(pred), "none" if meas is None else str(meas),
                          f"{swept[0]}..{swept[-1]}", "yes" if agree else "**no**"))
    lines += ["Critical delay (smallest delay with rho >= 1, searched over 0..the largest swept delay) at each "
              f"swept {axis.name}; measured: the smallest swept delay that does not settle. Agrees within one "
              "delay step of the grid:", ""]
    lines += table([axis.name, "predicted critical delay", "measured critical delay", "swept delays", "agrees"],
                   crit_rows)
    return lines


def _rate_vs_delay(sl: list[Row], b: Baseline, loop: Any, out: Path) -> list[str]:
    rs = [r for r in sl if r.gain == b.gain and r.dt == b.dt]
    groups = by(rs, "delay")
    if not groups:
        return []
    plt = _pyplot()
    scaled = loop.scaled(b.gain)
    dense = np.arange(0, max(groups) + 1) if max(groups) <= 60 else np.array(sorted(groups))
    predicted = [decay_rate(spectral_radius(scaled, b.dt, int(d)), b.dt) for d in dense]
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(dense, predicted, "-", label="predicted: -ln(rho)/dt")
    rows_out = []
    for d, g in groups.items():
        measured = [r.rate for r in g if r.rate is not None]
        if measured:
            ax.plot([d] * len(measured), measured, "o", color="tab:orange",
                    label="measured" if d == min(groups) else None)
        p = g[0].p_rate
        m = mean_of(measured)
        rel = abs(m - p) / abs(p) if m is not None and p else None
        rows_out.append((str(d), fmt(p), fmt(m), fmt(rel, 2),
                         "-" if rel is None else ("yes" if rel <= RATE_TOL else "**no**")))
    ax.set_xlabel("delay (ticks)")
    ax.set_ylabel("convergence rate (1/s)")
    ax.set_title(f"convergence rate vs delay (gain factor {b.gain:g}, dt {b.dt:g} s)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    _save(fig, out / "rate_vs_delay.png")
    lines = ["![Rate against delay](rate_vs_delay.png)", "",
             "The delay slows the slowest mode down. Measured rate: `formation.metrics.measured_rate` (log-slope of "
             "the distance to the target once it is 100x smaller than at the start), mean over seeds; empty when the "
             f"run did not get 100x closer. Agrees within {RATE_TOL:.0%}:", ""]
    return lines + table(["delay (ticks)", "predicted rate (1/s)", "measured rate (1/s)", "relative difference",
                          "agrees"], rows_out)


def compass_section(rows: list[Row], spec: FormationSpec, analysis: Analysis, b: Baseline, out: Path) -> list[str]:
    lines = ["## 3. Compass error", ""]
    noise0 = min(r.noise for r in rows)
    sl = [r for r in rows if r.noise == noise0 and r.delay == b.delay and r.loss == b.loss and r.gain == b.gain
          and r.dt == b.dt]
    sl = dominant_duration([r for r in sl if r.duration in {x.duration for x in sl if x.misalign_deg != 0.0}])
    degs = sorted({r.misalign_deg for r in sl})
    if not spec.orientation:
        return [*lines, "Not applicable: shape-only control has no orientation agents.", ""]
    if len(degs) < 2:
        return [*lines, "Not swept (give `--misalign-deg` with at least two values).", ""]
    patterns = [p for p in PATTERNS if any(r.misalign_pattern == p for r in sl)]
    base_point = next(r for r in sl)
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(patterns) + 1, figsize=(4.6 * (len(patterns) + 1), 4.2))
    rot_axes = dict(zip(patterns, axes[:-1], strict=True))
    ax2 = axes[-1]
    grid = np.linspace(min([*degs, 0.0]), max([*degs, 0.0]), 41)
    rows_out = []
    all_agree = True
    for k, pattern in enumerate(patterns):
        colour = f"C{k}"
        ax1 = rot_axes[pattern]
        pr = [r for r in sl if r.misalign_pattern in (pattern, NO_PATTERN)]
        newton, first, drift = [], [], []
        for deg in grid:
            point = Point(noise0, b.delay, b.loss, 0.0, NO_PATTERN, b.gain, b.dt, spec.control.law,
                          spec.dynamics.model)
            model = compile_model(misalign(apply_point(spec, point, spec.run.seed, base_point.duration),
                                           float(deg), pattern))
            try:
                eq = misaligned_equilibrium(model, analysis.target, delay=b.delay, dt=b.dt)
                newton.append(headline_orientation(orientation_errors_deg(model, eq.positions)[None, :]) or 0.0)
                drift.append(float(np.linalg.norm(eq.velocity)))
            except ArithmeticError:
                newton.append(math.nan)
                drift.append(math.nan)
            lin = linear_misalignment(model, analysis.target, model_loop(model, analysis.target))
            first.append(headline_orientation(orientation_errors_deg(model, lin.positions)[None, :]) or 0.0)
        ax1.plot(grid, newton, "-", color=colour, label="theory (relative equilibrium)")
        ax1.plot(grid, first, ":", color=colour, label="first order")
        ax2.plot(grid, drift, "-", color=colour, label=f"{pattern}: theory")
        for deg, g in by(pr, "misalign_deg").items():
            orient = [r.orientation for r in g if r.orientation is not None]
            drifts = [r.drift for r in g if r.drift is not None]
            if orient:
                ax1.plot([deg] * len(orient), orient, "o", color=colour, mfc="none",
                         label="measured" if deg == degs[0] else None)
            if drifts:
                ax2.plot([deg] * len(drifts), drifts, "o", color=colour, mfc="none")
            mo, md = mean_of(orient), mean_of(drifts)
            po, pd = g[0].p_orientation, g[0].p_drift
            ok_o = mo is not None and po is not None and abs(mo - po) <= ORIENT_TOL_DEG + ORIENT_TOL_REL * abs(po)
            ok_d = md is not None and pd is not None and abs(md - pd) <= DRIFT_TOL + DRIFT_TOL_REL * abs(pd)
            all_agree &= ok_o and ok_d
            rows_out.append((pattern, f"{deg:g}", fmt(mo, 6), fmt(po, 6),
                             fmt(None if mo is None or po is None else abs(mo - po), 2), fmt(md, 6), fmt(pd, 6),
                             "yes" if ok_o and ok_d else "**no**"))
        ax1.set_xlabel("compass error delta (deg)")
        ax1.set_ylabel("steady-state orientation error (deg)")
        ax1.set_title(f"formation rotation, {pattern}")
    ax2.set_xlabel("compass error delta (deg)")
    ax2.set_ylabel("centroid drift speed (m/s)")
    ax2.set_title("drift of the formation")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    _save(fig, out / "compass.png")
    oriented = sorted(spec.orientation_agent_ids)
    lines += [
        "![Orientation error and drift against compass error](compass.png)", "",
        f"Orientation agents {', '.join(map(str, oriented))} get compass errors of +delta (uniform) or "
        "+delta, -delta, +delta, ... in ascending id order (alternating). Uniform: the desired vectors all rotate "
        "by delta and the target rotates by exactly delta. Alternating: the orientation terms conflict; the shape "
        "terms sum to zero, so the formation drifts at the mean of the orientation terms and settles to a "
        "relative equilibrium (every agent at the same velocity), slightly distorted and rotated. The theory is "
        "that relative equilibrium, solved by Newton's method on the agents' own field "
        "(`formation.stability.misaligned_equilibrium`, delay included); dotted: its first order.",
        "",
        f"Measured: mean over the steady state and the seeds. Agrees when |orientation difference| <= "
        f"{ORIENT_TOL_DEG:g} deg + {ORIENT_TOL_REL:.0%} of the prediction and |drift difference| <= {DRIFT_TOL:g} m/s "
        f"+ {DRIFT_TOL_REL:.0%} of the prediction (noise {noise0:g}, delay {b.delay}, gain factor {b.gain:g}). "
        f"{_transient_note(sl, spec, analysis)}",
        "",
    ]
    lines += table(["pattern", "delta (deg)", "measured rotation (deg)", "predicted (deg)", "|difference|",
                    "measured drift (m/s)", "predicted drift (m/s)", "agrees"], rows_out)
    lines.append(f"Compass agreement: {'all points agree' if all_agree else 'some points disagree'}.")
    return [*lines, ""]


def _transient_note(rows: list[Row], spec: FormationSpec, analysis: Analysis) -> str:
    """How much of the initial orientation error the slowest mode leaves at the start of the steady state."""
    r = rows[0]
    start = (1.0 - TAIL) * r.duration
    left = math.exp(-r.p_rate * start) if math.isfinite(r.p_rate) and r.p_rate > 0 else math.inf
    initial = np.abs(orientation_errors_deg(analysis.model, analysis.model.positions0))
    worst = float(initial.max()) if initial.size else 0.0
    return (f"Transient left: the slowest mode (rate {r.p_rate:.4g} 1/s) has decayed by {left:.2g} when the steady "
            f"state starts ({start:g} s), i.e. about {left * worst:.2g} deg of the initial {worst:.3g} deg orientation "
            "error remains; differences of that size are transient, not a model error.")


def laws_section(rows: list[Row], laws: list[str], b: Baseline, out: Path) -> list[str]:
    """The laws side by side: final error and drift against the compass error, error against delay."""
    lines = ["## 5. Laws compared", "",
             "Each law under the same frames, noise, loss and seeds (the other axes at the baseline, the smallest "
             "noise); medians over seeds. `max |e|`: the final largest distance error (m); `drift`: the "
             "formation's final speed (m/s; a compass error that does not cancel makes some laws drift).", ""]
    noise0 = min(r.noise for r in rows)
    base = [r for r in rows if r.noise == noise0 and r.loss == b.loss and r.gain == b.gain and r.dt == b.dt]

    def median(rs: list[Row], attr: str) -> float | None:
        values = [getattr(r, attr) for r in rs if getattr(r, attr) is not None and math.isfinite(getattr(r, attr))]
        return statistics.median(values) if values else None

    curves: dict[str, dict[str, list[tuple[float, float]]]] = {"misalign": {}, "delay": {}}
    degs = sorted({r.misalign_deg for r in base if r.delay == b.delay})
    if len(degs) > 1:
        header = ["compass error (deg)", *(f"{law}: max \\|e\\| / drift" for law in laws)]
        table_rows = []
        for deg in degs:
            cells = [f"{deg:g}"]
            for law in laws:
                rs = [r for r in base if r.law == law and r.delay == b.delay and r.misalign_deg == deg]
                err, drift = median(rs, "max_error"), median(rs, "drift")
                cells.append(f"{fmt(err, 3)} / {fmt(drift, 3)}" if rs else "-")
                if err is not None:
                    curves["misalign"].setdefault(law, []).append((deg, err))
            table_rows.append(cells)
        lines += ["Against the compass error (delay at the baseline):", "", *table(header, table_rows), ""]
    delays = sorted({r.delay for r in base if r.misalign_deg == 0.0})
    if len(delays) > 1:
        header = ["delay (ticks)", *(f"{law}: max \\|e\\| (converged)" for law in laws)]
        table_rows = []
        for delay in delays:
            cells = [str(delay)]
            for law in laws:
                rs = [r for r in base if r.law == law and r.misalign_deg == 0.0 and r.delay == delay]
                err = median(rs, "max_error")
                cells.append(f"{fmt(err, 3)} ({sum(r.converged for r in rs)}/{len(rs)})" if rs else "-")
                if err is not None:
                    curves["delay"].setdefault(law, []).append((float(delay), err))
            table_rows.append(cells)
        lines += ["Against the delay (no compass error):", "", *table(header, table_rows), ""]
    panels = [(axis, label) for axis, label in (("misalign", "compass error (deg)"), ("delay", "delay (ticks)"))
              if curves[axis]]
    if not panels:
        return [*lines, "Not enough points to compare (give `--misalign-deg` or `--delay` with two values or more).",
                ""]
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(panels), figsize=(5.0 * len(panels), 4.0), squeeze=False)
    for ax, (axis, label) in zip(axes[0], panels, strict=True):
        for law, points in sorted(curves[axis].items()):
            xs, ys = zip(*points, strict=True)
            ax.plot(xs, np.maximum(ys, 1e-16), "o-", label=law)
        ax.set_yscale("log")
        ax.set_xlabel(label)
        ax.set_ylabel("final max |e| (m)")
        ax.legend()
    _save(fig, out / "laws.png")
    return [*lines, "![the laws compared](laws.png)", ""]


def dynamics_section(rows: list[Row], models: list[str], b: Baseline) -> list[str]:
    """The robot models side by side: per delay, convergence and measured against predicted rate."""
    lines = ["## 6. Robot models compared", "",
             "Each model under the same frames, law and seeds, without noise or compass error (loss, gain and dt at "
             f"the baseline). Rates in 1/s, means over seeds; a rate agrees within {RATE_TOL:.0%}. The unicycle's "
             "prediction is the single integrator's (its projected points, to first order); the double "
             "integrator's comes from its sampled plant (tracking gain k_v).", ""]
    noise0 = min(r.noise for r in rows)
    base = [r for r in rows if r.noise == noise0 and r.loss == b.loss and r.gain == b.gain and r.dt == b.dt
            and r.misalign_deg == 0.0]
    header = ["delay (ticks)", *(f"{m}: converged, rate measured / predicted" for m in models)]
    table_rows = []
    for delay in sorted({r.delay for r in base}):
        cells = [str(delay)]
        for m in models:
            rs = [r for r in base if r.dynamics == m and r.delay == delay]
            if not rs:
                cells.append("-")
                continue
            measured, predicted = mean_of(r.rate for r in rs), rs[0].p_rate
            agree = ("" if measured is None or not math.isfinite(predicted) or predicted <= 0 else
                     (" (agrees)" if abs(measured - predicted) <= RATE_TOL * predicted else " (**differs**)"))
            cells.append(f"{sum(r.converged for r in rs)}/{len(rs)}, {fmt(measured)} / {fmt(predicted)}{agree}")
        table_rows.append(cells)
    return [*lines, *table(header, table_rows)]


def loss_section(rows: list[Row], b: Baseline) -> list[str]:
    sl = dominant_duration([r for r in rows if r.noise == b.noise and r.misalign_deg == 0.0 and r.gain == b.gain
                            and r.dt == b.dt])
    losses = by(sl, "loss")
    if len(losses) < 2:
        return []
    out = ["## 4. Message loss", "",
           "Lost readings are replaced by the last one received (hold), a random extra delay. No prediction; "
           f"noise {b.noise:g}, means over seeds:", ""]
    rows_out = []
    for loss, g in losses.items():
        for delay, gg in by(g, "delay").items():
            rows_out.append((f"{loss:g}", str(delay), fmt(mean_of(r.rms for r in gg)),
                             fmt(mean_of(r.rate for r in gg)), f"{sum(r.converged for r in gg)}/{len(gg)}"))
    return out + table(["loss", "delay (ticks)", "RMS distance error (m)", "measured rate (1/s)", "converged"],
                       rows_out)


def backend_section(rows: list[Row]) -> list[str]:
    backends = by(rows, "backend")
    if len(backends) < 2 or "reference" not in backends:
        return []
    ref = {r.key: r for r in backends["reference"]}
    out = ["## Backends", "", "Runs present for both backends (same key), largest differences:", ""]
    rows_out = []
    for name, rs in backends.items():
        if name == "reference":
            continue
        common = [(r, ref[r.key]) for r in rs if r.key in ref]
        if not common:
            continue

        def worst(get: Callable[[Row], float | None], pairs: list[tuple[Row, Row]] = common) -> float | None:
            diffs = [abs(a - b) for a, b in ((get(x), get(y)) for x, y in pairs)
                     if a is not None and b is not None and math.isfinite(a) and math.isfinite(b)]
            return max(diffs) if diffs else None

        same = sum(x.converged == y.converged and x.stable == y.stable for x, y in common)
        rows_out.append((name, str(len(common)), fmt(worst(lambda r: r.rms), 3), fmt(worst(lambda r: r.orientation), 3),
                         fmt(worst(lambda r: r.rate), 3), f"{same}/{len(common)}"))
    return out + table(["backend", "common runs", "max |d rms| (m)", "max |d orientation| (deg)", "max |d rate| (1/s)",
                        "same converged/stable"], rows_out)


def workers_line(rows: list[Row]) -> str | None:
    """Which workers ran the rows (from ``timings.csv``), busiest first, or None if none is recorded."""
    counts: dict[str, int] = defaultdict(int)
    for r in rows:
        counts[r.worker or "not recorded"] += 1
    if set(counts) <= {"not recorded"}:
        return None
    named = sorted(counts.items(), key=lambda kv: (-kv[1], kv[0]))
    return (f"- workers that took part: {len(named)}: "
            + ", ".join(f"`{name}` ({n} run{'s' if n != 1 else ''})" for name, n in named))


def timing_section(rows: list[Row], invocation: Any, where: str) -> list[str]:
    out = ["## Runs and timing", ""]
    for name, rs in by(rows, "backend").items():
        walls = [r.wall_time_s for r in rs if r.wall_time_s is not None]
        if walls:
            out.append(f"- {name}: {len(rs)} runs, wall time per run mean {statistics.fmean(walls):.3g} s, "
                       f"median {statistics.median(walls):.3g} s, max {max(walls):.3g} s, total {sum(walls):.4g} s")
        else:
            out.append(f"- {name}: {len(rs)} runs")
    workers = workers_line(rows)
    if workers is not None:
        out.append(workers)
    if invocation is not None:
        out.append(f"- last invocation: {invocation.total} runs in the grid, {invocation.skipped} already done, "
                   f"{invocation.ran} run in {invocation.elapsed_s:.1f} s {where}".rstrip())
    out += ["", "`results.csv` holds only deterministic columns (same command and seeds -> the same bytes, whatever "
            "ran them); wall times and workers are in `timings.csv`.", ""]
    return out


def write_report(directory: Path, spec: FormationSpec, analysis: Analysis, invocation: Any = None,
                 where: str = "") -> Path:
    """Write ``DIR/report.md`` and its figures from every row of ``DIR/results.csv``."""
    all_rows = load_rows(directory)
    lines = [f"# Robustness sweep: {spec.name}", ""]
    if not all_rows:
        lines.append("No runs yet.")
        path = directory / REPORT
        atomic_write_bytes(path, ("\n".join(lines) + "\n").encode())
        return path
    backends = sorted({r.backend for r in all_rows})
    primary = "reference" if "reference" in backends else backends[0]
    by_backend = [r for r in all_rows if r.backend == primary]
    laws = sorted({r.law for r in by_backend})
    models = sorted({r.dynamics for r in by_backend})
    own_model = [r for r in by_backend if r.dynamics == spec.dynamics.model]  # sections 1-5: the spec's model
    rows = [r for r in own_model if r.law == spec.control.law]  # the theory is the spec's law's
    b = Baseline.of(rows or by_backend, spec)
    durations = sorted({r.duration for r in rows})
    lines += [
        f"Spec `{spec.source or spec.name}`: {analysis.model.n} agents, {analysis.model.d}-D, "
        f"{len(spec.edges)} edges, {len(spec.orientation)} orientation edges. {len(all_rows)} runs "
        f"({', '.join(backends)}); figures and tables use the {primary} backend. Run duration "
        f"{', '.join(f'{d:g}' for d in durations)} s (spec: {spec.run.duration:g} s). Baseline of the axes not "
        f"plotted: noise {b.noise:g} m, delay {b.delay} ticks, loss {b.loss:g}, gain factor {b.gain:g}, "
        f"dt {b.dt:g} s, no compass error.",
        "",
    ]
    if rows:
        lines += noise_section(rows, spec, b, directory, analysis)
        if robot_of(spec).sampled_plant(spec.run.dt) is None:
            lines += delay_section(rows, spec, analysis, b, directory)
        else:
            lines += ["## 2. Delay and stability", "",
                      f"The closed forms of this section are the single integrator's; under {spec.dynamics.model} "
                      "see each run's predicted_rho and predicted_rate in results.csv (its sampled plant).", ""]
        lines += compass_section(rows, spec, analysis, b, directory)
        lines += loss_section(rows, b)
    else:
        lines += [f"Sections 1-4 compare the spec's law ({spec.control.law}) with its theory; this sweep has no runs "
                  "of it.", ""]
    if len(laws) > 1:
        lines += laws_section(own_model, laws, b, directory)
    if len(models) > 1:
        lines += dynamics_section([r for r in by_backend if r.law == spec.control.law], models, b)
    lines += backend_section(all_rows)
    lines += timing_section(all_rows, invocation, where)
    path = directory / REPORT
    atomic_write_bytes(path, ("\n".join(lines) + "\n").encode())
    return path

