"""Telemetry over real zenoh sessions on loopback (explicit endpoints, no multicast), and `harvestd monitor`.

The daemon side is `harvestd.telemetry.Telemetry` listening on a free loopback port; the other side is
a second session in this process (or the monitor in a subprocess) connecting to it.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import logging
import queue
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from harvestd.config import Config, ZenohConfig
from harvestd.servo.messages import ServoSample
from harvestd.servo.samples import SampleRing
from harvestd.servo.statistics import LoopStats
from harvestd.telemetry import (
    DEFAULT_ENDPOINT,
    CommandReply,
    DaemonState,
    PickReport,
    Telemetry,
    TelemetryError,
    from_asyncio,
    monitor_endpoints,
    open_daemon_session,
    open_session,
)

WAIT_S = 10.0  # an upper bound for waits, never a timing assertion
ROBOT = "test-bot"


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def daemon_config(endpoint: str, **zenoh_settings: Any) -> Config:
    return dataclasses.replace(Config(), robot_id=ROBOT, zenoh=ZenohConfig(listen=(endpoint,), **zenoh_settings))


class Listener:
    """A second session that connects to the daemon and collects everything under harvestd/<robot>/."""

    def __init__(self, endpoint: str) -> None:
        self.session = open_session(ZenohConfig(connect=(endpoint,)), listen=())
        self.messages: queue.SimpleQueue[tuple[str, Any]] = queue.SimpleQueue()
        self.session.declare_subscriber(f"harvestd/{ROBOT}/**", self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        self.messages.put((str(sample.key_expr).rsplit("/", 1)[1], json.loads(sample.payload.to_bytes())))

    def next(self, name: str) -> Any:
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline:
            try:
                key, message = self.messages.get(timeout=0.1)
            except queue.Empty:
                continue
            if key == name and not (key == "state" and message["mode"] == "sync"):
                return message
        raise AssertionError(f"no {name} message")

    def synchronise(self, telemetry: Telemetry) -> None:
        """Until a state change reaches us: from then on the subscription is in place on the daemon side."""
        for i in range(int(WAIT_S / 0.05)):
            telemetry.publish_state(DaemonState("sync", phase=str(i)))
            try:
                key, message = self.messages.get(timeout=0.05)
            except queue.Empty:
                continue
            if key == "state" and message["mode"] == "sync":
                self.drain()
                return
        raise AssertionError("the listener never connected")

    def drain(self) -> None:
        while True:
            try:
                self.messages.get_nowait()
            except queue.Empty:
                return

    def command(self, verb: str, payload: bytes | None = None) -> tuple[bool, dict[str, Any]]:
        replies = list(self.session.get(f"harvestd/{ROBOT}/cmd/{verb}", payload=payload, timeout=WAIT_S))
        assert len(replies) == 1, replies
        reply = replies[0]
        if reply.ok is not None:
            return True, json.loads(reply.ok.payload.to_bytes())
        return False, json.loads(reply.err.payload.to_bytes())

    def close(self) -> None:
        self.session.close()


class Daemon:
    """Records the commands it is given and answers as a daemon would."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, Mapping[str, Any]]] = []

    def __call__(self, verb: str, args: Mapping[str, Any]) -> CommandReply:
        self.calls.append((verb, args))
        if verb == "resume":
            return CommandReply.refuse("not paused")
        if verb == "home":
            raise RuntimeError("a bug in the daemon")
        return CommandReply.accept(DaemonState("harvesting" if verb == "start" else "idle", phase=None))


@pytest.fixture
def endpoint() -> str:
    return free_endpoint()


@pytest.fixture
def daemon() -> Daemon:
    return Daemon()


@pytest.fixture
def telemetry(endpoint: str, daemon: Daemon) -> Iterator[Telemetry]:
    with Telemetry(daemon_config(endpoint, allow_commands=True, max_command_bytes=64), daemon) as t:
        yield t


@pytest.fixture
def listener(endpoint: str, telemetry: Telemetry) -> Iterator[Listener]:
    client = Listener(endpoint)
    client.synchronise(telemetry)
    yield client
    client.close()


