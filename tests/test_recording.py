"""MCAP recordings read back with `mcap`'s own readers: schemas, channels, counts, decoded fields.

Also a recorder killed with SIGKILL (in a subprocess): its file reads up to the last complete chunk.
"""

from __future__ import annotations

import base64
import json
import os
import signal
import struct
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader

from harvestd import foxglove
from harvestd.config import RecordConfig, ToolConfig
from harvestd.recording import TOPICS, Recorder, RecordingError
from harvestd.servo.messages import ServoSample
from harvestd.vision.stems import StemCurve

REPO = Path(__file__).resolve().parents[1]
SETTINGS = RecordConfig(chunk_size=16384)
STEMS = [
    StemCurve((0.30, 0.01, 0.0, 0.0, 0.0), (-0.45, 0.0, 0.02, 0.0, 0.0), (0.2, 0.9), 0.008),
    StemCurve((0.38, -0.02, 0.0, 0.0, 0.0), (-0.47, 0.0, 0.0, 0.0, 0.0), (0.2, 0.9), 0.008),
]


def sample(i: int) -> ServoSample:
    q = np.linspace(-1.0, 1.0, 6) + 0.001 * i
    return ServoSample(50.0 + 0.008 * i, q, np.full(6, 0.125), q + 0.0005)


