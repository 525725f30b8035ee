"""Write a :class:`~formation.spec.FormationSpec` back to TOML (what ``load_spec`` reads).

Used to hand a sweep point's spec to ``formation run`` (the Zenoh backend) as a file.
``parse_spec(tomllib.loads(dump_spec(s)))`` equals ``s`` apart from ``source``: floats are written
with Python's round-trip ``repr``, strings as JSON strings (valid TOML basic strings).
"""

from __future__ import annotations

import json
from collections.abc import Sequence

from formation.law import LAWS
from formation.plugins import law_values
from formation.spec import FormationSpec


def _float(x: float) -> str:
    return repr(float(x))


def _vector(values: Sequence[float]) -> str:
    return "[" + ", ".join(_float(v) for v in values) + "]"


def _str(text: str) -> str:
    return json.dumps(text, ensure_ascii=False)


def _value(value: float | int | bool) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    return str(value) if isinstance(value, int) else _float(value)


def dump_spec(spec: FormationSpec) -> str:
    """The TOML text of ``spec`` (every section written out, defaults included)."""
    out = [f"name = {_str(spec.name)}", f"dimension = {spec.dimension}"]
    if spec.description:
        out.append(f"description = {_str(spec.description)}")
    for a in spec.agents:
        out += ["", "[[agents]]", f"id = {a.id}", f"position = {_vector(a.position)}"]
        if a.frame_deg is not None:
            out.append(f"frame_deg = {_float(a.frame_deg)}")
        if a.frame_rpy_deg is not None:
            out.append(f"frame_rpy_deg = {_vector(a.frame_rpy_deg)}")
        if a.allow_misaligned:
            out.append("allow_misaligned = true")
        if a.heading_deg is not None:
            out.append(f"heading_deg = {_float(a.heading_deg)}")
    for e in spec.edges:
        out += ["", "[[edges]]", f"agents = [{e.agents[0]}, {e.agents[1]}]", f"distance = {_float(e.distance)}"]
    for o in spec.orientation:
        out += ["", "[[orientation]]", f"agents = [{o.agents[0]}, {o.agents[1]}]", f"vector = {_vector(o.vector)}"]
    c, r = spec.control, spec.run
    law = LAWS.resolve(c.law, "control.law")[1]
    out += ["", "[control]", f"law = {_str(c.law)}"]
    for name, value in law_values(c, law.parameters).items():  # the law's parameters, and only those
        out.append(f"{name} = {_value(value)}")
    if c.max_speed is not None:
        out.append(f"max_speed = {_float(c.max_speed)}")
    out += ["", "[dynamics]", f"model = {_str(spec.dynamics.model)}"]
    out += [f"{name} = {_value(value)}" for name, value in spec.dynamics.parameters]
    out += ["", "[run]", f"dt = {_float(r.dt)}", f"duration = {_float(r.duration)}", f"seed = {r.seed}",
            f"mode = {_str(r.mode)}", f"on_agent_loss = {_str(r.on_agent_loss)}", f"tolerance = {_float(r.tolerance)}"]
    out += ["", "[noise]", f"position_sigma = {_float(spec.noise.position_sigma)}"]
    out += ["", "[delay]", f"steps = {spec.delay.steps}"]
    out += ["", "[loss]", f"probability = {_float(spec.loss.probability)}"]
    return "\n".join(out) + "\n"
