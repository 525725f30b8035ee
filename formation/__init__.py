"""Rigid-formation control with prescribed orientation: the pure-numpy core.

Modules: :mod:`spec` (spec files), :mod:`model` (compiled arrays), :mod:`frames` (rotations,
seeded streams), :mod:`rigidity` (rigidity matrix, realisation), :mod:`theory` (linearisation,
rates), :mod:`control` (the control law), :mod:`sensing` (the emulated sensor),
:mod:`kinematics` (ground truth), :mod:`reference` (reference simulator), :mod:`metrics`,
:mod:`analysis`, :mod:`outputs`. None of them imports zenoh or rerun.
"""

__version__ = "0.1.0"
