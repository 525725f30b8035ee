"""Conformance checks of a control law: what ``formation check-law NAME`` runs.

Modelled on Gymnasium's ``utils/env_checker.py``: each check runs the law on random inputs and,
when it fails, says what it saw and the likely cause. The checks (:func:`check_law`):

* **parameters**: the law can be made with its defaults (every default is valid);
* **forms agree**: the batched form (the reference) and the per-agent form (the agent process)
  give the same commands and next exchange vectors *to the last bit* (IEEE equality), on random
  formations in every dimension the law exists in, with random measurements and exchanges (a
  law that writes only the per-agent form gets the loop over its agents as its batched form,
  equal by construction: the check says so);
* **outputs**: shapes and types (a list of d Python floats, a tuple of the declared length),
  finite values;
* **padding**: extra padded neighbour slots (``z = 0``, zero tables and exchange,
  ``valid = False``) change nothing, bit for bit (a law's own batched form only);
* **determinism**: a second law made from the same name, bound to the same formation, and a
  second evaluation of the same agent give the same bits (no hidden state, no randomness);
* **frame invariance** (Lemma 2), where the law claims it: for every agent without a compass,
  turning its measurements by a rotation ``Q`` turns its command by ``Q`` and leaves its next
  exchange unchanged (to rounding, 1e-9 relative).

Random formations are made here (no realisation, no scipy): positions at random, distances and
orientation vectors taken from them, so the positions are the target a law may ask for.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from formation.errors import SpecError
from formation.frames import random_rotation
from formation.law import LAWS, BoundLaw, Law, Tables, bind_law
from formation.model import FormationModel, compile_model
from formation.plugins import parse_spec

FloatArray = NDArray[np.float64]

#: Agents of a random formation.
AGENTS = 7
#: Random formations per dimension.
SEEDS = 3
#: Relative tolerance of the frame-invariance check (the rotation itself rounds).
INVARIANCE_TOL = 1e-9

SAME_OPERATIONS = ("both forms must do the same IEEE operations in the same order: sum slot by slot and "
                   "coordinate by coordinate in index order (no np.sum, @, einsum or math.fsum in one form "
                   "only), and use only + - * / and sqrt (numpy and math may round other functions differently)")


@dataclass(frozen=True)
class Finding:
    """One check: ``status`` ``"ok"``, ``"fail"`` or ``"skip"`` (not claimed / not applicable)."""

    check: str
    status: str
    message: str


@dataclass
class LawReport:
    """The findings of :func:`check_law` for the law ``name`` (its canonical name)."""

    name: str
    findings: list[Finding] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return all(f.status != "fail" for f in self.findings)

    def add(self, check: str, status: str, message: str) -> None:
        self.findings.append(Finding(check, status, message))

    def format(self) -> str:
        marks = {"ok": "ok  ", "fail": "FAIL", "skip": "--  "}
        lines = [f"law     {self.name}"]
        lines += [f"{marks[f.status]}    {f.check}: {f.message}" for f in self.findings]
        lines.append(f"result  {'passed' if self.ok else 'FAILED'}")
        return "\n".join(lines)


class _Failed(Exception):  # noqa: N818 (control flow: one check's failure)
    pass


def random_formation(law_name: str, d: int, seed: int, agents: int = AGENTS) -> tuple[FormationModel, FloatArray]:
    """A random formation of ``agents`` agents in ``d`` dims under ``law_name`` and its target (n, d).

    Neighbour degrees vary (so the batch has padded slots); ``d - 1`` orientation edges give the
    law orientation agents (the others have random frames).
    """
    rng = np.random.default_rng([seed, d])
    p = rng.normal(scale=3.0, size=(agents, d))
    pairs = [(i, j) for i in range(agents) for j in range(i + 1, agents) if rng.random() < 0.55]
    for i in range(agents):  # at least d neighbours each
        have = {j for e in pairs for j in e if i in e} - {i}
        for j in np.argsort(np.linalg.norm(p - p[i], axis=1)):
            if len(have) >= d:
                break
            if int(j) != i and int(j) not in have:
                pairs.append((min(i, int(j)), max(i, int(j))))
                have.add(int(j))
    oriented = pairs[: max(d - 1, 1)]
    doc: dict[str, Any] = {
        "name": f"check-{d}d-{seed}", "dimension": d,
        "agents": [{"id": i + 1, "position": p[i].tolist()} for i in range(agents)],
        "edges": [{"agents": [i + 1, j + 1], "distance": float(np.linalg.norm(p[j] - p[i]))} for i, j in pairs],
        "orientation": [{"agents": [i + 1, j + 1], "vector": (p[j] - p[i]).tolist()} for i, j in oriented],
        "control": {"law": law_name},
        "run": {"seed": seed, "duration": 1.0},
    }
    return compile_model(parse_spec(doc)), p


def _inputs(bound: BoundLaw, model: FormationModel, rng: np.random.Generator) -> tuple[FloatArray, ...]:
    """Random ``z`` (n, K, d), own exchange (n, L) and held neighbour exchange (n, K, L)."""
    valid = model.slot_valid
    z = np.where(valid[..., None], rng.normal(scale=3.0, size=valid.shape + (model.d,)), 0.0)
    L = bound.exchange_width
    columns = np.arange(L)[None, :] < bound.exchange_lengths[:, None]
    own = np.where(columns, rng.normal(size=(model.n, L)), 0.0)
    theirs = np.where(columns, rng.normal(size=(model.n, L)), 0.0)
    neighbour = np.where(valid[..., None], theirs[model.slot_index], 0.0)
    return z, own, neighbour


def _ulps(a: float, b: float) -> str:
    if not (math.isfinite(a) and math.isfinite(b)):
        return "not finite"
    gap = abs(a - b) / max(math.ulp(max(abs(a), abs(b))), math.ulp(0.0))
    return f"{gap:.0f} units in the last place"


def _first_difference(x: Sequence[float], y: Sequence[float]) -> str:
    for a, b in zip(x, y, strict=True):
        if a != b:
            return f"{a!r} vs {b!r}, {_ulps(a, b)}"
    return "lengths differ"


def _padded(tables: Tables, z: FloatArray, valid: NDArray[np.bool_], neighbour: FloatArray,
            extra: int) -> tuple[Tables, FloatArray, NDArray[np.bool_], FloatArray]:
    def pad(a: NDArray[Any]) -> NDArray[Any]:
        width = [(0, 0)] * a.ndim
        width[1] = (0, extra)
        return np.pad(a, width)

    return Tables({k: pad(v) for k, v in tables.slots.items()}, tables.agents), pad(z), pad(valid), pad(neighbour)


def _batched_outputs(bound: BoundLaw, model: FormationModel, z: FloatArray, own: FloatArray,
                     neighbour: FloatArray, where: str) -> tuple[FloatArray, FloatArray]:
    """Every agent's command and next exchange (:meth:`BoundLaw.command`), their shapes checked."""
    form = "the batched form" if bound.law.has_batch() else "the per-agent form, looped over the agents,"
    try:
        u, nxt = bound.command(z, own, neighbour)
    except Exception as err:
        raise _Failed(f"outputs: {form} raised {type(err).__name__}: {err} ({where})") from None
    n, d, L = model.n, model.d, bound.exchange_width
    u, nxt = np.asarray(u), np.asarray(nxt)
    if u.shape != (n, d) or u.dtype != np.float64:
        raise _Failed(f"outputs: {form} returned u of shape {u.shape} ({u.dtype}), expected "
                      f"(n, d) = ({n}, {d}) float64: one command per agent, in its own frame ({where})")
    if nxt.shape != (n, L):
        raise _Failed(f"outputs: {form} returned the next exchange of shape {nxt.shape}, "
                      f"expected (n, L) = ({n}, {L}) as exchange_length declares ({where})")
    if not np.all(np.isfinite(u)) or not np.all(np.isfinite(nxt)):
        raise _Failed(f"outputs: non-finite command or exchange on random inputs ({where}): a division "
                      "by a norm or a distance that can be zero? guard it (see formation/laws/bearing.py)")
    return u, nxt


