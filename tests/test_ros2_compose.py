"""``formation compose --ros2``: the stack gains a ``ros2`` service running the live bridge."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest
import yaml

from tests.conftest import SPECS

Cli = Callable[..., tuple[int, str, str]]
RECT = str(SPECS / "rectangle_2d.toml")


def test_compose_with_ros2_adds_the_bridge_service(cli: Cli) -> None:
    from formation.cli import build_parser
    from ros2.commands import cmd_ros2

    code, out, err = cli("compose", RECT, "--ros2", "--ros2-domain", "5", "--run-id", "r2")
    assert code == 0, err
    doc = yaml.safe_load(out)
    service = doc["services"]["ros2"]
    assert service["depends_on"] == ["router"]
    command = service["command"]
    assert command[:2] == ["ros2", "/specs/rectangle_2d.toml"]
    args = build_parser().parse_args(command)  # the service's command line is one the CLI accepts
    assert args.handler is cmd_ros2
    assert (args.connect, args.run_id, args.domain) == (["tcp/router:7447"], "r2", 5)
    assert doc["services"]["coordinator"]["command"][doc["services"]["coordinator"]["command"].index("--run-id") + 1] \
        == "r2"
    assert "--ros2 --ros2-domain 5" in out.splitlines()[0]


def test_compose_without_ros2_has_no_bridge(cli: Cli) -> None:
    code, out, _ = cli("compose", RECT)
    assert code == 0
    assert "ros2" not in yaml.safe_load(out)["services"]


@pytest.mark.parametrize(("flags", "needle"), [
    (("--ros2", "--secure"), "--ros2"),
    (("--ros2", "--ros2-domain", "233"), "--ros2-domain"),
    (("--ros2-domain", "4"), "only with --ros2"),
])
def test_bad_ros2_flags_of_compose_are_exit_2(cli: Cli, tmp_path: Path, flags: tuple[str, ...], needle: str) -> None:
    code, out, err = cli("compose", RECT, "--out", str(tmp_path / "c.yml"), *flags)
    assert code == 2
    assert out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1
    assert needle in lines[0]
    assert not (tmp_path / "c.yml").exists()
