"""MCAP recording that Foxglove opens, written by a thread of its own so no control path waits on disk.

Topics (JSON encoding, JSON schemas from `harvestd.foxglove`):

| topic | schema | what |
|---|---|---|
| `/joint_states` | `harvestd.JointState` | every servo tick (a `SampleSink` of the servo loop) |
| `/tf` | `foxglove.FrameTransforms` | base -> flange -> tcp, base -> camera |
| `/stems/cloud` | `foxglove.PointCloud` | the filtered stem cloud |
| `/scene` | `foxglove.SceneUpdate` | fitted stems, pick point, truss, gripper |
| `/camera/color` | `foxglove.CompressedImage` | colour frames, JPEG (every `record.image_every`-th) |
| `/events` | `foxglove.Log` | harvest events, and the recorder's own notices |

Producers only append to bounded deques: joint states (the bulk) to a ring that drops its oldest
samples when the writer falls behind, colour frames to a short one of their own, everything else to
a queue that drops its oldest entry when full; drops are counted and written as a warning on
`/events`. JPEG encoding and JSON happen on the writer thread. Chunks are closed at
`record.chunk_size` bytes or `record.max_chunk_age_s`, whichever comes first, and every write goes to
the OS at once (the file is unbuffered), so a killed daemon leaves a file readable up to its last
complete chunk; a clean close writes the summary (index, statistics).

A disk that fails (full, gone) stops the recording, never the run: a warning is logged, and on close
the file is cut back to its last complete chunk and ended there (no summary: readers read it from the
start), where the disk allows; `incomplete` says what the file holds.
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import os
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
from mcap.data_stream import RecordBuilder
from mcap.records import DataEnd, Footer
from mcap.writer import MCAP0_MAGIC, CompressionType, Writer
from numpy.typing import ArrayLike, NDArray

from harvestd import foxglove
from harvestd.config import RecordConfig, ToolConfig
from harvestd.errors import HarvestdError
from harvestd.vision.stems import StemCurve

if TYPE_CHECKING:
    from harvestd.servo.messages import ServoSample

log = logging.getLogger(__name__)

TOPICS = {
    "/joint_states": "harvestd.JointState",
    "/tf": "foxglove.FrameTransforms",
    "/stems/cloud": "foxglove.PointCloud",
    "/scene": "foxglove.SceneUpdate",
    "/camera/color": "foxglove.CompressedImage",
    "/events": "foxglove.Log",
}
SAMPLE_CAPACITY = 4096  # ~33 s of servo ticks
MESSAGE_CAPACITY = 256  # other messages waiting for the writer
IMAGE_CAPACITY = 8  # colour frames waiting for JPEG encoding (~1 MB each, raw)
WRITER_POLL_S = 0.02
JPEG_QUALITY = 85


class RecordingError(HarvestdError):
    """The recording file cannot be created."""


class _RecordFile:
    """The recording's file without a buffer: each write reaches the OS whole or raises, so what is on disk is
    known, and a write that failed half-way can be cut off (`seal`)."""

    def __init__(self, fd: int) -> None:
        self._fd = fd
        self._position = 0  # bytes written by whole writes

    def write(self, data: bytes) -> int:
        view = memoryview(data)
        while view:
            view = view[os.write(self._fd, view) :]
        self._position += len(data)
        return len(data)

    def tell(self) -> int:
        return self._position

    def flush(self) -> None:
        """Nothing to do: every write has reached the OS."""

    def seal(self, offset: int) -> None:
        """Cut the file back to `offset` (the end of a chunk) and end the data there, with no summary."""
        os.ftruncate(self._fd, offset)
        os.lseek(self._fd, offset, os.SEEK_SET)
        self._position = offset
        self.write(_data_end())

    def close(self) -> None:
        with contextlib.suppress(OSError):  # the data went out with each write; nothing is left to lose here
            os.close(self._fd)


@dataclass(frozen=True, slots=True)
class _Entry:
    topic: str
    ns: int
    build: Callable[[], dict[str, Any]]  # called on the writer thread


def _compression() -> CompressionType:
    """zstd, else lz4, else none: whatever this installation can write."""
    for kind, module in ((CompressionType.ZSTD, "zstandard"), (CompressionType.LZ4, "lz4.frame")):
        try:
            __import__(module)
        except ImportError:
            continue
        return kind
    return CompressionType.NONE


class Recorder:
    def __init__(
        self,
        path: str | Path,
        settings: RecordConfig,
        tool: ToolConfig | None = None,
        *,
        sample_capacity: int = SAMPLE_CAPACITY,
        message_capacity: int = MESSAGE_CAPACITY,
    ) -> None:
        self.path = Path(path)
        self._settings = settings
        self._tool = tool or ToolConfig()
        self._samples: deque[ServoSample] = deque(maxlen=sample_capacity)
        self._messages: deque[_Entry] = deque(maxlen=message_capacity)
        self._images: deque[_Entry] = deque(maxlen=IMAGE_CAPACITY)
        self._dropped: Counter[str] = Counter()
        self._reported: Counter[str] = Counter()
        self._images_seen = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._file: _RecordFile | None = None
        self._writer: Writer | None = None
        self._channels: dict[str, int] = {}
        self._epoch_ns = time.time_ns() - time.monotonic_ns()  # monotonic -> wall clock, fixed for the file
        self._offered = 0  # messages handed to the recorder
        self._added = 0  # messages handed to the MCAP writer
        self._chunked: tuple[int, int] | None = None  # (file offset, messages) after the last complete chunk
        self._sealed = False
        self.written: Counter[str] = Counter()
        self.error: str | None = None  # set when writing failed; recording has then stopped

    # --- lifecycle -----------------------------------------------------------------------------------------

    def open(self) -> Recorder:
        """Create the file (RecordingError if it cannot be) and start writing; a disk that fails from here on is
        `self.error`."""
        try:
            _keep_previous(self.path)
            fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_CLOEXEC, 0o644)
        except OSError as exc:
            raise RecordingError(f"{self.path}: cannot write the recording: {_why_not(self.path, exc)}") from None
        self._file = _RecordFile(fd)
        stream: Any = self._file  # what mcap's writer calls of a file: write, tell, flush
        writer = Writer(stream, chunk_size=self._settings.chunk_size, compression=_compression())
        if not self._guard(lambda: writer.start(profile="", library="harvestd")):
            return self
        self._chunked = (self._file.tell(), 0)
        schema_ids = {
            name: writer.register_schema(name, "jsonschema", json.dumps(schema).encode())
            for name, schema in foxglove.SCHEMAS.items()
        }
        self._channels = {
            topic: writer.register_channel(topic, "json", schema_ids[name]) for topic, name in TOPICS.items()
        }
        self._writer = writer
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Write what is queued, then the summary, and close the file; where writing failed, end the file at its
        last complete chunk instead."""
        if self._file is None:
            return
        if self._thread is not None:
            self._stop.set()
            self._thread.join()
            self._thread = None
        if self.error is None:
            self._guard(self._finish)
        if self.error is not None:
            self._seal()
        self._file.close()
        self._file = None

    def __enter__(self) -> Recorder:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def dropped(self) -> dict[str, int]:
        return dict(self._dropped)

    @property
    def incomplete(self) -> str | None:
        """`recording incomplete: ...` with what the file holds, once writing failed (final after `close`)."""
        if self.error is None:
            return None
        if self._chunked is None:
            holds = f"none of {self._offered} messages could be written"
        elif self._sealed:
            holds = f"the file holds the first {self._chunked[1]} of {self._offered} messages"
        else:
            holds = (
                f"the file could not be ended: its first {self._chunked[1]} of {self._offered} messages are in "
                "complete chunks, which `mcap recover` reads"
            )
        return f"recording incomplete: {self.error}; {holds}"

    def _finish(self) -> None:
        assert self._writer is not None
        self._writer.flush()  # the last chunk: from here on only the summary is written
        self._mark_chunked()
        self._writer.finish()

    def _seal(self) -> None:
        """After a failed write: the file cut back to its last complete chunk and ended, if the disk allows."""
        assert self._file is not None
        if self._chunked is not None:
            try:
                self._file.seal(self._chunked[0])
                self._sealed = True
            except OSError as exc:
                log.debug("recording: %s cannot be ended: %s", self.path, _strerror(exc))
        log.info("%s", self.incomplete)

    def _mark_chunked(self) -> None:
        """Everything added so far is in complete chunks on disk."""
        assert self._file is not None
        self._chunked = (self._file.tell(), self._added)

    # --- producers (any thread; never block) ---------------------------------------------------------------

    def offer(self, sample: ServoSample) -> None:
        """A servo tick for `/joint_states` (the servo loop's sink interface)."""
        self._offered += 1
        if len(self._samples) == self._samples.maxlen:
            self._dropped["/joint_states"] += 1
        self._samples.append(sample)

    def transforms(self, t: float, transforms: Sequence[tuple[str, str, ArrayLike]]) -> None:
        """`(parent, child, parent_from_child)` 4x4 transforms at monotonic time `t`."""
        frozen = [(parent, child, np.array(T, dtype=float)) for parent, child, T in transforms]
        ns = self._ns(t)
        self._put("/tf", ns, lambda: foxglove.frame_transforms(ns, frozen))

    def point_cloud(self, t: float, points: ArrayLike, frame_id: str = "base") -> None:
        xyz = np.array(points, dtype=np.float32).reshape(-1, 3)
        ns = self._ns(t)
        self._put("/stems/cloud", ns, lambda: foxglove.point_cloud(ns, frame_id, xyz))

    def environment(self, t: float, stems: Sequence[StemCurve], pick_point: ArrayLike | None = None) -> None:
        """The fitted stems and the pick point, replacing the scene (the gripper comes back locked to the flange)."""
        fitted = list(stems)
        point = None if pick_point is None else np.array(pick_point, dtype=float)
        ns = self._ns(t)
        tool = self._tool

        def build() -> dict[str, Any]:
            entities = [foxglove.stem_entity(ns, f"stem{i}", stem) for i, stem in enumerate(fitted)]
            if point is not None:
                entities.append(foxglove.pick_point_entity(ns, point))
            entities.append(foxglove.gripper_entity(ns, tool.length, tool.radius))
            return foxglove.scene_update(entities, [foxglove.delete_all(ns)])

        self._put("/scene", ns, build)

    def truss(self, t: float, tcp: ArrayLike | None) -> None:
        """The held truss under the TCP at `tcp` (base frame), or gone with None."""
        ns = self._ns(t)
        if tcp is None:
            self._put("/scene", ns, lambda: foxglove.scene_update([], [foxglove.delete_entity(ns, "truss")]))
            return
        centre = np.array(tcp, dtype=float)
        tool = self._tool
        self._put(
            "/scene",
            ns,
            lambda: foxglove.scene_update(
                [foxglove.truss_entity(ns, centre, tool.truss_radius, tool.truss_top, tool.truss_bottom)]
            ),
        )

    def image(self, t: float, rgb: NDArray[np.uint8], frame_id: str = "camera_color") -> None:
        """A colour frame (H x W x 3, RGB); every `record.image_every`-th is kept and JPEG-encoded."""
        self._images_seen += 1
        if (self._images_seen - 1) % self._settings.image_every:
            return
        frame = np.array(rgb, dtype=np.uint8)
        ns = self._ns(t)
        self._put("/camera/color", ns, lambda: foxglove.compressed_image(ns, frame_id, _jpeg(frame)))

    def event(self, t: float, message: str, level: int = foxglove.INFO) -> None:
        ns = self._ns(t)
        self._put("/events", ns, lambda: foxglove.log(ns, level, message))

    def _put(self, topic: str, ns: int, build: Callable[[], dict[str, Any]]) -> None:
        self._offered += 1
        pending = self._images if topic == "/camera/color" else self._messages
        if len(pending) == pending.maxlen:
            self._dropped[pending[0].topic] += 1
        pending.append(_Entry(topic, ns, build))

    def _ns(self, t: float) -> int:
        return self._epoch_ns + round(t * 1e9)

    # --- the writer thread ---------------------------------------------------------------------------------

    def _run(self) -> None:
        writer = self._writer
        assert writer is not None
        last_flush = time.monotonic()
        while not self._stop.wait(WRITER_POLL_S):
            if not self._write_pending():
                return
            if time.monotonic() - last_flush >= self._settings.max_chunk_age_s:
                last_flush = time.monotonic()
                if not self._guard(writer.flush):
                    return
                self._mark_chunked()
        self._write_pending()

    def _write_pending(self) -> bool:
        """Everything queued, oldest first; False when writing failed (recording has then stopped)."""
        entries: list[tuple[str, int, Callable[[], dict[str, Any]]]] = []
        with contextlib.suppress(IndexError):
            while True:
                sample = self._samples.popleft()
                ns = self._ns(sample.t)
                entries.append(("/joint_states", ns, _joint_state(ns, sample)))
        for pending in (self._messages, self._images):
            with contextlib.suppress(IndexError):
                while True:
                    entry = pending.popleft()
                    entries.append((entry.topic, entry.ns, entry.build))
        entries.sort(key=lambda e: e[1])
        if not self._guard(lambda: self._write(entries)):
            return False
        notice = self._drop_notice()  # after the batch, so it counts what the batch itself dropped
        return notice is None or self._guard(lambda: self._write([notice]))

    def _write(self, entries: list[tuple[str, int, Callable[[], dict[str, Any]]]]) -> None:
        writer, file = self._writer, self._file
        assert writer is not None and file is not None
        for topic, ns, build in entries:
            try:
                data = json.dumps(build(), separators=(",", ":"), allow_nan=False).encode()
            except ValueError as exc:  # NaN in a message, a frame OpenCV cannot encode: drop it, go on
                self._dropped[topic] += 1
                log.error("recording: %s message dropped: %s", topic, exc)
                continue
            offset = file.tell()
            writer.add_message(self._channels[topic], log_time=ns, data=data, publish_time=ns)
            self._added += 1
            self.written[topic] += 1
            if file.tell() != offset:  # a chunk was closed, with this message in it
                self._mark_chunked()

    def _drop_notice(self) -> tuple[str, int, Callable[[], dict[str, Any]]] | None:
        fresh = self._dropped - self._reported
        if not fresh:
            return None
        self._reported = Counter(self._dropped)
        parts = ", ".join(f"{count} on {topic}" for topic, count in sorted(fresh.items()))
        totals = ", ".join(f"{count} on {topic}" for topic, count in sorted(self._dropped.items()))
        text = f"recording fell behind: dropped {parts} (in all: {totals})"
        ns = time.time_ns()
        return "/events", ns, lambda: foxglove.log(ns, foxglove.WARNING, text, name="recorder")

    def _guard(self, action: Callable[[], None]) -> bool:
        """Run a write; on a disk error remember it, say so once, and return False."""
        try:
            action()
        except OSError as exc:
            self.error = f"{self.path}: {_strerror(exc)}"
            log.warning("recording stopped: %s (the run goes on)", self.error)
            return False
        return True


