"""The compiled hot path (formation/native.py): used only when built from the current sources, and
the same numbers as pure Python.

The overlay tests copy the packages (and the overlay ``install.sh`` built) into a temporary tree
and import from there in a fresh interpreter, so the real tree is never edited. The run test
starts ``formation run`` twice, pure (``FORMATION_NATIVE=0``) and compiled (``=1``: every process
started through the CLI refuses to run without the overlay), and compares both with the reference.
A build of a copy whose compiled module no longer type-checks must fail with one line, and leave
no overlay behind.
"""

from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from formation import native
from tests.distributed_support import formation, free_port, new_run_id, reference, summary, trajectory, write_spec


def _require_overlay() -> None:
    """Skip where the overlay cannot exist; fail where install.sh should have built it."""
    state = native.status()
    if state.active:
        return
    if state.reason == "stale":
        pytest.skip("the compiled overlay is stale (a source changed since the build): formation native build")
    if state.reason == "disabled":
        pytest.skip("FORMATION_NATIVE=0 in this environment")
    if shutil.which("cc") and importlib.util.find_spec("mypyc"):
        pytest.fail(f"a C compiler and mypyc are here, so install.sh builds the overlay, but: {state.detail}")
    pytest.skip(f"no C compiler or no mypyc: {state.detail}")


def _tree(tmp: Path, with_overlay: bool) -> Path:
    """A copy of the fingerprinted packages (and of the built overlay) under ``tmp``."""
    root = tmp / "tree"
    for package in native.PACKAGES:
        shutil.copytree(native.ROOT / package, root / package, ignore=shutil.ignore_patterns("__pycache__"))
    if with_overlay:
        shutil.copytree(native.OVERLAY, root / native.OVERLAY.relative_to(native.ROOT))
    return root


def _probe(root: Path, env: dict[str, str] | None = None) -> list[str]:
    """``reason`` of the overlay and the file ``protocol.agent`` was imported from, in a fresh
    interpreter that imports the packages under ``root``."""
    code = ("from formation import native; import protocol.agent, formation.sensing; "
            "print(native.status().reason); print(protocol.agent.__file__); print(formation.sensing.__file__)")
    environment = {k: v for k, v in os.environ.items() if k != native.ENV} | {"PYTHONPATH": str(root)} | (env or {})
    done = subprocess.run([sys.executable, "-c", code], cwd=root, env=environment,
                          capture_output=True, text=True, timeout=60, check=True)
    return done.stdout.splitlines()


def test_fingerprint_covers_every_source_of_the_packages(tmp_path: Path) -> None:
    root = _tree(tmp_path, with_overlay=False)
    before = native.fingerprint(root)
    assert before == native.fingerprint(root)  # deterministic
    law = root / "formation" / "laws" / "bearing.py"  # a module that is not compiled, in a subpackage
    law.write_text(law.read_text() + "\n# an edit\n")
    assert native.fingerprint(root) != before


def test_without_a_build_the_sources_run(tmp_path: Path) -> None:
    root = _tree(tmp_path, with_overlay=False)
    reason, agent, sensing = _probe(root)
    assert reason == "not built"
    assert agent == str(root / "protocol" / "agent.py")
    assert sensing == str(root / "formation" / "sensing.py")


def test_a_fresh_overlay_is_used_and_an_edit_turns_it_off(tmp_path: Path) -> None:
    _require_overlay()
    root = _tree(tmp_path, with_overlay=True)
    overlay = root / native.OVERLAY.relative_to(native.ROOT)
    reason, agent, sensing = _probe(root)
    assert reason == "native"
    assert Path(agent).parent == overlay / "protocol"
    assert agent.endswith(".so")
    assert Path(sensing).parent == overlay / "formation"
    assert sensing.endswith(".so")
    assert _probe(root, {native.ENV: "0"})[:2] == ["disabled", str(root / "protocol" / "agent.py")]
    metrics = root / "formation" / "metrics.py"  # not compiled: still part of what the build saw
    metrics.write_text(metrics.read_text() + "\n# an edit after the build\n")
    reason, agent, _ = _probe(root)
    assert reason == "stale"
    assert agent == str(root / "protocol" / "agent.py")


@pytest.mark.parametrize(("value", "expected"), [
    ("yes", "FORMATION_NATIVE='yes': expected 0 (pure Python), 1 (compiled, required) or unset"),
    ("1", "FORMATION_NATIVE=1 but the compiled overlay is unusable: no compiled overlay in"),
])
def test_a_bad_or_unmet_setting_stops_the_cli_with_one_line(tmp_path: Path, value: str, expected: str) -> None:
    root = _tree(tmp_path, with_overlay=False)  # (no overlay: FORMATION_NATIVE=1 cannot be met)
    code = "import sys; from formation.cli import main; sys.exit(main(sys.argv[1:]))"
    for command, prefix in ((["check", "specs/none.toml"], "formation: error: "), (["native"], "")):
        done = subprocess.run([sys.executable, "-c", code, *command], cwd=root, capture_output=True, text=True,
                              timeout=60, env={**os.environ, "PYTHONPATH": str(root), native.ENV: value})
        assert done.returncode == 2
        assert done.stdout == ""
        lines = done.stderr.splitlines()
        assert len(lines) == 1
        assert lines[0].startswith(f"{prefix}{expected}" if prefix else "pure Python (")
        assert expected in lines[0]


def test_native_status_command_says_which(tmp_path: Path) -> None:
    done = subprocess.run(formation("native"), capture_output=True, text=True, timeout=60,
                          env={**os.environ, native.ENV: "0"})
    assert done.returncode == 0, done.stderr
    assert done.stdout == "pure Python (disabled): FORMATION_NATIVE=0\n"


@pytest.mark.slow
def test_pure_and_compiled_runs_equal_the_reference_bit_for_bit(tmp_path: Path) -> None:
    _require_overlay()
    spec = write_spec(tmp_path, "rectangle_2d", ticks=200, noise={"position_sigma": 0.05}, delay={"steps": 2},
                      loss={"probability": 0.2})
    ref = reference(spec)
    for setting in ("0", "1"):
        out = tmp_path / f"out{setting}"
        args = ["run", str(spec), "--out", str(out), "--no-record", "--quiet", "--run-id", new_run_id("nat"),
                "--port", str(free_port())]
        done = subprocess.run(formation(*args), capture_output=True, text=True, timeout=120, check=False,
                              env={**os.environ, native.ENV: setting})
        assert done.returncode == 0, done.stderr
        _, p, _ = trajectory(out)
        np.testing.assert_array_equal(p, ref.p)
        s = summary(out)
        assert s["native"] is (setting == "1")
        assert sum(s["lost_readings"].values()) == int(ref.lost.sum()) > 0


@pytest.mark.slow
def test_a_failed_build_says_why_in_one_line_and_leaves_no_overlay(tmp_path: Path) -> None:
    root = _tree(tmp_path, with_overlay=False)
    samples = root / "protocol" / "samples.py"  # a compiled module that no longer type-checks
    samples.write_text(samples.read_text() + '\nBROKEN: int = "not an int"\n')
    code = "import sys; from formation.cli import main; sys.exit(main(['native', 'build']))"
    done = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "PYTHONPATH": str(root)})
    assert done.returncode == 4
    lines = done.stderr.splitlines()
    assert len(lines) == 1
    assert lines[0].startswith("formation: error: the mypyc build failed (exit 1): ")
    assert "protocol/samples.py" in lines[0]
    assert not (root / "build").exists()