def sample(i: int) -> ServoSample:
    q = np.full(6, 0.01 * i)
    return ServoSample(100.0 + 0.008 * i, q, np.full(6, 0.5), q + 0.001)


def stats(missed: int = 0) -> LoopStats:
    return LoopStats(125.0, 8.0, 8.6, 9.1, 0.05, 0.4, 0.9, 0.3, 0.7, 1.2, missed, 0, 1000, "SCHED_FIFO priority 80")


def test_every_servo_sample_is_published_as_joint_state_in_order(telemetry, listener):
    ring = SampleRing(capacity=4096)
    telemetry.follow_servo(ring, stats)
    for i in range(250):  # two seconds of servo ticks, offered as fast as the servo thread would
        ring.offer(sample(i))

    received = [listener.next("joint_state") for _ in range(250)]

    assert ring.dropped == 0
    assert [m["t"] for m in received] == [100.0 + 0.008 * i for i in range(250)]
    assert set(received[7]) == {"t", "q", "qd", "q_cmd"}
    assert received[7]["q"] == [0.07] * 6 and received[7]["qd"] == [0.5] * 6
    assert received[7]["q_cmd"] == pytest.approx([0.071] * 6)


def test_a_sample_that_is_not_json_is_dropped_and_the_stream_goes_on(telemetry, listener, caplog):
    ring = SampleRing()
    telemetry.follow_servo(ring, stats)
    broken = ServoSample(1.0, np.full(6, np.nan), np.zeros(6), np.zeros(6))
    with caplog.at_level(logging.ERROR, logger="harvestd.telemetry"):
        ring.offer(broken)
        ring.offer(sample(3))
        assert listener.next("joint_state")["t"] == sample(3).t
    assert "joint_state message dropped" in caplog.text


def test_state_is_published_on_change_and_repeated_with_loop_statistics(telemetry, listener):
    telemetry.follow_servo(SampleRing(), lambda: stats(missed=3))
    telemetry.publish_state(DaemonState("harvesting", phase="approach"))
    assert listener.next("state") == {"mode": "harvesting", "phase": "approach", "fault": None, "held": False}

    repeated = listener.next("state")  # with no further change: the 1 Hz repetition
    loop = listener.next("loop")

    assert repeated == {"mode": "harvesting", "phase": "approach", "fault": None, "held": False}
    assert {"rate_hz", "period_p50_ms", "period_p99_ms", "period_max_ms", "missed"} <= set(loop)
    assert loop["rate_hz"] == 125.0 and loop["period_p99_ms"] == 8.6 and loop["missed"] == 3
    telemetry.publish_state(DaemonState("faulted", fault="no_reply: controller silent", held=True))
    faulted = listener.next("state")
    assert faulted["fault"] == "no_reply: controller silent" and faulted["held"] is True


def test_one_pick_message_per_truss(telemetry, listener):
    telemetry.publish_pick(PickReport(True, "picked", 12.5, 0.85))
    telemetry.publish_pick(PickReport(False, "no feasible sub-space", None, 0.31, "no feasible sub-space"))

    picked = {"ok": True, "outcome": "picked", "cycle_time_s": 12.5, "plan_time_s": 0.85, "reason": None}
    assert listener.next("pick") == picked
    assert listener.next("pick") == {
        "ok": False,
        "outcome": "no feasible sub-space",
        "cycle_time_s": None,
        "plan_time_s": 0.31,
        "reason": "no feasible sub-space",
    }


def test_the_liveliness_token_lives_as_long_as_the_telemetry(endpoint):
    telemetry = Telemetry(daemon_config(endpoint)).open()
    client = Listener(endpoint)
    changes: queue.SimpleQueue[zenoh.SampleKind] = queue.SimpleQueue()
    client.session.liveliness().declare_subscriber(
        f"harvestd/{ROBOT}/alive", lambda s: changes.put(s.kind), history=True
    )
    try:
        assert changes.get(timeout=WAIT_S) == zenoh.SampleKind.PUT
        telemetry.close()
        assert changes.get(timeout=WAIT_S) == zenoh.SampleKind.DELETE
    finally:
        client.close()
        telemetry.close()


