"""The whole product, from outside: `harvestd run --sim --bunches 3 --record X.mcap` in a subprocess.

Also one-truss runs whose recording the disk refuses (`/dev/full`, files that cannot grow past a size):
the harvest's own exit status, a warning, the summary saying what the file holds, and the file read back.

A second zenoh session in this test connects to the daemon's listen endpoint (a known free port, set
in a configuration file) and collects everything under `harvestd/<robot_id>/`; then the MCAP file is
read back. Rates are checked with wide bounds on the daemon's own timestamps (joint states) and on
message counts over the harvest's duration (the 1 Hz messages): what is asserted is "every tick is
published" and "about once a second", not the timing figures, which belong to the benchmarks.
"""

from __future__ import annotations

import base64
import itertools
import json
import os
import queue
import re
import socket
import subprocess
import sys
import textwrap
import time
from collections import Counter
from pathlib import Path
from typing import Any

import pytest
import zenoh
from mcap.reader import make_reader

from harvestd.config import ZenohConfig
from harvestd.recording import TOPICS
from harvestd.telemetry import open_session

ROBOT = "sim-harvester"
BUNCHES = 3
SEED = 8  # a greenhouse with three ripe trusses in view, the best-scored of which the planner accepts
RUN_TIMEOUT_S = 150.0  # an upper bound on the whole run, never a timing assertion


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class Collector:
    """Every message under harvestd/<robot>/ with its arrival time, and the liveliness token's comings and goings."""

    def __init__(self, endpoint: str) -> None:
        self.session = open_session(ZenohConfig(connect=(endpoint,)), listen=())
        self.messages: queue.SimpleQueue[tuple[float, str, dict[str, Any]]] = queue.SimpleQueue()
        self.alive: queue.SimpleQueue[zenoh.SampleKind] = queue.SimpleQueue()
        self.session.declare_subscriber(f"harvestd/{ROBOT}/*", self._on_sample)
        self.session.liveliness().declare_subscriber(f"harvestd/{ROBOT}/alive", self._on_alive, history=True)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[1]
        self.messages.put((time.monotonic(), name, json.loads(sample.payload.to_bytes())))

    def _on_alive(self, sample: zenoh.Sample) -> None:
        self.alive.put(sample.kind)

    def take(self) -> dict[str, list[tuple[float, dict[str, Any]]]]:
        out: dict[str, list[tuple[float, dict[str, Any]]]] = {}
        while not self.messages.empty():
            t, name, message = self.messages.get()
            out.setdefault(name, []).append((t, message))
        return out

    def alive_kinds(self) -> list[zenoh.SampleKind]:
        kinds = []
        while not self.alive.empty():
            kinds.append(self.alive.get())
        return kinds

    def close(self) -> None:
        self.session.close()


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """One run of the daemon, observed from outside; every test below checks a part of it."""
    tmp = tmp_path_factory.mktemp("run_sim")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    config = tmp / "config.toml"
    # The stream tolerates the VM host's stalls of tens of milliseconds (this test is about behaviour).
    config.write_text(
        f'robot_id = "{ROBOT}"\n'
        f'[zenoh]\nlisten = ["{endpoint}"]\n'
        "[servo]\nreply_timeout_s = 0.25\nmax_missed_replies = 4\n"
    )
    recording = tmp / "harvest.mcap"
    command = [sys.executable, "-m", "harvestd", "run", "--sim", "--seed", str(SEED), "--bunches", str(BUNCHES)]
    command += ["--record", str(recording), "--config", str(config)]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert process.stdout is not None
    lines: list[str] = []
    collector: Collector | None = None
    try:
        deadline = time.monotonic() + RUN_TIMEOUT_S
        for line in process.stdout:
            lines.append(line.rstrip("\n"))
            if line.startswith("ready:"):
                collector = Collector(endpoint)  # the daemon listens from before this line on
            assert time.monotonic() < deadline, f"the run took longer than {RUN_TIMEOUT_S} s: {lines}"
        returncode = process.wait(timeout=30)
        stderr = process.stderr.read() if process.stderr else ""
        assert collector is not None, f"no ready line: {lines}\n{stderr}"
        time.sleep(0.5)  # the liveliness token's withdrawal travels after the exit
        return {
            "returncode": returncode,
            "lines": lines,
            "stderr": stderr,
            "messages": collector.take(),
            "alive": collector.alive_kinds(),
            "recording": recording,
        }
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
        if collector is not None:
            collector.close()