def _check_agent(failures: dict[str, str], bound: BoundLaw, model: FormationModel, i: int, z: FloatArray,
                 own: FloatArray, neighbour: FloatArray, u: FloatArray, nxt: FloatArray, where: str) -> None:
    """Agent ``i``'s per-agent form: its outputs' types, equal to row ``i`` of the batch, deterministic."""
    d = model.d
    a = bound.agent(i)
    k = int(model.degrees[i])
    zi = z[i, :k].tolist()
    xi = tuple(own[i, : a.exchange_length].tolist())
    ni = [tuple(neighbour[i, s, :m].tolist()) for s, m in enumerate(a.neighbour_exchange_lengths)]
    ui, xn = a.step(zi, xi, ni)
    agent_id = int(model.ids[i])
    if not (isinstance(ui, list) and len(ui) == d and all(type(x) is float for x in ui)):
        raise _Failed(f"outputs: the per-agent form returned u = {ui!r} for agent {agent_id}: expected a "
                      f"list of {d} Python floats (not numpy scalars or an array: they go on the wire)")
    if not (isinstance(xn, tuple) and len(xn) == a.exchange_length and all(type(x) is float for x in xn)):
        raise _Failed(f"outputs: the per-agent form returned the next exchange {xn!r} for agent "
                      f"{agent_id}: expected a tuple of exchange_length = {a.exchange_length} "
                      "Python floats")
    if ui != u[i].tolist():
        failures.setdefault("forms", f"the batched and per-agent commands differ for agent {agent_id} "
                                     f"({where}): {_first_difference(ui, u[i].tolist())}; "
                                     f"{SAME_OPERATIONS}")
    if list(xn) != nxt[i, : a.exchange_length].tolist():
        failures.setdefault("forms", f"the batched and per-agent next exchanges differ for agent "
                                     f"{agent_id} ({where}): "
                                     f"{_first_difference(xn, nxt[i, : a.exchange_length].tolist())}; "
                                     f"{SAME_OPERATIONS}")
    again = a.step(zi, xi, ni)
    if again != (ui, xn):
        failures.setdefault("determinism", f"two per-agent evaluations of agent {agent_id} on the same "
                                           f"inputs differ ({where}): the law keeps hidden state or draws "
                                           "random numbers; state belongs in its exchange vector "
                                           "(formation.law), noise in the sensor's seeded streams")


