"""A long run's recording as segments: ``recording.rrd``, ``recording.001.rrd``, ``recording.002.rrd`` ...

Rerun's file sink keeps, for every chunk it has written, an entry of the file's manifest (the
footer it writes when the stream is closed): about 2 kB per chunk for the recorder's chunks, so
the writer's memory grows with the run (+32 MB in 5 minutes of 10 agents in real time,
rerun-sdk 0.47) and is given back only when the file is closed. :class:`SegmentedStream` closes
the file after :data:`SEGMENT_CHUNKS` chunks and goes on in the next segment, with the same
recording id: the writer's memory is bounded, and the segments are one recording. ``formation
view`` opens them together; ``rerun rrd merge recording*.rrd -o one.rrd`` joins them into one
file. A run shorter than a segment (all but the longest) writes ``recording.rrd`` alone, as
before.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import rerun as rr

#: Chunks (``send_columns`` and ``log`` calls) per segment: about 11 MB of manifest at the end of one
#: (the recorder's chunks): 86 s of 10 agents in real time at dt = 0.01 s (58 chunks/s).
SEGMENT_CHUNKS = 5000


def segment_path(path: Path, k: int) -> Path:
    """Segment ``k`` of the recording at ``path``: ``path`` itself for k = 0, else ``<stem>.<k:03d>.rrd`` beside it."""
    if k < 0:
        raise ValueError(f"segment number: expected >= 0, got {k}")
    return path if k == 0 else path.with_name(f"{path.stem}.{k:03d}{path.suffix}")


def segments_of(path: Path) -> list[Path]:
    """The segments of the recording at ``path`` that exist, in order (empty if ``path`` does not)."""
    if not path.is_file():
        return []
    pattern = re.compile(rf"{re.escape(path.stem)}\.(\d{{3,}}){re.escape(path.suffix)}")
    numbered = sorted((int(m.group(1)), p) for p in path.parent.iterdir() if (m := pattern.fullmatch(p.name)))
    return [path, *(p for _, p in numbered)]


def remove_later_segments(path: Path) -> None:
    """Delete the segments after the first of the recording at ``path`` (an earlier run's, when a
    new recording is written into the same directory)."""
    for stale in segments_of(path)[1:]:
        stale.unlink()


class SegmentedStream:
    """A recording stream (the calls the recorder makes) that moves on to the next segment file when full.

    ``rec`` is the run's :class:`rerun.RecordingStream`, writing ``path`` (and streaming to the viewer
    at ``live_url``, if given). :meth:`rotate_if_full`, called between batches, points the same
    stream at the next segment file once the current one holds ``segment_chunks`` chunks: Rerun
    then finishes the old file (its footer) and frees its manifest. It returns whether it did, so
    that the caller can log its static layer again (each segment then opens on its own too). One
    stream for all segments: a new stream per segment would cost 0.35 MB that Rerun never gives
    back (1.7 MB with a default blueprint).
    """

    def __init__(self, rec: rr.RecordingStream, path: Path, live_url: str | None = None,
                 segment_chunks: int = SEGMENT_CHUNKS) -> None:
        if segment_chunks < 1:
            raise ValueError(f"segment_chunks: expected >= 1, got {segment_chunks}")
        self._rec, self.path, self.live_url, self.segment_chunks = rec, path, live_url, segment_chunks
        remove_later_segments(path)  # (an earlier run into the same directory)
        self.segment = 0
        self.chunks = 0  # chunks in the current segment
        self._name: str | None = None

    @property
    def segment_file(self) -> Path:
        return segment_path(self.path, self.segment)

    def send_columns(self, *args: Any, **kwargs: Any) -> None:
        self.chunks += 1
        self._rec.send_columns(*args, **kwargs)

    def log(self, *args: Any, **kwargs: Any) -> None:
        self.chunks += 1
        self._rec.log(*args, **kwargs)

    def set_time(self, *args: Any, **kwargs: Any) -> None:
        self._rec.set_time(*args, **kwargs)

    def send_recording_name(self, name: str) -> None:
        self._name = name
        self._rec.send_recording_name(name)

    def flush(self) -> None:
        self._rec.flush()

    def disconnect(self) -> None:
        self._rec.disconnect()

    def rotate_if_full(self) -> bool:
        """Finish the current segment and go on in the next if it holds ``segment_chunks`` chunks."""
        if self.chunks < self.segment_chunks:
            return False
        import rerun as rr

        self._rec.flush()
        self.segment += 1
        self.chunks = 0
        sinks: list[Any] = [rr.FileSink(str(self.segment_file))]
        if self.live_url is not None:
            sinks.append(rr.GrpcSink(self.live_url))
        self._rec.set_sinks(*sinks)
        if self._name is not None:
            self._rec.send_recording_name(self._name)
        return True
