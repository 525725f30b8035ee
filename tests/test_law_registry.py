"""The laws' registry and the ``[control]`` section: names, user laws, entry points, one-line errors.

Pure unit tests (no processes): the registry (:mod:`formation.registry`) resolves registered ids,
dotted paths, ``.py`` files relative to the spec and installed entry points (a real
``*.dist-info`` on ``sys.path``, read by :mod:`importlib.metadata`); bad input is one line naming
the field, the value and what was expected.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from formation.errors import SpecError
from formation.law import LAWS, Law
from formation.model import compile_model
from formation.plugins import compass_of, law_of, load_spec, parse_spec, register_law
from formation.registry import Registry
from tests.conftest import SPECS, spec_dict
from tests.laws_for_tests import HalfDisplacement

WriteSpec = Callable[[dict[str, Any], str], Path]


def with_control(base: str, **control: Any) -> dict[str, Any]:
    doc = spec_dict(base)
    doc["control"] = control
    return doc


def error_of(doc: dict[str, Any]) -> str:
    with pytest.raises(SpecError) as info:
        parse_spec(doc)
    text = str(info.value)
    assert "\n" not in text
    return text


def test_the_default_law_is_the_paper_and_its_numbers_are_unchanged() -> None:
    spec = load_spec(SPECS / "rectangle_2d.toml")
    assert spec.control.law == "sun2017"
    assert type(law_of(spec)).__name__ == "Sun2017"
    assert law_of(spec).values == {"shape_gain": 1.0, "orientation_gain": 1.0}
    explicit = parse_spec(with_control("rectangle_2d", law="sun2017", shape_gain=1.0, orientation_gain=1.0))
    assert explicit.control == spec.control


@pytest.mark.parametrize(("control", "field", "message"), [
    ({"law": "displacment"}, "control.law", "unknown law 'displacment'; did you mean 'displacement'?"),
    ({"law": 3}, "control.law", "expected the name of a law, got 3"),
    ({"law": "displacement", "shape_gain": -1}, "control.shape_gain", "expected a number > 0, got -1"),
    ({"law": "displacement", "orientation_gain": 1.0}, "control.orientation_gain",
     "unknown key 'orientation_gain'; expected one of law, max_speed, shape_gain"),
    ({"law": "bearing", "shape_gian": 2.0}, "control.shape_gian",
     "unknown key 'shape_gian'; did you mean 'shape_gain'?"),
    ({"law": "no_such_module:Law"}, "control.law", "no module named 'no_such_module'"),
    ({"law": "tests.laws_for_tests:HalfDisplacment"}, "control.law",
     "has no attribute 'HalfDisplacment'; did you mean 'HalfDisplacement'?"),
    ({"law": "tests.laws_for_tests:Parameter"}, "control.law",
     "is not a law: expected a subclass of formation.law.Law"),
    ({"law": "missing.py:Law"}, "control.law", "no file"),
])
def test_bad_control_sections_are_one_line(control: dict[str, Any], field: str, message: str) -> None:
    text = error_of(with_control("rectangle_2d", **control))
    assert text.startswith(f"{field}: "), text
    assert message in text, text


def test_a_law_must_exist_in_the_spec_dimension() -> None:
    text = error_of(with_control("tetrahedron_3d", law="orientation-alignment"))
    assert text == "control.law: law 'orientation-alignment' exists in 2-D only, got dimension = 3"


def test_compass_follows_the_law_frames_and_assumption_1() -> None:
    """sun2017: only orientation agents need a compass; displacement: every agent."""
    doc = spec_dict("rectangle_2d")
    doc["agents"][2]["frame_deg"] = 30.0  # agent 3, not an orientation agent
    assert parse_spec(doc).control.law == "sun2017"  # fine under the paper's law (Lemma 2)
    doc["control"] = {"law": "displacement"}
    text = error_of(doc)
    assert text == ("agents[2].frame_deg: agent 3 must be aligned with the world frame (law 'displacement' needs a "
                    "compass on every agent), got 30.0; set allow_misaligned = true to study compass errors")
    doc["agents"][2]["allow_misaligned"] = True
    assert compass_of(parse_spec(doc)) == frozenset({1, 2, 3, 4})
    # frame defaults: random for agents without a compass, aligned for those with one
    paper = compile_model(load_spec(SPECS / "rectangle_2d.toml"))
    displacement = compile_model(parse_spec(with_control("rectangle_2d", law="displacement")))
    assert np.array_equal(displacement.frames, np.stack([np.eye(2)] * 4))
    assert np.array_equal(paper.frames[:2], np.stack([np.eye(2)] * 2))
    assert not np.allclose(paper.frames[2], np.eye(2))


def test_a_law_in_a_file_is_taken_relative_to_the_spec(tmp_path: Path, write_spec: WriteSpec) -> None:
    (tmp_path / "laws").mkdir()
    (tmp_path / "laws" / "mine.py").write_text(
        "from tests.laws_for_tests import HalfDisplacement\n\nclass Mine(HalfDisplacement):\n    pass\n")
    doc = with_control("rectangle_2d", law="laws/mine.py:Mine", shape_gain=2.0)
    spec = load_spec(write_spec(doc, "spec"))
    assert spec.control.law == f"{tmp_path / 'laws' / 'mine.py'}:Mine"  # canonical: absolute
    assert law_of(spec).values == {"shape_gain": 2.0}
    assert type(law_of(spec)).__mro__[1] is HalfDisplacement
    # a file that does not import is one line with where it broke
    (tmp_path / "laws" / "broken.py").write_text("x = 1\ny = 1 / 0\n")
    with pytest.raises(SpecError) as info:
        load_spec(write_spec(with_control("rectangle_2d", law="laws/broken.py:Mine"), "broken"))
    assert "importing" in str(info.value)
    assert "ZeroDivisionError" in str(info.value)
    assert "broken.py:2)" in str(info.value)


def test_dotted_paths_and_registered_laws(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """(The registration is undone afterwards: the registry is global, and a law left in it would
    show in every later test's ``formation laws``.)"""
    spec = parse_spec(with_control("rectangle_2d", law="tests.laws_for_tests:HalfDisplacement"))
    assert isinstance(law_of(spec), HalfDisplacement)
    before = LAWS.ids()
    monkeypatch.setattr(LAWS, "_entries", dict(LAWS._entries))
    monkeypatch.setattr(LAWS, "_classes", dict(LAWS._classes))
    assert "half-displacement-test" not in before
    register_law("half-displacement-test", HalfDisplacement)
    assert "half-displacement-test" in LAWS.ids()
    assert isinstance(law_of(parse_spec(with_control("rectangle_2d", law="half-displacement-test"))), HalfDisplacement)
    with pytest.raises(ValueError, match="already registered"):
        register_law("half-displacement-test", HalfDisplacement)
    with pytest.raises(ValueError, match="plain name"):
        register_law("a:b", HalfDisplacement)


def test_laws_from_installed_entry_points(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A package's ``[project.entry-points."formation.laws"]``: a real dist-info on sys.path."""
    info = tmp_path / "my_laws_pkg-1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: my-laws-pkg\nVersion: 1.0\n")
    (info / "entry_points.txt").write_text("[formation.laws]\nhalf = tests.laws_for_tests:HalfDisplacement\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    registry: Registry[Law] = Registry("law", Law, group="formation.laws", listing="`formation laws`")
    assert "half" in registry.ids()
    name, cls = registry.resolve("half", "control.law")
    assert (name, cls) == ("half", HalfDisplacement)
    assert [e.origin for e in registry.entries() if e.id == "half"] == ["entry point"]
    assert str(tmp_path) in sys.path


def test_formation_laws_lists_every_law_with_its_parameters(cli: Callable[..., tuple[int, str, str]]) -> None:
    code, out, _ = cli("laws")
    assert code == 0
    for name in ("sun2017", "displacement", "bearing", "orientation-alignment"):
        assert f"\n{name}  (" in f"\n{out}"
    assert "shape_gain = 1.0 1/(m^2 s)" in out  # the paper's k_s with its unit
    assert ("orientation-alignment  (2-D; compass on the orientation agents; exchanged state: 4/6/8 floats for "
            "1/2/3 neighbours)") in out
    assert "displacement  (2-D, 3-D; compass on every agent; exchanged state: none)" in out
    code, out, _ = cli("laws", "--json")
    import json

    listed = {law["name"]: law for law in json.loads(out)}
    assert listed["bearing"]["compass"] == "every-agent"
    assert [p["name"] for p in listed["orientation-alignment"]["parameters"]] == ["shape_gain", "orientation_gain"]


def test_formation_check_reports_the_law_and_its_own_rate(write_spec: WriteSpec,
                                                          cli: Callable[..., tuple[int, str, str]]) -> None:
    code, out, _ = cli("check", str(write_spec(with_control("rectangle_2d", law="displacement"), "d")))
    assert code == 0
    assert "law             displacement, shape_gain = 1" in out
    assert "predicted local rate 2 1/s = lambda_min+(k (L x I), L the graph Laplacian)" in out
    code, _, err = cli("check", str(write_spec(with_control("rectangle_2d", law="displacment"), "bad")))
    assert code == 2
    assert err.strip().endswith("control.law: unknown law 'displacment'; did you mean 'displacement'? "
                                "(`formation laws` lists them; one of your own: 'package.module:Class' or "
                                "'file.py:Class')")