def test_commands_reach_the_daemon_and_answer_with_the_new_state(daemon, listener):
    ok, reply = listener.command("start", b'{"bunches": 2}')
    state = {"mode": "harvesting", "phase": None, "fault": None, "held": False}
    assert ok and reply == {"ok": True, "verb": "start", "state": state}
    assert daemon.calls == [("start", {"bunches": 2})]
    ok, reply = listener.command("pause")
    assert ok and reply["state"]["mode"] == "idle" and daemon.calls[-1] == ("pause", {})


@pytest.mark.parametrize(
    ("verb", "payload", "reason"),
    [
        ("resume", None, "not paused"),  # the daemon's own refusal
        ("explode", None, "unknown command 'explode'; expected one of start, stop, pause, resume, home"),
        ("start", b"x" * 65, "payload of 65 bytes is over zenoh.max_command_bytes (64)"),
        ("start", b"{not json", "the payload is not JSON"),
        ("start", b"[1, 2]", "the payload must be a JSON object"),
        ("home", None, "home failed inside the daemon (see its log)"),
    ],
)
def test_bad_commands_are_refused_with_a_reason(listener, verb, payload, reason):
    ok, reply = listener.command(verb, payload)
    assert not ok
    assert reply == {"ok": False, "verb": verb, "reason": reason}


def test_commands_are_refused_unless_allowed(endpoint, daemon):
    with Telemetry(daemon_config(endpoint), daemon) as telemetry:
        client = Listener(endpoint)
        try:
            client.synchronise(telemetry)
            ok, reply = client.command("start")
        finally:
            client.close()
    assert not ok and reply["reason"] == "commands are disabled (zenoh.allow_commands = false)"
    assert daemon.calls == []


def test_an_asyncio_daemon_answers_commands_on_its_own_loop(endpoint):
    loop = asyncio.new_event_loop()
    runner = threading.Thread(target=loop.run_forever, daemon=True)
    runner.start()
    seen_on: list[asyncio.AbstractEventLoop] = []

    async def handle(verb: str, args: Mapping[str, Any]) -> CommandReply:
        seen_on.append(asyncio.get_running_loop())
        await asyncio.sleep(0.01)
        return CommandReply.accept(DaemonState("homing"))

    try:
        with Telemetry(daemon_config(endpoint, allow_commands=True), from_asyncio(loop, handle)) as telemetry:
            client = Listener(endpoint)
            try:
                client.synchronise(telemetry)
                ok, reply = client.command("home")
            finally:
                client.close()
    finally:
        loop.call_soon_threadsafe(loop.stop)
        runner.join()
        loop.close()
    assert ok and reply["state"]["mode"] == "homing" and seen_on == [loop]


def test_session_errors_name_the_problem():
    with pytest.raises(TelemetryError, match=r'mode "client" needs a router in zenoh\.connect'):
        open_session(ZenohConfig(mode="client"))
    with pytest.raises(TelemetryError, match="zenoh: cannot open a session"):
        open_session(ZenohConfig(), listen=["tcp/not-an-address"])


@pytest.mark.parametrize(
    ("settings", "listen", "message"),
    [
        (ZenohConfig(), ["garbage"], 'zenoh.listen: ["garbage"]: Endpoints must be of the form <protocol>/<address>'),
        (ZenohConfig(connect=("nope",)), [], 'zenoh.connect: ["nope"]: Endpoints must be of the form <protocol>/'),
        (ZenohConfig(), ["tcp/not-an-address"], "zenoh: cannot open a session (listening on tcp/not-an-address): "),
        (ZenohConfig(), ["bogus/127.0.0.1:7447"], "zenoh: cannot open a session (listening on bogus/127.0.0.1:7447)"),
    ],
)
def test_session_errors_name_the_endpoint_and_keep_zenohs_internals_out(settings, listen, message):
    with pytest.raises(TelemetryError) as info:
        open_session(settings, listen=listen).close()
    text = str(info.value)
    assert text.startswith(message), text
    assert ".rs" not in text and "/.cargo/" not in text and "Json5Err" not in text and "\n" not in text, text


