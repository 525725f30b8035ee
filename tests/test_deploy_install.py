"""The Dockerfile's install step, replayed without Docker.

There is no Docker engine on the test machines, so this test does what ``docker build`` would do
with the Dockerfile, step by step: it checks that the base image's Python is this interpreter's
minor version, copies the build context the way Docker does (honouring ``.dockerignore``) into a
temporary directory standing for ``WORKDIR``, creates a clean virtual environment standing for
the base image's interpreter, applies the ``ENV`` lines and runs every ``RUN`` line verbatim (minus
BuildKit ``--mount`` flags) with that environment's ``bin`` first on ``PATH``. Then the image's
``ENTRYPOINT`` must work: ``formation check specs/rectangle_2d.toml`` exits 0 and prints exactly
what the development install prints, and ``formation --help`` offers the same subcommands, so a
package left out of the wheel is caught. ``HOME`` points into the temporary directory (Rerun's
analytics setting is written there, and checked); pip's cache is the user's usual one, and pip
does not byte-compile (``PIP_COMPILE=0``: the image's build does, this replay need not).
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import venv
from dataclasses import dataclass, field
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DEV_FORMATION = Path(sys.executable).with_name("formation")


@dataclass
class Dockerfile:
    """The instructions of a (single-stage) Dockerfile this test knows how to replay."""

    base: str = ""
    env: dict[str, str] = field(default_factory=dict)
    workdir: str = "/"
    copies: list[tuple[str, str]] = field(default_factory=list)
    runs: list[str] = field(default_factory=list)
    entrypoint: list[str] = field(default_factory=list)


def parse_dockerfile(text: str) -> Dockerfile:
    """Parse the instructions; anything this replay cannot honour fails the test (it would be untested)."""
    joined = re.sub(r"\\\n", " ", "\n".join(line for line in text.splitlines() if not line.lstrip().startswith("#")))
    df = Dockerfile()
    for line in joined.splitlines():
        if not line.strip():
            continue
        word, _, rest = line.strip().partition(" ")
        rest = rest.strip()
        op = word.upper()
        if op == "FROM":
            assert not df.base, "multi-stage Dockerfile: extend this test"
            df.base = rest
        elif op == "ENV":
            for item in shlex.split(rest):
                key, sep, value = item.partition("=")
                assert sep, f"ENV without '=': {item!r}"
                df.env[key] = value
        elif op == "WORKDIR":
            df.workdir = rest
        elif op == "COPY":
            src, dst = shlex.split(rest)
            df.copies.append((src, dst))
        elif op == "RUN":
            flags = re.match(r"^((?:--\S+\s+)*)(.*)$", rest)
            assert flags is not None
            assert all(f.startswith("--mount=type=cache") for f in flags.group(1).split()), rest
            df.runs.append(flags.group(2))
        elif op == "ENTRYPOINT":
            df.entrypoint = list(json.loads(rest))  # exec form: a JSON list of strings
        elif op in ("CMD", "LABEL", "EXPOSE"):
            continue
        else:
            raise AssertionError(f"Dockerfile instruction {op} is not replayed by this test")
    return df


def dockerignore_rules(text: str) -> list[tuple[bool, re.Pattern[str]]]:
    """``.dockerignore`` lines as (negated, regex) in order; ``*`` stays in one path element, ``**`` spans."""
    rules: list[tuple[bool, re.Pattern[str]]] = []
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        negate = line.startswith("!")
        pattern = os.path.normpath(line.lstrip("!").strip()).lstrip("/")
        regex = ""
        k = 0
        while k < len(pattern):
            if pattern.startswith("**/", k):
                regex += "(?:.*/)?"
                k += 3
            elif pattern.startswith("**", k):
                regex += ".*"
                k += 2
            elif pattern[k] == "*":
                regex += "[^/]*"
                k += 1
            elif pattern[k] == "?":
                regex += "[^/]"
                k += 1
            else:
                regex += re.escape(pattern[k])
                k += 1
        rules.append((negate, re.compile(f"^{regex}$")))
    return rules


def ignored(rel: str, rules: list[tuple[bool, re.Pattern[str]]]) -> bool:
    """Docker's rule: the last matching pattern wins; a pattern matching a parent directory matches."""
    parts = rel.split("/")
    prefixes = ["/".join(parts[: k + 1]) for k in range(len(parts))]
    result = False
    for negate, regex in rules:
        if any(regex.match(p) for p in prefixes):
            result = not negate
    return result