def flange_at(x: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = [[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]  # flange z along -y, the row direction
    T[:3, 3] = [x, -0.3, 0.5]
    return T


def colour_frame() -> np.ndarray:
    frame = np.zeros((48, 64, 3), dtype=np.uint8)
    frame[:, :32] = (200, 30, 20)  # red left half (RGB)
    frame[:, 32:] = (20, 160, 40)
    return frame


def read_all(path: Path) -> tuple[Any, dict[str, list[tuple[int, dict[str, Any]]]]]:
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        messages: dict[str, list[tuple[int, dict[str, Any]]]] = {topic: [] for topic in TOPICS}
        for _schema, channel, message in reader.iter_messages(log_time_order=True):
            messages[channel.topic].append((message.log_time, json.loads(message.data)))
    return summary, messages


def conforms(value: Any, schema: dict[str, Any], where: str = "") -> None:
    """A small JSON Schema check of what harvestd's schemas use: object, array, number, integer, string, oneOf."""
    if "oneOf" in schema:
        assert value in [choice["const"] for choice in schema["oneOf"]], where
        return
    kind = schema["type"]
    if kind == "object":
        assert isinstance(value, dict), where
        assert set(value) <= set(schema["properties"]), f"{where}: {set(value) - set(schema['properties'])}"
        for key, item in value.items():
            conforms(item, schema["properties"][key], f"{where}.{key}")
    elif kind == "array":
        assert isinstance(value, list), where
        for i, item in enumerate(value):
            conforms(item, schema["items"], f"{where}[{i}]")
    else:
        python = {"number": (int, float), "integer": int, "string": str, "boolean": bool}[kind]
        assert isinstance(value, python) and (kind != "number" or not isinstance(value, bool)), where
        if "minimum" in schema:
            assert value >= schema["minimum"], where


def test_a_recording_has_every_topic_with_its_schema_and_decodes_back(tmp_path):
    path = tmp_path / "run.mcap"
    base_from_camera = np.eye(4)
    base_from_camera[:3, 3] = [0.3, 0.05, 0.4]
    cloud = np.random.default_rng(0).uniform(-0.2, 0.2, (500, 3))
    with Recorder(path, SETTINGS, ToolConfig()) as recorder:
        for i in range(300):
            recorder.offer(sample(i))
        recorder.transforms(51.0, [("base", "flange", flange_at(0.4)), ("base", "camera", base_from_camera)])
        recorder.point_cloud(51.0, cloud)
        recorder.environment(51.0, STEMS, pick_point=[0.33, -0.45, 0.55])
        recorder.truss(52.0, [0.33, -0.45, 0.55])
        recorder.truss(53.0, None)
        recorder.image(51.5, colour_frame())
        recorder.event(52.5, "truss 1: cut")

    summary, messages = read_all(path)

    schemas = {s.id: s for s in summary.schemas.values()}
    channels = {c.topic: c for c in summary.channels.values()}
    assert set(channels) == set(TOPICS)
    for topic, name in TOPICS.items():
        channel = channels[topic]
        assert channel.message_encoding == "json"
        assert schemas[channel.schema_id].name == name and schemas[channel.schema_id].encoding == "jsonschema"
        schema = json.loads(schemas[channel.schema_id].data)
        assert schema["title"] == name
        for _, message in messages[topic]:
            conforms(message, schema, topic)
    counts = {channels[t].id: n for t, n in [(t, len(m)) for t, m in messages.items()]}
    assert summary.statistics.channel_message_counts == counts
    assert {t: len(m) for t, m in messages.items()} == {
        "/joint_states": 300,
        "/tf": 1,
        "/stems/cloud": 1,
        "/scene": 3,
        "/camera/color": 1,
        "/events": 1,
    }

    log_time, state = messages["/joint_states"][7]
    assert state["name"] == list(foxglove.JOINT_NAMES)
    np.testing.assert_allclose(state["position"], sample(7).q)
    np.testing.assert_allclose(state["command"], sample(7).q_cmd)
    assert state["timestamp"]["sec"] * 10**9 + state["timestamp"]["nsec"] == log_time
    times = [t for t, _ in messages["/joint_states"]]
    assert np.allclose(np.diff(times), 8_000_000, atol=2)

    transforms = messages["/tf"][0][1]["transforms"]
    assert [(t["parent_frame_id"], t["child_frame_id"]) for t in transforms] == [("base", "flange"), ("base", "camera")]
    q = transforms[0]["rotation"]
    assert (q["x"], q["y"], q["z"], q["w"]) == pytest.approx((np.sqrt(0.5), 0.0, 0.0, np.sqrt(0.5)))
    assert transforms[1]["translation"] == pytest.approx({"x": 0.3, "y": 0.05, "z": 0.4})

    points = messages["/stems/cloud"][0][1]
    assert points["point_stride"] == 12 and [f["name"] for f in points["fields"]] == ["x", "y", "z"]
    decoded = np.frombuffer(base64.b64decode(points["data"]), dtype="<f4").reshape(-1, 3)
    np.testing.assert_allclose(decoded, cloud, atol=1e-7)

    environment, truss, gone = (m for _, m in messages["/scene"])
    assert environment["deletions"][0]["type"] == 1  # ALL: a new model replaces the old one
    entities = {e["id"]: e for e in environment["entities"]}
    assert set(entities) == {"stem0", "stem1", "pick_point", "gripper"}
    line = entities["stem1"]["lines"][0]
    assert line["type"] == 0 and line["thickness"] == pytest.approx(0.016)
    ends = [[p["x"], p["y"], p["z"]] for p in (line["points"][0], line["points"][-1])]
    np.testing.assert_allclose(ends, STEMS[1].centre(np.array([0.2, 0.9])))
    gripper = entities["gripper"]
    assert gripper["frame_id"] == "flange" and gripper["frame_locked"]
    assert gripper["cylinders"][0]["size"]["z"] == pytest.approx(0.24)
    assert gripper["cylinders"][0]["pose"]["position"]["z"] == pytest.approx(0.12)
    capsule = truss["entities"][0]
    assert capsule["id"] == "truss" and capsule["cylinders"][0]["size"]["z"] == pytest.approx(0.18)
    assert capsule["cylinders"][0]["pose"]["position"]["z"] == pytest.approx(0.55 - 0.11)
    assert gone["deletions"] == [{"timestamp": gone["deletions"][0]["timestamp"], "type": 0, "id": "truss"}]

    image = messages["/camera/color"][0][1]
    assert image["format"] == "jpeg" and image["frame_id"] == "camera_color"
    bgr = cv2.imdecode(np.frombuffer(base64.b64decode(image["data"]), np.uint8), cv2.IMREAD_COLOR)
    assert bgr.shape == (48, 64, 3)
    assert np.abs(bgr[24, 10].astype(int) - (20, 30, 200)).max() < 20  # still red on the left, in BGR

    event = messages["/events"][0][1]
    assert event["message"] == "truss 1: cut" and event["level"] == foxglove.INFO and event["name"] == "harvestd"


def test_every_image_every_th_frame_is_kept(tmp_path):
    path = tmp_path / "images.mcap"
    with Recorder(path, RecordConfig(image_every=3)) as recorder:
        for i in range(7):
            recorder.image(float(i), colour_frame())
    _, messages = read_all(path)
    assert [t for t, _ in messages["/camera/color"]] == [
        messages["/camera/color"][0][0] + k * 3 * 10**9 for k in range(3)
    ]


def test_a_full_queue_drops_the_oldest_joint_states_and_says_so(tmp_path):
    path = tmp_path / "drops.mcap"
    frame = np.zeros((480, 640, 3), dtype=np.uint8)
    with Recorder(path, SETTINGS, sample_capacity=10) as recorder:
        for i in range(2000):  # far faster than a servo loop: the writer polls every 20 ms
            recorder.offer(sample(i))
        for i in range(30):
            recorder.image(60.0 + i, frame)
        recorder.event(100.0, "after the burst")
    dropped = recorder.dropped["/joint_states"]
    assert recorder.written["/camera/color"] + recorder.dropped.get("/camera/color", 0) == 30

    _, messages = read_all(path)

    assert dropped > 0
    states = messages["/joint_states"]
    assert len(states) + dropped == 2000
    assert states[-1][1]["position"] == pytest.approx(sample(1999).q.tolist())  # the newest survive
    notices = [m["message"] for _, m in messages["/events"] if m["level"] == foxglove.WARNING]
    assert notices and all(n.startswith("recording fell behind: dropped ") for n in notices)
    reported = 0
    for notice in notices:  # "recording fell behind: dropped 12 on /camera/color, 1960 on /joint_states (in all: ...)"
        for part in notice.split("dropped ", 1)[1].split(" (in all", 1)[0].split(", "):
            count, topic = part.split(" on ")
            reported += int(count) if topic == "/joint_states" else 0
    assert reported == dropped
    assert f"{dropped} on /joint_states)" in notices[-1]


def test_a_message_that_is_not_json_is_dropped_and_counted(tmp_path, caplog):
    path = tmp_path / "nan.mcap"
    with Recorder(path, SETTINGS) as recorder:
        recorder.offer(ServoSample(1.0, np.full(6, np.nan), np.zeros(6), np.zeros(6)))
        recorder.offer(sample(1))
    _, messages = read_all(path)
    assert len(messages["/joint_states"]) == 1 and recorder.dropped == {"/joint_states": 1}
    assert "/joint_states message dropped" in caplog.text
    assert any(m["level"] == foxglove.WARNING for _, m in messages["/events"])


@pytest.mark.parametrize(
    ("where", "why"),
    [
        ("{tmp}", "it is a folder; give a file name"),
        ("{tmp}/missing/run.mcap", "no folder {tmp}/missing"),
        ("{tmp}/a-file/run.mcap", "{tmp}/a-file is not a folder"),
        ("/sys/run.mcap", "Permission denied"),  # sysfs: no new files, whoever asks
    ],
)
def test_a_path_the_recording_cannot_be_created_at_is_a_clear_error(tmp_path, where, why):
    (tmp_path / "a-file").write_text("")
    path = where.format(tmp=tmp_path)
    with pytest.raises(RecordingError) as info:
        Recorder(path, SETTINGS).open()
    assert str(info.value) == f"{path}: cannot write the recording: {why.format(tmp=tmp_path)}"


KILLED_WRITER = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from harvestd.config import RecordConfig
    from harvestd.recording import Recorder
    from harvestd.servo.messages import ServoSample

    recorder = Recorder(sys.argv[1], RecordConfig(chunk_size=4096, max_chunk_age_s=0.1)).open()
    for i in range(1000):
        q = np.full(6, 0.001 * i)
        recorder.offer(ServoSample(10.0 + 0.008 * i, q, np.zeros(6), q))
        if i % 100 == 99:
            time.sleep(0.03)  # a servo loop's pace, roughly: the writer keeps up
    recorder.event(20.0, "last words")
    while recorder.written["/events"] < 1:
        time.sleep(0.01)
    time.sleep(0.5)  # longer than max_chunk_age_s: the chunk with the last words is closed too
    print(recorder.written["/joint_states"], flush=True)
    time.sleep(60)
    """
)


def test_a_killed_recorder_leaves_a_file_readable_up_to_its_last_chunk(tmp_path):
    path = tmp_path / "killed.mcap"
    writer = subprocess.Popen(
        [sys.executable, "-c", KILLED_WRITER, str(path)], stdout=subprocess.PIPE, text=True, cwd=REPO
    )
    try:
        assert writer.stdout is not None
        written = int(writer.stdout.readline())
        os.kill(writer.pid, signal.SIGKILL)
        writer.wait(10)
    finally:
        writer.kill()
    assert written == 1000

    with path.open("rb") as f, pytest.raises(McapError):  # no footer, no summary: the writer never finished
        make_reader(f).get_summary()
    recovered: dict[str, list[dict[str, Any]]] = {"/joint_states": [], "/events": []}
    with path.open("rb") as f:
        try:
            for _schema, channel, message in NonSeekingReader(f).iter_messages(log_time_order=False):
                recovered[channel.topic].append(json.loads(message.data))
        except McapError:
            pass  # the truncated tail, if any, after the last complete chunk

    states = recovered["/joint_states"]
    assert len(states) == 1000  # every chunk closed before the kill, by size or by age, is there
    assert [s["position"][0] for s in states] == pytest.approx([0.001 * i for i in range(1000)])
    assert [e["message"] for e in recovered["/events"]] == ["last words"]


def test_a_device_that_takes_nothing_is_a_warning_never_an_exception(caplog):
    recorder = Recorder("/dev/full", SETTINGS).open()  # writable, but every write is ENOSPC
    for i in range(10):
        recorder.offer(sample(i))
    recorder.event(51.0, "after the samples")
    recorder.close()  # no OSError out of it, whatever was buffered
    assert recorder.error == "/dev/full: No space left on device"
    assert recorder.incomplete == (
        "recording incomplete: /dev/full: No space left on device; none of 11 messages could be written"
    )
    assert "recording stopped: /dev/full: No space left on device" in caplog.text


SIZE_LIMITED_WRITER = textwrap.dedent(
    """
    import json, resource, sys, time
    import numpy as np
    from harvestd.config import RecordConfig
    from harvestd.recording import Recorder
    from harvestd.servo.messages import ServoSample

    path, limit, chunk_size, count = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
    # Python ignores SIGXFSZ: a write past the limit fails with EFBIG, as one fails with ENOSPC on a full disk.
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    recorder = Recorder(path, RecordConfig(chunk_size=chunk_size, max_chunk_age_s=3600.0)).open()
    rng = np.random.default_rng(3)  # noise: it does not compress, so the file grows as the samples come
    for i in range(count):
        q = rng.normal(size=6)
        q[0] = 0.001 * i
        recorder.offer(ServoSample(10.0 + 0.008 * i, q, rng.normal(size=6), q))
        if i % 100 == 99:
            time.sleep(0.03)  # a servo loop's pace, roughly: the writer keeps up
    recorder.close()
    print(json.dumps({"incomplete": recorder.incomplete, "written": recorder.written["/joint_states"]}))
    """
)


def write_size_limited(path: Path, limit: int, chunk_size: int, count: int) -> dict[str, Any]:
    """A recorder in a process whose files cannot grow past `limit` bytes; what it said when it closed."""
    done = subprocess.run(
        [sys.executable, "-c", SIZE_LIMITED_WRITER, str(path), str(limit), str(chunk_size), str(count)],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=120,
    )
    assert done.returncode == 0 and "Traceback" not in done.stderr, done.stderr
    return json.loads(done.stdout)


def stock_read(path: Path) -> list[dict[str, Any]]:
    """The joint states as `mcap`'s own reader gives them, as a user would read the file."""
    with path.open("rb") as f:
        return [json.loads(m.data) for _, c, m in make_reader(f).iter_messages() if c.topic == "/joint_states"]


def test_a_disk_that_fills_mid_run_leaves_a_file_the_stock_reader_reads_to_its_last_chunk(tmp_path):
    path = tmp_path / "full.mcap"
    said = write_size_limited(path, limit=96 * 1024, chunk_size=16384, count=3000)

    kept = int(said["incomplete"].split("the file holds the first ", 1)[1].split(" of ", 1)[0])
    assert (
        said["incomplete"]
        == f"recording incomplete: {path}: File too large; the file holds the first {kept} of 3000 messages"
    )
    states = stock_read(path)
    assert 0 < len(states) == kept < said["written"] <= 3000
    assert [s["position"][0] for s in states] == pytest.approx([0.001 * i for i in range(kept)])  # the first ones
    assert path.stat().st_size <= 96 * 1024


def test_a_disk_that_fills_while_the_summary_is_written_loses_no_message(tmp_path):
    whole = tmp_path / "whole.mcap"
    write_size_limited(whole, limit=1 << 30, chunk_size=1 << 20, count=500)  # one chunk, then the summary
    data = whole.read_bytes()
    summary_start = struct.unpack_from("<Q", data, len(data) - 8 - 20)[0]  # the footer: start, offsets, crc
    assert len(data) - summary_start > 4096  # the summary (schemas, indexes) is far longer than the file's end

    path = tmp_path / "cut.mcap"
    said = write_size_limited(path, limit=summary_start + 2048, chunk_size=1 << 20, count=500)

    assert (
        said["incomplete"]
        == f"recording incomplete: {path}: File too large; the file holds the first 500 of 500 messages"
    )
    assert [s["position"][0] for s in stock_read(path)] == pytest.approx([0.001 * i for i in range(500)])
