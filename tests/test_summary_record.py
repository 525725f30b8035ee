"""``summary.json`` is a typed record (``formation/summary.py``) with a published JSON Schema.

Every summary the suite writes is validated against the record after its test
(``tests/conftest.py``: ``every_summary_validates``); here, the schema in docs/ is the one the
records generate, and the check rejects what the contract forbids.
"""

from __future__ import annotations

import copy
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import msgspec
import pytest

import formation
from formation.summary import check, schema_text
from tests.conftest import ROOT, SPECS, spec_dict
from tests.worker_ports import worker_ports
from transport.processes import free_port


def test_the_published_schema_is_the_records() -> None:
    assert (ROOT / "docs" / "summary.schema.json").read_text() == schema_text(), \
        "regenerate it: python -c 'from formation.summary import schema_text; print(schema_text(), end=\"\")'"


@pytest.fixture(scope="module")
def reference() -> dict[str, Any]:
    return dict(formation.simulate(SPECS / "rectangle_2d.toml", ticks=50).summary)


def test_a_reference_summary_is_valid(reference: dict[str, Any], tmp_path: Path) -> None:
    check(json.loads(json.dumps(reference)))


@pytest.mark.parametrize(("change", "message"), [
    (lambda s: s.update(ticks="50"), "Expected `int`, got `str` - at `$.ticks`"),
    (lambda s: s.pop("converged"), "missing required field `converged`"),
    (lambda s: s.update(typo=1), "unknown field `typo`"),
    (lambda s: s.update(backend="zenohh"), "at `$.backend`"),
], ids=["type", "missing", "unknown", "literal"])
def test_the_check_rejects_what_the_contract_forbids(reference: dict[str, Any], change: Any, message: str) -> None:
    bad = copy.deepcopy(reference)
    change(bad)
    with pytest.raises(msgspec.ValidationError, match=message.replace("$", r"\$").replace("`", ".")):
        check(bad)


@pytest.mark.slow
def test_a_real_time_summary_is_valid_and_a_fraction_above_one_is_not(write_spec: Any, tmp_path: Path) -> None:
    doc = spec_dict("rectangle_2d")
    doc["run"].update(duration=0.5, mode="realtime")
    out = tmp_path / "out"
    done = subprocess.run([sys.executable, "-m", "formation", "run", str(write_spec(doc)), "--out", str(out),
                           "--no-record", "--quiet", "--port", str(free_port(within=worker_ports(25400, 25999)))],
                          capture_output=True, text=True, timeout=120)  # (generous: 6 processes, a loaded machine)
    assert done.returncode == 0, done.stderr
    summary = json.loads((out / "summary.json").read_text())
    check(summary)
    bad = copy.deepcopy(summary)
    bad["timing"]["stale_command_fraction"] = 1.018  # what a diverged run once reported
    with pytest.raises(msgspec.ValidationError, match=r"fraction in \[0, 1\], got 1.018"):
        check(bad)
