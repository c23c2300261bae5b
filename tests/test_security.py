"""What the harvester exposes on a network, and what a hostile zenoh command can do: nothing it should.

Listening sockets are read from the kernel (`/proc/net/*` rows whose inodes this process holds), so "loopback
only" is checked on what was really bound, not on configuration text. Commands go through real zenoh sessions
to the daemon's `Telemetry` queryable; its handler moves the simulated controller's arm (a `moveJoint` over a
real socket), so a command that gets through is motion, and "no motion" is read off the controller.
"""

from __future__ import annotations

import contextlib
import dataclasses
import ipaddress
import json
import os
import socket
import time
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from sim_controller import PoweredController, wait_for

from harvestd.cli import build_parser
from harvestd.config import Config, ZenohConfig, parse_config
from harvestd.errors import ConfigError
from harvestd.telemetry import (
    CommandReply,
    DaemonState,
    Telemetry,
    TelemetryError,
    open_daemon_session,
    open_session,
    session_config,
)

WAIT_S = 10.0  # an upper bound for waits, never a timing assertion
ROBOT = "sec-bot"
HOME = tuple(np.radians(Config().arm.home_deg))
LISTEN = "0A"  # TCP_LISTEN in /proc/net/tcp


# --- what this process has bound ----------------------------------------------------------------------------


def bound_sockets(pids: tuple[str, ...] = ("self",)) -> set[tuple[str, str, str]]:
    """(table, local address, state) of every socket these processes hold (this one by default), from /proc/net."""
    inodes = set()
    for pid, fd in ((p, fd) for p in pids for fd in os.listdir(f"/proc/{p}/fd")):
        with_link = f"/proc/{pid}/fd/{fd}"
        try:
            link = os.readlink(with_link)
        except OSError:
            continue
        if link.startswith("socket:["):
            inodes.add(link[len("socket:[") : -1])
    found = set()
    for table in ("tcp", "tcp6", "udp", "udp6"):
        for line in Path(f"/proc/net/{table}").read_text().splitlines()[1:]:
            fields = line.split()
            if fields[9] in inodes:
                found.add((table, fields[1], fields[3]))
    return found


def address_of(table: str, local: str) -> tuple[ipaddress.IPv4Address | ipaddress.IPv6Address, int]:
    host, port = local.split(":")
    raw = bytes.fromhex(host)
    if table.endswith("6"):  # four host-order 32-bit words
        raw = b"".join(raw[i : i + 4][::-1] for i in range(0, 16, 4))
        return ipaddress.IPv6Address(raw), int(port, 16)
    return ipaddress.IPv4Address(raw[::-1]), int(port, 16)


def new_listeners(before: set[tuple[str, str, str]], pids: tuple[str, ...] = ("self",)) -> list[tuple[Any, int]]:
    now = bound_sockets(pids)
    return [address_of(t, a) for t, a, state in now - before if t.startswith("tcp") and state == LISTEN]


def this_process_and_its_children() -> tuple[str, ...]:
    children = (Path(f"/proc/self/task/{tid}/children").read_text().split() for tid in os.listdir("/proc/self/task"))
    return ("self", *(pid for pids in children for pid in pids))


def new_udp(before: set[tuple[str, str, str]]) -> list[tuple[Any, int]]:
    return [address_of(t, a) for t, a, _ in bound_sockets() - before if t.startswith("udp")]