def test_it_harvests_n_trusses_prints_a_line_each_and_a_summary_and_exits_0(run):
    assert run["returncode"] == 0, run["stderr"]
    lines = run["lines"]
    assert lines[0].startswith("controller 127.0.0.1:") and lines[0].endswith("(simulated)")
    trusses = [line for line in lines if line.startswith("truss ")]
    assert [line.split(":")[0] for line in trusses] == [f"truss {i}" for i in range(1, BUNCHES + 1)]
    assert any(" picked in " in line for line in trusses), trusses
    assert lines[-1].startswith("summary: picked ")
    assert f" / {BUNCHES} attempted, median cycle time " in lines[-1]
    assert "Traceback" not in run["stderr"]


def test_joint_states_come_at_the_servo_rate_with_their_fields(run):
    joint_states = [m for _, m in run["messages"]["joint_state"]]
    assert set(joint_states[0]) == {"t", "q", "qd", "q_cmd"}
    assert all(len(m["q"]) == len(m["qd"]) == len(m["q_cmd"]) == 6 for m in joint_states)
    t = [m["t"] for m in joint_states]
    rate = (len(t) - 1) / (t[-1] - t[0])
    assert 100.0 < rate < 150.0, f"{rate:.1f} Hz"


def test_loop_statistics_come_about_once_a_second(run):
    loop = run["messages"]["loop"]
    span = loop[-1][0] - loop[0][0]
    assert 0.6 < (len(loop) - 1) / span < 1.5
    message = loop[-1][1]
    assert {"rate_hz", "period_p50_ms", "period_p99_ms", "period_max_ms", "missed"} <= set(message)
    assert 100.0 < message["rate_hz"] < 150.0


def test_state_comes_at_1_hz_and_on_every_change(run):
    states = run["messages"]["state"]
    assert all(set(m) == {"mode", "phase", "fault", "held"} for _, m in states)  # `held` came after the first three
    assert any(m["held"] for _, m in states) and all(not m["held"] for _, m in states if m["mode"] == "approaching")
    modes = [m["mode"] for _, m in states]
    for mode in ("perceiving", "planning", "approaching", "cutting", "retracting", "placing", "homing"):
        assert mode in modes, f"{mode} never published: {Counter(modes)}"
    assert all(m["fault"] is None for _, m in states)
    span = states[-1][0] - states[0][0]
    repeats = sum(1 for (_, a), (_, b) in itertools.pairwise(states) if a == b)
    assert repeats >= 0.5 * span  # the 1 Hz repetitions of an unchanged state


def test_one_pick_message_per_truss(run):
    picks = [m for _, m in run["messages"]["pick"]]
    assert len(picks) == BUNCHES
    assert all(set(m) == {"ok", "outcome", "cycle_time_s", "plan_time_s", "reason"} for m in picks)
    for pick in picks:
        if pick["ok"]:
            assert pick["outcome"] == "picked"
            assert pick["cycle_time_s"] > 0 and pick["plan_time_s"] > 0 and pick["reason"] is None
        else:
            assert pick["outcome"] != "picked" and pick["reason"].startswith(f"{pick['outcome']}")


def test_the_liveliness_token_lives_while_the_daemon_runs(run):
    assert run["alive"][:1] == [zenoh.SampleKind.PUT]
    assert zenoh.SampleKind.DELETE in run["alive"]