def _data_end() -> bytes:
    """The end of a file that has no summary: data end, a footer pointing at no summary, the closing magic."""
    builder = RecordBuilder()
    DataEnd(0).write(builder)
    Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(builder)
    return builder.end() + MCAP0_MAGIC


def _why_not(path: Path, exc: OSError) -> str:
    """Why the recording cannot be created at `path`, in the terms of the path given."""
    if exc.errno == errno.EISDIR:
        return "it is a folder; give a file name"
    if exc.errno == errno.ENOENT and not path.parent.exists():
        return f"no folder {path.parent}"
    if exc.errno == errno.ENOTDIR:
        return f"{path.parent} is not a folder"
    return _strerror(exc)


def _strerror(exc: OSError) -> str:
    return exc.strerror or str(exc)


def _keep_previous(path: Path) -> None:
    """A recording already at `path` is moved aside to `<stem>.<its mtime><suffix>`, never overwritten: after a
    crash and a restart (systemd restarts the daemon with the same configuration) it is the only record."""
    if not path.is_file():
        return
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(path.stat().st_mtime))
    kept = path.with_name(f"{path.stem}.{stamp}{path.suffix}")
    n = 1
    while kept.exists():
        kept = path.with_name(f"{path.stem}.{stamp}-{n}{path.suffix}")
        n += 1
    path.rename(kept)


def _joint_state(ns: int, sample: ServoSample) -> Callable[[], dict[str, Any]]:
    return lambda: foxglove.joint_state(ns, sample.q, sample.qd, sample.q_cmd)


def _jpeg(rgb: NDArray[np.uint8]) -> bytes:
    ok, encoded = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise ValueError("OpenCV could not encode the colour frame as JPEG")
    return encoded.tobytes()
