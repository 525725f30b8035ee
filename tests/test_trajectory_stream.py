"""``trajectory.stream``, the coordinator's append-only trajectory (pure: files only).

The file read back equals the rows written; cut anywhere (a process killed while writing), it
reads up to its last complete chunk; turned into ``trajectory.npz`` it is byte for byte the file
``np.savez`` writes for the same arrays (the trajectory's contract), in bounded memory.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from formation.outputs import TRAJECTORY, write_trajectory
from formation.trajectory_stream import STREAM, StreamWriter, count_rows, read_stream, salvage, to_npz

N, D = 3, 2


def rows(rng: np.random.Generator, m: int, k0: int) -> dict[str, Any]:
    return {"t": 0.01 * np.arange(k0, k0 + m), "p": rng.normal(size=(m, N, D)), "heading": rng.normal(size=(m, N))}


def write(path: Path, chunks: list[dict[str, Any]]) -> None:
    w = StreamWriter(path, np.array([4, 7, 9]), {"t": (), "p": (N, D), "heading": (N,)})
    for c in chunks:
        w.append(c)
    w.close()


def joined(chunks: list[dict[str, Any]]) -> dict[str, Any]:
    return {k: np.concatenate([c[k] for c in chunks]) for k in chunks[0]}


def test_read_back_equals_what_was_written(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    chunks = [rows(rng, m, k0) for m, k0 in ((1, 0), (25, 1), (0, 26), (7, 26))]
    write(tmp_path / STREAM, chunks)
    back, want = read_stream(tmp_path / STREAM), joined(chunks)
    assert list(back) == ["t", "p", "ids", "heading"]  # trajectory.npz's order
    np.testing.assert_array_equal(back["ids"], [4, 7, 9])
    for k, v in want.items():
        np.testing.assert_array_equal(back[k], v)
    assert count_rows(tmp_path / STREAM) == 33


def test_a_file_cut_anywhere_reads_up_to_its_last_complete_chunk(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    chunks = [rows(rng, m, 0) for m in (1, 4, 3)]
    full = tmp_path / "full"
    write(full, chunks)
    data = full.read_bytes()
    ends = []  # byte offsets where each chunk ends
    for i in range(len(chunks)):
        part = tmp_path / f"upto{i}"
        write(part, chunks[: i + 1])
        ends.append(part.stat().st_size)
    header = ends[0] - (12 + 8 * 1 * (1 + N * D + N))
    cut = tmp_path / "cut"
    for size in range(0, len(data) + 1):
        cut.write_bytes(data[:size])
        complete = sum(1 for e in ends if e <= size)
        want = sum(c["t"].shape[0] for c in chunks[:complete])
        assert count_rows(cut) == want, size
        if size >= header:
            np.testing.assert_array_equal(read_stream(cut)["t"], joined(chunks[:complete])["t"] if complete
                                          else np.zeros(0))
    # a chunk whose bytes were damaged ends the readable part too (its CRC)
    damaged = bytearray(data)
    damaged[ends[1] - 3] ^= 0xFF
    cut.write_bytes(bytes(damaged))
    assert count_rows(cut) == 1


def test_to_npz_is_byte_for_byte_np_savez_of_the_rows(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    chunks = [rows(rng, m, 0) for m in (1, 5000, 3, 9000)]  # more than READ_ROWS in a chunk and in all
    write(tmp_path / STREAM, chunks)
    assert to_npz(tmp_path / STREAM, tmp_path / "ours.npz") == 14004
    want = joined(chunks)
    np.savez(tmp_path / "numpy.npz", t=want["t"], p=want["p"], ids=np.array([4, 7, 9]), heading=want["heading"])
    assert (tmp_path / "ours.npz").read_bytes() == (tmp_path / "numpy.npz").read_bytes()
    write_trajectory(tmp_path, want["t"], want["p"], np.array([4, 7, 9]), {"heading": want["heading"]})
    assert (tmp_path / "ours.npz").read_bytes() == (tmp_path / TRAJECTORY).read_bytes()


def test_salvage_turns_the_stream_into_the_trajectory_and_removes_it(tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    chunks = [rows(rng, m, 0) for m in (1, 6)]
    assert salvage(tmp_path) is None  # no stream: nothing to do
    write(tmp_path / STREAM, chunks)
    with open(tmp_path / STREAM, "ab") as f:
        f.write(b"ROWS\x05\x00")  # a chunk cut short by a SIGKILL
    assert salvage(tmp_path) == 7
    assert not (tmp_path / STREAM).exists()
    with np.load(tmp_path / TRAJECTORY) as f:
        np.testing.assert_array_equal(f["p"], joined(chunks)["p"])


TO_NPZ = """
import sys, tempfile
from pathlib import Path
import numpy as np
from formation.trajectory_stream import StreamWriter, to_npz

def rss_mb():
    for line in open("/proc/self/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024

out = Path(tempfile.mkdtemp())
w = StreamWriter(out / "s", np.arange(1, 11), {"t": (), "p": (10, 2)})
p = np.ones((25, 10, 2))
for k in range(0, 180_000, 25):  # 30 minutes of 10 agents at dt = 0.01, in chunks of 25 rows
    w.append({"t": np.full(25, 0.01 * k), "p": p})
w.close()
base = rss_mb()
to_npz(out / "s", out / "trajectory.npz")
print(rss_mb() - base)
"""


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads VmRSS from /proc")
def test_to_npz_of_a_long_run_takes_bounded_memory() -> None:
    """180 000 rows of 10 agents are 29 MB of positions; turned into trajectory.npz piece by piece
    the process grows by a few MB at most."""
    done = subprocess.run([sys.executable, "-c", TO_NPZ], capture_output=True, text=True, timeout=120, check=False,
                          cwd=Path(__file__).resolve().parents[1])
    assert done.returncode == 0, done.stderr
    assert float(done.stdout) < 8.0, f"resident memory grew by {float(done.stdout):.1f} MB"