def copy_context(src: Path, dst: Path, rules: list[tuple[bool, re.Pattern[str]]]) -> list[str]:
    """Copy the build context ``src`` to ``dst`` as ``COPY . .`` would; returns the copied files."""
    can_prune = not any(neg for neg, _ in rules)
    copied: list[str] = []
    for dirpath, dirnames, filenames in os.walk(src):
        rel_dir = Path(dirpath).relative_to(src).as_posix()
        prefix = "" if rel_dir == "." else rel_dir + "/"
        if can_prune:
            dirnames[:] = sorted(d for d in dirnames if not ignored(prefix + d, rules))
        for name in sorted(filenames):
            rel = prefix + name
            if ignored(rel, rules):
                continue
            target = dst / rel
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(Path(dirpath) / name, target)
            copied.append(rel)
    return copied


def subcommands(help_text: str) -> list[str]:
    """Subcommand names from ``formation --help`` (the indented ``name  help`` lines)."""
    block = help_text.split("positional arguments:", 1)[1].split("options:", 1)[0]
    return sorted(m.group(1) for m in re.finditer(r"^ {4}(\w[\w-]*)\s{2,}", block, re.MULTILINE))


def test_dockerignore_rules_follow_docker_semantics() -> None:
    rules = dockerignore_rules("# c\n.git\n**/__pycache__\n*.egg-info\nruns\n!runs/keep.txt\n/build\n")
    assert ignored(".git/config", rules)
    assert ignored("formation/__pycache__/x.pyc", rules)
    assert ignored("__pycache__/x.pyc", rules)
    assert ignored("formation_emulator.egg-info/PKG-INFO", rules)
    assert not ignored("sub/formation.egg-info", rules)  # `*` stays at the top level
    assert ignored("runs/a/summary.json", rules)
    assert not ignored("runs/keep.txt", rules)
    assert ignored("build/lib/x.py", rules)
    assert not ignored("formation/spec.py", rules)
    assert not ignored("specs/rectangle_2d.toml", rules)


