"""Compass error on the orientation agents: the relative equilibrium against analysis and simulation."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from experiments.grid import misalign
from formation.analysis import analyse
from formation.frames import rotation_2d, rotation_rpy
from formation.metrics import distance_errors, orientation_errors_deg
from formation.model import compile_model
from formation.plugins import load_spec
from formation.reference import simulate
from formation.spec import DelaySpec
from formation.stability import linear_misalignment, misaligned_equilibrium, model_loop

SPECS = Path(__file__).resolve().parent.parent / "specs"
RECTANGLE = SPECS / "rectangle_2d.toml"


@pytest.mark.parametrize("delta", [3.0, -7.5])
def test_uniform_compass_error_rotates_the_target_by_exactly_that_angle_2d(delta: float) -> None:
    spec = load_spec(RECTANGLE)
    a = analyse(spec)
    model = compile_model(misalign(spec, delta, "uniform"))
    eq = misaligned_equilibrium(model, a.target)
    c = a.target.mean(axis=0)
    rotated = c + (a.target - c) @ rotation_2d(delta).T
    assert np.abs(eq.positions - rotated).max() < 1e-10
    assert np.abs(eq.velocity).max() < 1e-12
    assert orientation_errors_deg(model, eq.positions) == pytest.approx([delta], abs=1e-9)
    # first order: rotation by delta up to O(delta^2) (in radians)
    lin = linear_misalignment(model, a.target, model_loop(model, a.target))
    second_order = np.rad2deg(np.deg2rad(delta) ** 2)
    assert orientation_errors_deg(model, lin.positions)[0] == pytest.approx(delta, abs=second_order)


def test_uniform_compass_error_rotates_the_tetrahedron_about_the_vertical() -> None:
    spec = load_spec(SPECS / "tetrahedron_3d.toml")
    a = analyse(spec)
    delta = 4.0
    varied = misalign(spec, delta, "uniform")
    frames = [ag.frame_rpy_deg for ag in varied.agents if ag.id in varied.orientation_agent_ids]
    assert frames == [(0.0, 0.0, delta)] * 3
    model = compile_model(varied)
    eq = misaligned_equilibrium(model, a.target)
    c = a.target.mean(axis=0)
    rotated = c + (a.target - c) @ rotation_rpy(0.0, 0.0, delta).T
    assert np.abs(eq.positions - rotated).max() < 1e-10
    assert np.abs(eq.velocity).max() < 1e-12


def test_alternating_compass_error_drifts_the_rectangle_at_the_analytic_speed() -> None:
    # Shape terms sum to zero, so the centroid moves with the mean orientation term, at every
    # configuration: agents 1 (+delta) and 2 (-delta) share the edge with v = p2 - p1 = (0, 3):
    # c = k_o / n [(z - R(+d) v) + (-z + R(-d) v)] = k_o (R(-d) - R(+d)) v / n.
    spec = load_spec(RECTANGLE)
    a = analyse(spec)
    delta = 5.0
    varied = misalign(spec, delta, "alternating")
    assert {ag.id: ag.frame_deg for ag in varied.agents} == {1: 5.0, 2: -5.0, 3: None, 4: None}
    v = np.array([0.0, 3.0])
    drift = spec.control.orientation_gain * (rotation_2d(-delta) - rotation_2d(delta)) @ v / 4
    model = compile_model(varied)
    eq = misaligned_equilibrium(model, a.target)
    assert eq.velocity == pytest.approx(drift, abs=1e-12)
    # the simulated formation: same drift, same (tiny, second-order) rotation and distortion
    traj = simulate(model, stride=100)
    sim_velocity = (traj.p[-1].mean(axis=0) - traj.p[-2].mean(axis=0)) / (traj.t[-1] - traj.t[-2])
    assert sim_velocity == pytest.approx(drift, abs=1e-12)
    assert orientation_errors_deg(model, traj.p[-1]) == pytest.approx(orientation_errors_deg(model, eq.positions),
                                                                      abs=1e-6)
    assert np.abs(distance_errors(model, traj.p[-1]) - distance_errors(model, eq.positions)).max() < 1e-8
    # the conflict distorts the shape: the equilibrium misses the distances by millimetres
    assert np.abs(distance_errors(model, eq.positions)).max() > 1e-3
    # first order: the same drift, no rotation (the rotation is second order in delta)
    lin = linear_misalignment(model, a.target, model_loop(model, a.target))
    assert lin.velocity == pytest.approx(drift, abs=1e-12)
    assert abs(orientation_errors_deg(model, lin.positions)[0]) < 1e-9


def test_delay_slows_the_drift_and_the_delayed_equilibrium_predicts_it() -> None:
    # A drifting formation reads its neighbours tau*dt*c behind: the shape terms then push back.
    spec = load_spec(RECTANGLE)
    a = analyse(spec)
    varied = misalign(spec.with_overrides(delay=DelaySpec(2)), 5.0, "alternating")
    model = compile_model(varied)
    eq = misaligned_equilibrium(model, a.target, delay=2)
    undelayed = misaligned_equilibrium(model, a.target, delay=0)
    assert np.linalg.norm(eq.velocity) < 0.9 * np.linalg.norm(undelayed.velocity)
    traj = simulate(model, stride=100)
    sim_velocity = (traj.p[-1].mean(axis=0) - traj.p[-2].mean(axis=0)) / (traj.t[-1] - traj.t[-2])
    # after 60 s the slowest mode (0.24 1/s at this delay) leaves ~1e-6 of the transient
    assert sim_velocity == pytest.approx(eq.velocity, rel=1e-4)
    assert orientation_errors_deg(model, traj.p[-1]) == pytest.approx(orientation_errors_deg(model, eq.positions),
                                                                      abs=1e-4)


def test_misalign_rotates_only_the_orientation_agents_and_keeps_the_spec_valid() -> None:
    spec = load_spec(SPECS / "tetrahedron_3d.toml")
    base = replace(spec, agents=tuple(replace(ag, frame_rpy_deg=(10.0, 0.0, 30.0)) if ag.id == 3 else ag
                                      for ag in spec.agents))
    varied = misalign(base, 2.0, "alternating")
    frames = {ag.id: (ag.frame_rpy_deg, ag.allow_misaligned) for ag in varied.agents}
    assert frames == {1: ((0.0, 0.0, 2.0), True), 2: ((0.0, 0.0, -2.0), True), 3: ((10.0, 0.0, 30.0), False),
                      4: ((0.0, 0.0, 2.0), True)}
    assert misalign(base, 0.0, "alternating") is base
