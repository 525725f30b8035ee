"""Rigid-formation control with prescribed orientation: the pure-numpy core.

Modules: :mod:`spec` (spec files), :mod:`model` (compiled arrays), :mod:`frames` (rotations,
seeded streams), :mod:`rigidity` (rigidity matrix, realisation), :mod:`theory` (linearisation,
rates), :mod:`registry` (named plug-ins), :mod:`law` (the control-law interface and registry),
:mod:`laws` (the shipped laws), :mod:`control` (the paper's law), :mod:`law_check` (conformance
checks), :mod:`sensing` (the emulated sensor), :mod:`kinematics` (the single integrator),
:mod:`dynamics` (the robot models' interface and registry), :mod:`robots` (the shipped models: single
integrator, unicycle, double integrator), :mod:`reference`
(reference simulator), :mod:`batch` (the reference with many runs on a batch axis), :mod:`spectra`
(eigenvalues of large sparse symmetric matrices), :mod:`metrics`, :mod:`analysis`, :mod:`outputs`,
:mod:`api` (the public API below). None of them imports zenoh or rerun.

The public API (imported on first use, so ``import formation`` stays cheap)::

    formation.load_spec(path)  formation.simulate(spec)  formation.register_law(id, cls)
    formation.simulate_batch(spec, seeds=[...], overrides={"noise": [...], ...})  (many runs at once)
    formation.check_law(name)  formation.list_laws()     formation.Law  formation.Parameter
    formation.register_dynamics(id, cls)  formation.list_dynamics()  formation.Dynamics
    formation.with_law(spec, name, **parameters)  formation.with_dynamics(spec, name, **parameters)
"""

from __future__ import annotations

from typing import Any

__version__ = "0.1.0"

_API = {
    "load_spec": "formation.api", "parse_spec": "formation.api", "simulate": "formation.api",
    "Simulation": "formation.api", "register_law": "formation.api", "check_law": "formation.api",
    "list_laws": "formation.api", "Law": "formation.law", "Parameter": "formation.registry",
    "simulate_batch": "formation.api", "BatchSimulation": "formation.api",
    "register_dynamics": "formation.plugins", "with_law": "formation.plugins",
    "with_dynamics": "formation.plugins", "list_dynamics": "formation.api", "Dynamics": "formation.dynamics",
}


def __getattr__(name: str) -> Any:
    if name in _API:
        import importlib

        return getattr(importlib.import_module(_API[name]), name)
    raise AttributeError(f"module 'formation' has no attribute {name!r}")