def test_dockerfile_parses_into_the_documented_steps() -> None:
    df = parse_dockerfile((ROOT / "Dockerfile").read_text())
    assert re.fullmatch(r"python:3\.11-slim", df.base)
    assert df.copies == [(".", ".")]
    assert df.runs == ["pip install .", "rerun analytics disable"]
    assert df.entrypoint == ["formation"]


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_dockerfile_install_step_in_a_clean_venv(tmp_path: Path) -> None:
    df = parse_dockerfile((ROOT / "Dockerfile").read_text())
    base = re.fullmatch(r"python:(\d+)\.(\d+)-slim", df.base)
    assert base is not None, df.base
    if (int(base.group(1)), int(base.group(2))) != sys.version_info[:2]:
        pytest.skip(f"the Dockerfile's base is Python {base.group(1)}.{base.group(2)}, "
                    f"this interpreter is {sys.version_info.major}.{sys.version_info.minor}")

    workdir = tmp_path / "image" / df.workdir.lstrip("/")
    workdir.mkdir(parents=True)
    rules = dockerignore_rules((ROOT / ".dockerignore").read_text())
    for src, dst in df.copies:
        copied = copy_context(ROOT / src, workdir / dst, rules)
        assert "pyproject.toml" in copied
        assert "specs/rectangle_2d.toml" in copied
        if (ROOT / "README.md").is_file():  # pyproject.toml's readme
            assert "README.md" in copied
        assert not any(p.startswith(("tests/", ".git/")) or "__pycache__" in p for p in copied)

    env_dir = tmp_path / "venv"
    venv.EnvBuilder(with_pip=True, clear=True).create(env_dir)  # stands for the base image's Python
    home = tmp_path / "home"
    home.mkdir()
    pip_cache = os.environ.get("PIP_CACHE_DIR") or str(Path.home() / ".cache" / "pip")
    env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "PYTHONPATH", "PYTHONHOME")}
    env.update(df.env)
    env.update(PATH=f"{env_dir / 'bin'}{os.pathsep}/usr/bin:/bin", HOME=str(home), PIP_CACHE_DIR=pip_cache,
               XDG_CONFIG_HOME=str(home / ".config"), XDG_DATA_HOME=str(home / ".local" / "share"))
    # pip's byte-compiling of every installed module is half of the step (23 vs 43-50 s, measured) and
    # checks nothing here: the image's imports below, and the development suite, compile the project.
    # (PIP_COMPILE=0, not PIP_NO_COMPILE=1: pip reads the latter as --compile.)
    env["PIP_COMPILE"] = "0"
    # keep this machine's pip settings (index mirrors) although HOME moved
    user_pip_conf = Path.home() / ".config" / "pip" / "pip.conf"
    if "PIP_CONFIG_FILE" not in env and user_pip_conf.is_file():
        env["PIP_CONFIG_FILE"] = str(user_pip_conf)
    for command in df.runs:
        step = subprocess.run(["sh", "-c", command], cwd=workdir, env=env, capture_output=True, text=True,
                              timeout=540)
        assert step.returncode == 0, f"RUN {command} failed:\n{step.stdout[-3000:]}\n{step.stderr[-3000:]}"

    # The image's entrypoint resolves to the clean environment's script, importing the installed copy.
    exe = shutil.which(df.entrypoint[0], path=env["PATH"])
    assert exe == str(env_dir / "bin" / df.entrypoint[0])
    where = subprocess.run([str(env_dir / "bin" / "python"), "-c",
                            "import formation, deploy, coordinator, agents; print(formation.__file__)"],
                           cwd=tmp_path, env=env, capture_output=True, text=True, timeout=60)
    assert where.returncode == 0, where.stderr
    assert Path(where.stdout.strip()).is_relative_to(env_dir), where.stdout

    check = subprocess.run([exe, "check", "specs/rectangle_2d.toml"], cwd=workdir, env=env,
                           capture_output=True, text=True, timeout=120)
    assert check.returncode == 0, check.stderr
    dev_check = subprocess.run([str(DEV_FORMATION), "check", "specs/rectangle_2d.toml"], cwd=ROOT,
                               capture_output=True, text=True, timeout=120)
    assert dev_check.returncode == 0, dev_check.stderr
    assert check.stdout == dev_check.stdout

    image_help = subprocess.run([exe, "--help"], cwd=workdir, env=env, capture_output=True, text=True, timeout=60)
    dev_help = subprocess.run([str(DEV_FORMATION), "--help"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert image_help.returncode == 0, image_help.stderr
    assert dev_help.returncode == 0, dev_help.stderr
    assert subcommands(image_help.stdout) == subcommands(dev_help.stdout)
    assert {"check", "simulate", "compose"} <= set(subcommands(image_help.stdout))

    # the same code in both, and `formation info` says where each one imports it from
    image_info = json.loads(subprocess.run([exe, "info", "--json"], cwd=workdir, env=env, capture_output=True,
                                           text=True, timeout=60, check=True).stdout)
    dev_info = json.loads(subprocess.run([str(DEV_FORMATION), "info", "--json"], cwd=ROOT, capture_output=True,
                                         text=True, timeout=60, check=True).stdout)
    assert (image_info["install"], dev_info["install"]) == ("installed package", "editable checkout")
    assert image_info["code"] == dev_info["code"] == "pure Python"
    assert Path(image_info["location"]).is_relative_to(env_dir)

    analytics = subprocess.run([str(env_dir / "bin" / "rerun"), "analytics", "config"], env=env,
                               capture_output=True, text=True, timeout=60)
    assert analytics.returncode == 0, analytics.stderr
    assert '"analytics_enabled": false' in analytics.stdout
    assert str(home) in analytics.stdout