def non_loopback_address() -> str | None:
    """This machine's address on its default route, if it has one (a UDP connect sends nothing)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        try:
            probe.connect(("192.0.2.1", 9))
        except OSError:
            return None
        address = probe.getsockname()[0]
    return None if ipaddress.ip_address(address).is_loopback else address


# --- the simulated controller -------------------------------------------------------------------------------


def test_the_simulated_controller_of_harvestd_run_sim_listens_on_loopback_only():
    from harvestd.commands.run import simulated_controller  # brings the daemon (and torch): only for this test

    before = bound_sockets()
    with simulated_controller(Config().with_sim(), None) as (config, _scenes):  # `harvestd sim-arm` as a child
        listeners = new_listeners(before, this_process_and_its_children())
        assert config.arm.host == "127.0.0.1"
        assert listeners and all(host.is_loopback for host, _ in listeners), listeners
        outside = non_loopback_address()
        if outside is not None:
            with pytest.raises(ConnectionRefusedError):
                socket.create_connection((outside, config.arm.port), timeout=2).close()
        socket.create_connection(("127.0.0.1", config.arm.port), timeout=2).close()


def test_harvestd_sim_arm_listens_on_loopback_unless_told_otherwise():
    assert build_parser().parse_args(["sim-arm"]).host == "127.0.0.1"


# --- zenoh defaults -----------------------------------------------------------------------------------------


def test_the_default_configuration_takes_no_commands_and_scouts_nothing():
    settings = Config().zenoh
    assert (settings.allow_commands, settings.multicast_scouting, settings.listen) == (False, False, ())


def test_the_daemon_session_by_default_listens_on_loopback_only_and_opens_no_udp_socket():
    before = bound_sockets()
    session = open_daemon_session(Config().zenoh)
    try:
        listeners = new_listeners(before)
        assert listeners and all(host.is_loopback for host, _ in listeners), listeners
        assert new_udp(before) == []  # no multicast scouting socket
    finally:
        session.close()


def test_a_monitor_session_listens_nowhere():
    before = bound_sockets()
    session = open_session(ZenohConfig(connect=("tcp/127.0.0.1:9",)), listen=())
    try:
        assert new_listeners(before) == [] and new_udp(before) == []
    finally:
        session.close()


# --- commands against an arm ----------------------------------------------------------------------------------


class MovingDaemon:
    """A command handler that moves the arm on every command it is given (as `start` and `home` would)."""

    def __init__(self, arm: PoweredController) -> None:
        self.arm = arm
        self.calls: list[tuple[str, Mapping[str, Any]]] = []

    def __call__(self, verb: str, args: Mapping[str, Any]) -> CommandReply:
        self.calls.append((verb, dict(args)))
        target = [q + 0.2 for q in HOME]
        self.arm.control.call("rob1.MotionControl.moveJoint", [target, 2.0, 1.0, 0.0, 0.0])
        return CommandReply.accept(DaemonState("homing"))


@pytest.fixture(scope="module")
def arm() -> Iterator[PoweredController]:
    arm = PoweredController(HOME)
    yield arm
    arm.close()


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


class Operator:
    """A zenoh session on the operator's side, asking the daemon's cmd/* queryable."""

    def __init__(self, endpoint: str) -> None:
        self.session = open_session(ZenohConfig(connect=(endpoint,)), listen=())

    def ask(self, verb: str, payload: bytes | None = None) -> tuple[bool, dict[str, Any]]:
        """The one reply (ok, body); retried while the daemon's queryable is not yet known to this session."""
        deadline = time.monotonic() + WAIT_S
        while True:
            replies = list(self.session.get(f"harvestd/{ROBOT}/cmd/{verb}", payload=payload, timeout=WAIT_S))
            if replies or time.monotonic() > deadline:
                break
            time.sleep(0.05)
        assert len(replies) == 1, replies
        reply = replies[0]
        if reply.ok is not None:
            return True, json.loads(reply.ok.payload.to_bytes())
        return False, json.loads(reply.err.payload.to_bytes())

    def close(self) -> None:
        self.session.close()


@contextlib.contextmanager
def daemon_and_operator(arm: PoweredController, **zenoh_settings: Any) -> Iterator[tuple[Operator, MovingDaemon]]:
    """A daemon's telemetry with these `[zenoh]` settings on a free loopback port, and an operator connected to it."""
    endpoint = free_endpoint()
    settings = ZenohConfig(listen=(endpoint,), **zenoh_settings)
    daemon = MovingDaemon(arm)
    with Telemetry(dataclasses.replace(Config(), robot_id=ROBOT, zenoh=settings), daemon):
        operator = Operator(endpoint)
        try:
            yield operator, daemon
        finally:
            operator.close()
    arm.control.call("rob1.MotionControl.stopMove", [True, True])
    wait_for(lambda: arm.sim.state().steady, "the arm at rest")


@pytest.fixture
def commands_disabled(arm: PoweredController) -> Iterator[tuple[Operator, MovingDaemon]]:
    with daemon_and_operator(arm) as pair:
        yield pair


@pytest.fixture
def commands_allowed(arm: PoweredController) -> Iterator[tuple[Operator, MovingDaemon]]:
    with daemon_and_operator(arm, allow_commands=True) as pair:
        yield pair


def assert_no_motion(arm: PoweredController, q_before: np.ndarray) -> None:
    time.sleep(0.3)  # a moveJoint that got through would have moved the arm visibly by now
    np.testing.assert_allclose(arm.q(), q_before, atol=1e-9)
    assert arm.sim.state().steady


BIG = 1 << 20


@pytest.mark.parametrize(
    ("verb", "payload", "reason"),
    [
        ("start", b"{}", "commands are disabled (zenoh.allow_commands = false)"),
        ("home", None, "commands are disabled (zenoh.allow_commands = false)"),
        ("start", b" " * BIG, f"payload of {BIG} bytes is over zenoh.max_command_bytes (4096)"),
    ],
)
def test_commands_are_refused_with_a_reason_and_no_motion_unless_allowed(arm, commands_disabled, verb, payload, reason):
    operator, daemon = commands_disabled
    q_before = arm.q()
    ok, reply = operator.ask(verb, payload)
    assert (ok, reply) == (False, {"ok": False, "verb": verb, "reason": reason})
    assert daemon.calls == []
    assert_no_motion(arm, q_before)


@pytest.mark.parametrize(
    ("verb", "payload", "reason"),
    [
        ("start", b"x" * 4097, "payload of 4097 bytes is over zenoh.max_command_bytes (4096)"),
        (
            "start",
            b'{"pad": "' + b"x" * BIG + b'"}',
            f"payload of {BIG + 11} bytes is over zenoh.max_command_bytes (4096)",
        ),
        ("start", b"[" * 3000 + b"]" * 1000, "the payload is not JSON"),
        ("start", b'{"bunches": NaN}', "the payload is not JSON"),
        ("start", b"\xff\xfe{}", "the payload is not JSON"),
        ("start", b'{"bunches": 2', "the payload is not JSON"),
        ("start", b'"start"', "the payload must be a JSON object"),
        ("start/now", None, "unknown command 'start/now'; expected one of start, stop, pause, resume, home"),
        ("reboot", b"{}", "unknown command 'reboot'; expected one of start, stop, pause, resume, home"),
    ],
)
def test_malformed_and_oversized_commands_are_refused_without_motion(arm, commands_allowed, verb, payload, reason):
    operator, daemon = commands_allowed
    q_before = arm.q()
    ok, reply = operator.ask(verb, payload)
    assert (ok, reply) == (False, {"ok": False, "verb": verb, "reason": reason})
    assert daemon.calls == []
    assert_no_motion(arm, q_before)


def test_an_allowed_command_of_exactly_the_size_bound_gets_through_and_moves(arm, commands_allowed):
    operator, daemon = commands_allowed
    q_before = arm.q()
    payload = b'{"pad": "' + b"x" * (4096 - 11) + b'"}'
    ok, reply = operator.ask("home", payload)
    assert ok and reply["state"]["mode"] == "homing"
    assert daemon.calls == [("home", {"pad": "x" * (4096 - 11)})]
    wait_for(lambda: np.max(np.abs(arm.q() - q_before)) > 0.01, "the arm moving")  # this is what the rest guard


# --- zenoh.config_file ------------------------------------------------------------------------------------------


def test_a_missing_zenoh_config_file_is_a_config_error():
    with pytest.raises(ConfigError, match=r'^c\.toml: zenoh\.config_file: no such file: "/no/such/zenoh\.json5"$'):
        parse_config('[zenoh]\nconfig_file = "/no/such/zenoh.json5"\n', "c.toml")


def test_a_zenoh_config_file_zenoh_cannot_read_is_a_one_line_error(tmp_path):
    path = tmp_path / "zenoh.json5"
    path.write_text('{mode: "peer", listen: {endpoints: ["tcp/127.0.0.1:0"]}, no_such_key: 1}')
    with pytest.raises(TelemetryError) as caught:
        session_config(ZenohConfig(config_file=str(path)), [])
    message = str(caught.value)
    assert message.startswith(f"zenoh.config_file: {path}: ") and "no_such_key" in message and "\n" not in message


def test_the_zenoh_config_file_wins_where_it_sets_a_key_and_harvestd_fills_in_the_rest(tmp_path):
    path = tmp_path / "zenoh.json5"
    path.write_text(
        "{ // TLS-only listening and no scouting, as docs/security.md suggests\n"
        '  listen: { endpoints: ["tcp/127.0.0.1:17447"] },\n'
        "  scouting: { multicast: { enabled: false } },\n"
        "  transport: { link: { tls: { enable_mtls: true } } },\n"
        "}\n"
    )
    settings = ZenohConfig(config_file=str(path), connect=("tcp/10.0.0.2:7447",), multicast_scouting=True)
    config = session_config(settings, ["tcp/127.0.0.1:7447"])
    assert json.loads(config.get_json("listen/endpoints")) == ["tcp/127.0.0.1:17447"]  # the file's
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False  # the file's, over [zenoh]'s true
    assert json.loads(config.get_json("transport/link/tls/enable_mtls")) is True  # only the file has it
    assert json.loads(config.get_json("connect/endpoints")) == ["tcp/10.0.0.2:7447"]  # [zenoh]'s: the file has none
    assert json.loads(config.get_json("mode")) == "peer"  # [zenoh]'s default


def test_a_zenoh_config_file_with_access_control_only_keeps_listening_on_loopback(tmp_path):
    path = tmp_path / "zenoh.json5"
    path.write_text('{access_control: {enabled: false, default_permission: "deny"}}')
    before = bound_sockets()
    session = open_daemon_session(ZenohConfig(config_file=str(path)))
    try:
        listeners = new_listeners(before)
        assert listeners and all(host.is_loopback for host, _ in listeners), listeners
        assert new_udp(before) == []
    finally:
        session.close()


FARM_CONFIG = Path(__file__).resolve().parents[1] / "docs" / "zenoh-farm.json5"


def farm_session(endpoint: str, operator: dict[str, Any]) -> zenoh.Session:
    """The daemon's session from docs/zenoh-farm.json5 as shipped, moved to plain TCP on loopback (no certificates
    here): the farm interface becomes `lo`, and the operator subject is `operator`."""
    config = zenoh.Config.from_file(str(FARM_CONFIG))
    config.insert_json5("listen/endpoints", json.dumps([endpoint]))
    config.insert_json5("transport/link/protocols", json.dumps(["tcp"]))
    config.insert_json5("access_control/subjects", json.dumps([{"id": "farm-network", "interfaces": ["lo"]}, operator]))
    return zenoh.open(config)


@pytest.mark.parametrize(
    ("operator", "commands_pass"),
    [
        ({"id": "operator", "interfaces": ["lo"], "cert_common_names": ["operator.farm.example"]}, False),
        ({"id": "operator", "interfaces": ["lo"]}, True),
    ],
    ids=["without-the-operator-certificate", "operator-subject-matches"],
)
def test_the_documented_access_control_lets_telemetry_out_and_commands_in_only_from_the_operator(
    arm, operator, commands_pass
):
    endpoint = free_endpoint()
    settings = ZenohConfig(allow_commands=True)
    daemon = MovingDaemon(arm)
    q_before = arm.q()
    states: list[bytes] = []
    config = dataclasses.replace(Config(), robot_id=ROBOT, zenoh=settings)
    with farm_session(endpoint, operator) as session, Telemetry(config, daemon, session=session) as telemetry:
        client = Operator(endpoint)
        try:
            client.session.declare_subscriber(f"harvestd/{ROBOT}/state", lambda sample: states.append(b"state"))
            telemetry.publish_state(DaemonState("idle"))
            wait_for(lambda: states, "telemetry reaching the operator")  # the "telemetry" rule lets it out
            if commands_pass:
                ok, reply = client.ask("home", b"{}")
                assert ok and reply["state"]["mode"] == "homing"
            else:
                time.sleep(0.3)  # the queryable is known to the operator by now, if it is allowed to be
                replies = list(client.session.get(f"harvestd/{ROBOT}/cmd/home", payload=b"{}", timeout=1.0))
                assert replies == []
        finally:
            client.close()
    if commands_pass:
        assert daemon.calls == [("home", {})]
        wait_for(lambda: np.max(np.abs(arm.q() - q_before)) > 0.01, "the arm moving")
        arm.control.call("rob1.MotionControl.stopMove", [True, True])
        wait_for(lambda: arm.sim.state().steady, "the arm at rest")
    else:
        assert daemon.calls == []
        assert_no_motion(arm, q_before)