def test_the_daemon_falls_back_to_a_free_loopback_port_when_the_default_is_taken(caplog):
    blocker = socket.socket()
    blocker.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        blocker.bind(("127.0.0.1", int(DEFAULT_ENDPOINT.rsplit(":", 1)[1])))
        blocker.listen()
    except OSError:
        pass  # someone else holds it: taken either way
    try:
        with caplog.at_level(logging.WARNING, logger="harvestd.telemetry"):
            session = open_daemon_session(ZenohConfig())
        session.close()
    finally:
        blocker.close()
    assert "is taken; listening on a free loopback port" in caplog.text


def test_monitors_look_where_the_daemon_listens():
    assert monitor_endpoints(ZenohConfig()) == [DEFAULT_ENDPOINT]
    assert monitor_endpoints(ZenohConfig(listen=("tcp/0.0.0.0:7500", "tcp/127.0.0.1:0"))) == ["tcp/127.0.0.1:7500"]
    assert monitor_endpoints(ZenohConfig(connect=("tcp/10.0.0.2:7447",), listen=("tcp/0.0.0.0:7500",))) == [
        "tcp/10.0.0.2:7447"
    ]


def test_harvestd_monitor_prints_state_loop_and_picks(endpoint, tmp_path: Path):
    config_file = tmp_path / "config.toml"
    config_file.write_text(f'robot_id = "{ROBOT}"\n[zenoh]\nlisten = ["{endpoint}"]\n')
    with Telemetry(daemon_config(endpoint)) as telemetry:
        telemetry.follow_servo(SampleRing(), stats)
        monitor = subprocess.Popen(
            [sys.executable, "-m", "harvestd", "monitor", "--config", str(config_file), "--count", "3"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        printed: queue.SimpleQueue[str] = queue.SimpleQueue()
        reader = threading.Thread(target=lambda: [printed.put(line) for line in monitor.stdout], daemon=True)
        reader.start()
        lines: list[str] = []

        def publish_until(done: Callable[[], bool], publish: Callable[[int], None]) -> None:
            for i in range(int(WAIT_S / 0.05)):
                if done():
                    return
                publish(i)
                with contextlib.suppress(queue.Empty):
                    lines.append(printed.get(timeout=0.05))
            raise AssertionError(f"the monitor printed {lines}")

        try:
            publish_until(
                lambda: any(" pick " in line for line in lines),
                lambda i: telemetry.publish_pick(
                    PickReport(False, "no feasible sub-space", None, 0.31, "no feasible sub-space")
                ),
            )
            publish_until(
                lambda: monitor.poll() is not None,
                lambda i: telemetry.publish_state(DaemonState("harvesting", phase=f"step-{i}", held=i % 2 == 1)),
            )
            reader.join(WAIT_S)
            _, err = monitor.communicate(timeout=WAIT_S)
        finally:
            monitor.kill()
    while not printed.empty():
        lines.append(printed.get())
    assert monitor.returncode == 0, err
    assert lines[0].startswith(f"watching harvestd/{ROBOT} via {endpoint}")
    states = [line for line in lines if " state " in line]
    assert len(states) == 3
    assert any("mode=harvesting phase=step-" in line and "fault=-" in line and "held" not in line for line in states)
    assert any("mode=harvesting phase=step-" in line and "fault=- held=truss" in line for line in states)
    assert any(" pick    failed  (no feasible sub-space)  plan 0.31 s" in line for line in lines)
    assert any(f"alive   {ROBOT} is up" in line for line in lines)


def test_monitor_refuses_a_client_session_without_a_router(tmp_path: Path):
    config_file = tmp_path / "config.toml"
    config_file.write_text('[zenoh]\nmode = "client"\nconnect = ["tcp/127.0.0.1:1"]\n')
    result = subprocess.run(
        [sys.executable, "-m", "harvestd", "monitor", "--config", str(config_file)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 2
    assert result.stderr.startswith("zenoh: cannot open a session") and len(result.stderr.splitlines()) == 1