def _check_forms(report: LawReport, law: Law, name: str, fresh: Callable[[], Law]) -> None:
    """Forms agree, outputs, padding, determinism, frame invariance: over random formations."""
    dims = [d for d in (2, 3) if d in law.dimensions]
    counts = {"agents": 0, "formations": 0}
    failures: dict[str, str] = {}
    invariance_agents = 0
    for d in dims:
        for seed in range(SEEDS):
            model, target = random_formation(name, d, seed)
            rng = np.random.default_rng([seed, d, 1])
            bound = bind_law(model, law, target if law.needs_target else None)
            z, own, neighbour = _inputs(bound, model, rng)
            where = f"{d}-D formation {seed}"
            u, nxt = _batched_outputs(bound, model, z, own, neighbour, where)
            counts["formations"] += 1
            for i in range(model.n):
                _check_agent(failures, bound, model, i, z, own, neighbour, u, nxt, where)
                counts["agents"] += 1
            if law.has_batch():
                _check_padding(failures, law, bound, model, z, own, neighbour, u, nxt, where)
            other = bind_law(model, fresh(), target if law.needs_target else None)
            u2, x2 = other.command(z, own, neighbour)
            if not (np.array_equal(u2, u) and np.array_equal(x2, nxt)):
                failures.setdefault("determinism", f"a second law made from the same name gives other numbers on the "
                                                   f"same inputs ({where}): the law depends on global state or "
                                                   "randomness; it must be a function of its parameters and inputs")
            if law.frame_invariant:
                invariance_agents += _check_invariance(failures, law, bound, model, z, own, neighbour, u, nxt, rng,
                                                       where)
    forms = (f"batched == per-agent to the last bit, {'- and '.join(map(str, dims))}-D, "
             f"{counts['formations']} random formations, {counts['agents']} agents") if law.has_batch() else \
        (f"per-agent form only: the batched form is its loop over the agents, equal by construction; outputs "
         f"checked on {counts['formations']} random formations, {counts['agents']} agents")
    padding = "two more padded slots per agent change nothing, bit for bit" if law.has_batch() else \
        "the per-agent form sees its real slots only"
    for check, text in (("forms agree", forms), ("padding", padding),
                        ("determinism", "a second law and a second evaluation give the same bits")):
        key = "forms" if check == "forms agree" else check
        report.add(check, "fail" if key in failures else "ok", failures.get(key, text))
    if not law.frame_invariant:
        report.add("frame invariance", "skip", f"not claimed (compass: {law.compass})")
    elif "invariance" in failures:
        report.add("frame invariance", "fail", failures["invariance"])
    elif invariance_agents == 0:
        report.add("frame invariance", "skip", "claimed, but every agent of the random formations has a compass")
    else:
        report.add("frame invariance", "ok", f"u(Qz) = Q u(z) and the same next exchange, to {INVARIANCE_TOL:g} "
                                             f"relative, for {invariance_agents} agents without a compass (Lemma 2)")


