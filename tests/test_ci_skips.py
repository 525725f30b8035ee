"""Under ``CI=true`` a skip is a failure that names its reason, unless it is on the allow-list
(tests/conftest.py ``ALLOWED_SKIPS``, docs/testing.md "Skips you may see"): a CI run cannot be green while
the browser, openssl or the namespaces it was meant to test were missing. A real pytest process
runs a file of two skipping tests with this suite's conftest as a plugin."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import ROOT

TESTS = '''
import pytest

def test_needs_openssl():
    pytest.skip("no openssl CLI to make test certificates")

def test_real_time():
    pytest.skip("the hypervisor stole 40 % of this machine's CPU time during the run")
'''


def run_pytest(tmp_path: Path, ci: str | None) -> subprocess.CompletedProcess[str]:
    (tmp_path / "test_skipping.py").write_text(TESTS)
    env = {k: v for k, v in os.environ.items() if k != "CI"}
    if ci is not None:
        env["CI"] = ci
    return subprocess.run([sys.executable, "-m", "pytest", "-p", "tests.conftest", "-q", "-rA",
                           "-p", "no:cacheprovider", str(tmp_path / "test_skipping.py")],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("ci", [None, "false"])
def test_outside_ci_skips_are_skips(tmp_path: Path, ci: str | None) -> None:
    done = run_pytest(tmp_path, ci)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "2 skipped" in done.stdout, done.stdout


def test_under_ci_a_skip_off_the_list_fails_with_its_reason(tmp_path: Path) -> None:
    done = run_pytest(tmp_path, "true")
    assert done.returncode == 1, done.stdout + done.stderr
    assert "1 failed, 1 skipped" in done.stdout, done.stdout
    failed = [ln for ln in done.stdout.splitlines() if ln.startswith("FAILED")]
    assert len(failed) == 1, done.stdout
    assert "test_needs_openssl" in failed[0], done.stdout
    assert "skipped under CI=true" in done.stdout
    assert "no openssl CLI to make test certificates" in done.stdout
