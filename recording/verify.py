"""Verifying ``.rrd`` files with ``rerun rrd verify`` (the CLI that ships with rerun-sdk)."""

from __future__ import annotations

import subprocess
from collections.abc import Sequence
from pathlib import Path

from formation.errors import FormationError, RunError, stderr_line
from recording.stream import rerun_executable

#: Seconds a merge or a verification may take before it is considered hung.
CLI_TIMEOUT_S = 300.0


def _run_cli(args: Sequence[str], what: str) -> None:
    cmd = [str(rerun_executable()), *args]
    try:
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=CLI_TIMEOUT_S, check=False,
                              stdin=subprocess.DEVNULL)
    except subprocess.TimeoutExpired:
        raise RunError(f"{what}: rerun CLI timed out after {CLI_TIMEOUT_S:.0f} s") from None
    if done.returncode != 0:
        lines = [ln for ln in (done.stderr or done.stdout).splitlines() if ln.strip()]
        reason = lines[-1].strip() if lines else f"exit code {done.returncode}"
        raise RunError(f"{what}: {reason}")


def verify_recording(path: Path) -> None:
    """Run ``rerun rrd verify`` on ``path``; :class:`~formation.errors.RunError` if it fails."""
    _run_cli(["rrd", "verify", str(path)], f"verify {path}")


def salvage_recording(path: Path) -> bool:
    """Make a recording whose writer died (never finished: no footer, maybe a cut last message)
    a valid one holding everything that could be read: ``rerun rrd merge`` rewrites the readable
    prefix, which then replaces ``path``. Returns whether anything was done (False: it verifies
    as it is). :class:`~formation.errors.RunError` if even that fails (``path`` is left as it was).
    """
    try:
        verify_recording(path)
        return False
    except RunError:
        pass
    tmp = path.with_name(f".{path.name}.salvage.rrd")
    try:
        _run_cli(["rrd", "merge", str(path), "-o", str(tmp)], f"salvage {path}")
        verify_recording(tmp)
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)
    return True


def salvage_if_unfinished(out: Path, who: str) -> None:
    """Salvage ``out/recording.rrd`` (:func:`salvage_recording`), or the last of its segments
    (:mod:`recording.segments`: the others were finished when the next began), unless
    ``out/summary.json`` says the recorder finished it; one line on stderr, prefixed with ``who``,
    when something was done or failed. Used after ``formation run`` and before ``formation view``
    (a recorder of a compose stack or of a hand-started run that was killed leaves its file unfinished)."""
    from formation.outputs import read_summary
    from recording.segments import segments_of

    try:
        status = read_summary(out).get("recording", {}).get("status", "")
    except (OSError, ValueError):
        status = ""  # no summary (the coordinator died too): check the file itself
    segments = segments_of(out / "recording.rrd")
    if status in ("complete", "incomplete", "none") or not segments:
        return
    path = segments[-1]
    try:
        if salvage_recording(path):
            why = f" ({status})" if status else ""
            stderr_line(f"{who}: the recording was not finished{why}; kept what was written: {path}")
    except FormationError as err:
        stderr_line(f"{who}: the unfinished recording could not be salvaged: {err}")