# --- the recording ------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def recording(run) -> dict[str, Any]:
    path: Path = run["recording"]
    with path.open("rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        assert summary is not None, "no summary: the recording was not closed cleanly"
        channels = {c.id: c for c in summary.channels.values()}
        schemas = {s.id: s for s in summary.schemas.values()}
        messages: dict[str, list[dict[str, Any]]] = {}
        for _, channel, message in reader.iter_messages():
            messages.setdefault(channel.topic, []).append(json.loads(message.data))
    return {
        "summary": summary,
        "schemas": {channels[i].topic: schemas[channels[i].schema_id] for i in channels},
        "counts": {channels[i].topic: n for i, n in summary.statistics.channel_message_counts.items()},
        "messages": messages,
    }


def test_the_recording_has_every_topic_with_its_foxglove_schema(recording):
    assert {topic: schema.name for topic, schema in recording["schemas"].items()} == TOPICS
    for schema in recording["schemas"].values():
        assert schema.encoding == "jsonschema" and json.loads(schema.data)["type"] == "object"
    for topic in TOPICS:
        assert recording["counts"][topic] == len(recording["messages"][topic]) > 0, topic
    assert recording["counts"]["/joint_states"] > 125 * 5


def test_the_recording_has_frame_transforms_a_point_cloud_a_scene_and_images(recording):
    tf = recording["messages"]["/tf"][-1]["transforms"]
    assert {(t["parent_frame_id"], t["child_frame_id"]) for t in tf} >= {("base", "flange"), ("flange", "tcp")}
    cloud = next(m for m in recording["messages"]["/stems/cloud"] if m["data"])
    assert cloud["point_stride"] == 12 and len(base64.b64decode(cloud["data"])) % 12 == 0
    assert any(m["entities"] for m in recording["messages"]["/scene"])
    image = recording["messages"]["/camera/color"][0]
    assert image["format"] == "jpeg" and base64.b64decode(image["data"])[:2] == b"\xff\xd8"


def test_the_recording_logs_every_pick(recording, run):
    events = [m["message"] for m in recording["messages"]["/events"]]
    for line in (line for line in run["lines"] if line.startswith("truss ")):
        assert line in events
    assert any(e.startswith("state perceiving -> planning") for e in events)


# --- a recording the disk refuses --------------------------------------------------------------------------

SIZE_LIMITED = textwrap.dedent(
    """
    import os, resource, sys
    limit = int(sys.argv[1])
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))  # Python ignores SIGXFSZ: such writes fail, EFBIG
    os.execv(sys.executable, [sys.executable, "-m", "harvestd", *sys.argv[2:]])
    """
)


def harvest_one(recording: str, file_size_limit: int | None = None) -> subprocess.CompletedProcess[str]:
    """One truss with `--record recording`, the daemon's files unable to grow past `file_size_limit` if given."""
    command = ["run", "--sim", "--seed", str(SEED), "--bunches", "1", "--record", recording]
    if file_size_limit is not None:
        command = ["-c", SIZE_LIMITED, str(file_size_limit), *command]
    else:
        command = ["-m", "harvestd", *command]
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, *command], capture_output=True, text=True, timeout=RUN_TIMEOUT_S, env=env)


def test_a_recording_on_a_device_that_takes_nothing_is_a_warning_and_the_harvest_exits_0():
    done = harvest_one("/dev/full")
    assert done.returncode == 0, done.stderr
    assert "Traceback" not in done.stderr, done.stderr
    assert "WARNING harvestd.recording: recording stopped: /dev/full: No space left on device" in done.stderr
    summary = done.stdout.splitlines()[-1]
    assert summary.startswith("summary: picked 1 / 1 attempted"), done.stdout
    assert re.search(r"; recording incomplete: /dev/full: No space left on device; none of \d+ messages", summary)


def test_a_disk_that_fills_mid_run_is_a_warning_and_leaves_what_it_took_readable(tmp_path):
    path = tmp_path / "harvest.mcap"
    done = harvest_one(str(path), file_size_limit=256 * 1024)
    assert done.returncode == 0, done.stderr
    assert "Traceback" not in done.stderr, done.stderr
    assert f"recording stopped: {path}: File too large" in done.stderr
    summary = done.stdout.splitlines()[-1]
    assert summary.startswith("summary: picked 1 / 1 attempted"), done.stdout
    incomplete = f"; recording incomplete: {path}: File too large; the file holds the first "
    found = re.fullmatch(r"(\d+) of (\d+) messages", summary.partition(incomplete)[2])
    assert found, summary
    kept, offered = int(found[1]), int(found[2])
    with path.open("rb") as f:
        read = list(make_reader(f).iter_messages())
    assert 0 < len(read) == kept < offered
