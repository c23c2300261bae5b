"""The notify protocol over a real unix datagram socket standing in for systemd, and the unit file itself."""

from __future__ import annotations

import configparser
import os
import shutil
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from harvestd.sd_notify import Notifier, WatchdogFeeder, watchdog_interval

REPO = Path(__file__).resolve().parents[1]
UNIT = REPO / "systemd" / "harvestd.service"
WAIT_S = 5.0


class FakeSystemd:
    """The receiving end of $NOTIFY_SOCKET: a bound AF_UNIX datagram socket."""

    def __init__(self, address: str) -> None:
        self.socket = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.socket.bind(address)
        self.socket.settimeout(WAIT_S)

    def receive(self, timeout: float = WAIT_S) -> str:
        self.socket.settimeout(timeout)
        return self.socket.recv(4096).decode()

    def drain(self) -> list[str]:
        out = []
        self.socket.setblocking(False)
        try:
            while True:
                out.append(self.socket.recv(4096).decode())
        except BlockingIOError:
            return out
        finally:
            self.socket.setblocking(True)

    def close(self) -> None:
        self.socket.close()


@pytest.fixture
def systemd(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[FakeSystemd]:
    path = str(tmp_path / "notify")
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    fake = FakeSystemd(path)
    yield fake
    fake.close()


def test_the_notifier_speaks_the_notify_protocol(systemd):
    notifier = Notifier()
    assert notifier.enabled

    notifier.status("homing")
    notifier.ready("homed, idle")
    notifier.watchdog()
    notifier.stopping()

    assert [systemd.receive() for _ in range(4)] == [
        "STATUS=homing",
        "READY=1\nSTATUS=homed, idle",
        "WATCHDOG=1",
        "STOPPING=1",
    ]


def test_an_abstract_notify_socket_works_too(monkeypatch):
    name = f"harvestd-test-{os.getpid()}"
    fake = FakeSystemd("\0" + name)
    monkeypatch.setenv("NOTIFY_SOCKET", "@" + name)
    try:
        Notifier().ready()
        assert fake.receive() == "READY=1"
    finally:
        fake.close()


def test_outside_systemd_every_call_is_a_no_op(monkeypatch):
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    monkeypatch.delenv("WATCHDOG_USEC", raising=False)
    notifier = Notifier()
    notifier.ready()
    notifier.watchdog()
    assert not notifier.enabled
    feeder = WatchdogFeeder(notifier, lambda: True)
    feeder.start()
    assert feeder.interval_s is None
    feeder.stop()


def test_the_watchdog_interval_is_half_of_watchdog_usec_for_this_process(monkeypatch):
    monkeypatch.setenv("WATCHDOG_USEC", "10000000")
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    assert watchdog_interval() == 5.0
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid() + 1))
    assert watchdog_interval() is None  # meant for another process
    monkeypatch.delenv("WATCHDOG_PID")
    monkeypatch.setenv("WATCHDOG_USEC", "soon")
    assert watchdog_interval() is None


def test_the_watchdog_is_fed_only_while_the_servo_loop_is_healthy(systemd):
    healthy = threading.Event()
    healthy.set()
    feeder = WatchdogFeeder(Notifier(), healthy.is_set, interval_s=0.02)
    feeder.start()
    try:
        assert [systemd.receive() for _ in range(3)] == ["WATCHDOG=1"] * 3

        healthy.clear()
        time.sleep(0.1)  # let a pet that raced the change arrive, then look at what came
        after = systemd.drain()
        assert "STATUS=servo loop not running: watchdog no longer fed" in after
        assert after.index("STATUS=servo loop not running: watchdog no longer fed") == len(after) - 1
        with pytest.raises(TimeoutError):
            systemd.receive(timeout=0.3)  # fifteen intervals: not one pet

        healthy.set()
        assert systemd.receive() == "WATCHDOG=1"
    finally:
        feeder.stop()


def test_a_dead_servo_loop_stops_the_pets(systemd):
    """The real predicate: `ServoLoop.alive` against the simulated controller."""
    from harvestd.config import Config
    from harvestd.control.limiter import JointLimits
    from harvestd.drivers.aubo_sync import AuboSyncClient
    from harvestd.servo.loop import ServoLoop
    from harvestd.servo.settings import ServoSettings
    from sim_drivers.arcs import SimArcsThread

    sim = SimArcsThread()
    host, port = sim.start()
    config = Config()
    loop = ServoLoop(
        AuboSyncClient(host, port), JointLimits.from_arm_config(config.arm), ServoSettings.from_config(config)
    )
    feeder = WatchdogFeeder(Notifier(), lambda: loop.alive, interval_s=0.02)
    try:
        loop.start()
        feeder.start()
        assert [systemd.receive() for _ in range(2)] == ["WATCHDOG=1"] * 2
        loop.stop()
        time.sleep(0.1)
        assert systemd.drain()[-1] == "STATUS=servo loop not running: watchdog no longer fed"
        with pytest.raises(TimeoutError):
            systemd.receive(timeout=0.2)
    finally:
        feeder.stop()
        loop.stop()
        sim.stop()


def unit() -> configparser.ConfigParser:
    parser = configparser.ConfigParser(strict=False, interpolation=None)  # systemd repeats keys (DeviceAllow)
    parser.optionxform = str  # type: ignore[assignment,method-assign]
    parser.read(UNIT)
    return parser


def test_the_unit_runs_the_daemon_as_a_notify_service_with_a_watchdog():
    service = unit()["Service"]
    assert service["Type"] == "notify"
    assert service["ExecStart"] == "/opt/harvestd/.venv/bin/harvestd run --config /etc/harvestd/config.toml"
    assert int(service["WatchdogSec"]) >= 2 * 5  # fed every 5 s at most
    assert service["Restart"] == "on-failure"
    assert "RestartPreventExitStatus" not in service  # a controller still booting at start-up exits 2: retry
    assert int(unit()["Unit"]["StartLimitBurst"]) >= 3
    assert service["User"] == "harvestd" and "plugdev" in service["SupplementaryGroups"].split()
    assert service["LimitRTPRIO"] == "99" and service["LimitMEMLOCK"] == "infinity"
    assert unit()["Install"]["WantedBy"] == "multi-user.target"


def test_the_hardening_leaves_real_time_and_the_camera_alone():
    text = UNIT.read_text()
    settings = [line for line in text.splitlines() if line and not line.startswith("#")]
    for forbidden in ("RestrictRealtime=yes", "PrivateDevices=yes", "MemoryDenyWriteExecute=yes"):
        assert forbidden not in settings
    assert "DeviceAllow=char-usb_device rw" in settings
    assert "ProtectSystem=strict" in settings and "NoNewPrivileges=yes" in settings
    assert "StateDirectory=harvestd" in settings  # where recordings can go under ProtectSystem=strict


def test_systemd_accepts_the_unit(tmp_path):
    """`systemd-analyze verify` with ExecStart pointed at this checkout's harvestd."""
    analyze = shutil.which("systemd-analyze")
    assert analyze is not None, "systemd-analyze is part of systemd; install systemd to run this test"
    harvestd = shutil.which("harvestd", path=str(Path(sys.executable).parent)) or shutil.which("harvestd")
    assert harvestd is not None
    copy = tmp_path / "harvestd.service"
    copy.write_text(UNIT.read_text().replace("/opt/harvestd/.venv/bin/harvestd", harvestd))

    result = subprocess.run([analyze, "verify", str(copy)], capture_output=True, text=True, timeout=60)

    assert result.returncode == 0, result.stderr
    assert "Unknown" not in result.stderr and "ignoring" not in result.stderr, result.stderr