def _check_padding(failures: dict[str, str], law: Law, bound: BoundLaw, model: FormationModel, z: FloatArray,
                   own: FloatArray, neighbour: FloatArray, u: FloatArray, nxt: FloatArray, where: str) -> None:
    """Two more padded slots per agent change nothing (a law's own batched form only)."""
    pt, pz, pv, pn = _padded(bound.tables, z, model.slot_valid, neighbour, 2)
    pu, px = law.batch(pt, pz, pv, own, pn)
    if not (np.array_equal(pu, u) and np.array_equal(px, nxt)):
        bad = int(np.flatnonzero(np.any(pu != u, axis=1) | np.any(px != nxt, axis=1))[0]) \
            if pu.shape == u.shape and px.shape == nxt.shape else 0
        failures.setdefault("padding", f"two more padded neighbour slots (z = 0, zero tables and exchange, "
                                       f"valid = False) change the result of agent {int(model.ids[bad])} "
                                       f"({where}): a padded slot must contribute exactly nothing; mask the "
                                       "slot's term with `valid` (or make it vanish at zero)")


def _check_invariance(failures: dict[str, str], law: Law, bound: BoundLaw, model: FormationModel, z: FloatArray,
                      own: FloatArray, neighbour: FloatArray, u: FloatArray, nxt: FloatArray,
                      rng: np.random.Generator, where: str) -> int:
    """Rotate the measurements of every agent without a compass; returns how many were checked."""
    compass = law.compass_agents(model.spec)
    free = [i for i in range(model.n) if int(model.ids[i]) not in compass]
    if not free:
        return 0
    Q = np.stack([random_rotation(model.d, rng) for _ in range(model.n)])
    rotated = z.copy()
    for i in free:
        rotated[i] = z[i] @ Q[i].T
    ur, xr = bound.command(rotated, own, neighbour)
    for i in free:
        scale = max(1.0, float(np.abs(u[i]).max()), float(np.abs(ur[i]).max()))
        turned = Q[i] @ u[i]
        x_scale = max(1.0, float(np.abs(nxt[i]).max(initial=0.0)))
        if not (np.allclose(ur[i], turned, rtol=0.0, atol=INVARIANCE_TOL * scale)
                and np.allclose(xr[i], nxt[i], rtol=0.0, atol=INVARIANCE_TOL * x_scale)):
            err = float(np.abs(ur[i] - turned).max())
            failures.setdefault("invariance", f"agent {int(model.ids[i])} has no compass, but turning its measurements "
                                              f"by a rotation Q does not turn its command by Q (|u(Qz) - Q u(z)| = "
                                              f"{err:.3g}, {where}): the law uses world-frame data (desired vectors, "
                                              "bearings) for an agent without a compass; use only frame-free data "
                                              "(distances, z) there, or declare compass = 'every-agent' / "
                                              "frame_invariant = False")
    return len(free)


def check_law(name: str, relative_to: Path | None = None) -> LawReport:
    """Run every check on the law ``name`` (a registered id, ``module:Class`` or ``file.py:Class``)."""
    try:
        canonical, cls = LAWS.resolve(name, "law", relative_to)
    except SpecError as err:
        report = LawReport(name)
        report.add("parameters", "fail", f"the law cannot be loaded: {err.message}")
        return report
    report = LawReport(canonical)
    try:
        law = cls(name=canonical)
    except SpecError as err:
        report.add("parameters", "fail", f"the law cannot be made with its defaults: {err}: every Parameter's "
                                         "default must be valid for its kind")
        return report
    except Exception as err:
        report.add("parameters", "fail", f"the law cannot be made with its defaults: {type(err).__name__}: {err}")
        return report
    shown = ", ".join(f"{k} = {v!r}" for k, v in law.values.items()) or "none"
    report.add("parameters", "ok", f"made with its defaults ({shown}); dimensions "
                                   f"{', '.join(f'{d}-D' for d in law.dimensions)}, compass: {law.compass}")
    if not {2, 3} & set(law.dimensions):
        report.add("forms agree", "fail", f"dimensions = {law.dimensions}: a law must exist in 2-D or 3-D")
        return report
    try:
        _check_forms(report, law, canonical, lambda: cls(name=canonical))
    except _Failed as failed:
        check, _, text = str(failed).partition(": ")
        report.add(check, "fail", text)
    except SpecError as err:
        report.add("outputs", "fail", f"binding the law to a random formation failed: {err}")
    except Exception as err:
        report.add("outputs", "fail", f"binding or evaluating the law raised {type(err).__name__}: {err}")
    return report
