"""The controller fails mid-stream; what did the arm do, and what did the daemon say?

Each case starts a harvest, waits until the arm is on its way to a truss, injects one fault into the
simulated controller (`Sim.closeConnections`, `Sim.setReplyDelay`, `Sim.setDropFraction`, `Sim.stall`)
and then checks, from the controller's own logs, that no servo target was accepted after the daemon
detected the fault (beyond those already in flight when a stalled controller resumes, and none after
its stopJoint), that stopJoint reached the controller once it could, that the fault was seen within a
bound derived from the servo configuration, that `state` on zenoh and the recording carry `fault` with
its reason, that the drivers reconnected, and that nothing moved until `home`.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import pytest
import pytest_asyncio
from fault_rig import (
    MOVING,
    VM_SLACK_S,
    FaultRig,
    Listener,
    command_until_accepted,
    connection_bound_s,
    shut_down,
    silence_bound_s,
    started,
    wait_for,
)

from harvestd.daemon import Daemon
from harvestd.drivers.aubo_types import AuboTimeoutError
from harvestd.states import State

pytestmark = pytest.mark.asyncio(loop_scope="module")

HELD_STILL_S = 1.0  # how long the test watches for motion while the fault is held
STALL_S = 3.0  # longer than the silence bound, so the stall is detected while it lasts
OUTAGE_S = 3.0  # the controller unreachable (rebooting): every reconnection attempt fails meanwhile


@dataclass(frozen=True)
class Case:
    name: str
    inject: Callable[[FaultRig], None]
    clear: Callable[[FaultRig], None]
    reasons: tuple[str, ...]  # what the fault may be called, by whichever part of the daemon sees it first
    in_flight: Callable[[FaultRig], int]  # targets sent before detection that the controller may still accept
    bound: Callable[[FaultRig], float]  # the detection bound, from the configuration
    reconnects: bool  # the connections were lost: the daemon must open new ones


def _nothing(rig: FaultRig) -> None:
    """The fault clears itself (a closed connection is reopened, a stall ends)."""


def _none_in_flight(rig: FaultRig) -> int:
    return 0


def _clear_drops(rig: FaultRig) -> None:
    with contextlib.suppress(AuboTimeoutError):  # its own reply is dropped too; the change takes effect
        rig.call_quickly("Sim.setDropFraction", 0.0, 0)


CASES = [
    Case(
        "connection closed",
        lambda rig: rig.call("Sim.closeConnections"),
        _nothing,
        ("connection_lost",),
        _none_in_flight,
        lambda rig: connection_bound_s(rig.config),
        True,
    ),
    Case(
        "controller unreachable for a while",
        lambda rig: rig.relay.cut(OUTAGE_S),
        _nothing,
        ("connection_lost",),
        _none_in_flight,
        lambda rig: connection_bound_s(rig.config),
        True,
    ),
    Case(
        "replies delayed past the bound",
        lambda rig: rig.call("Sim.setReplyDelay", 4 * rig.config.servo.reply_timeout_s),
        lambda rig: rig.call("Sim.setReplyDelay", 0.0),
        ("no_reply",),
        _none_in_flight,
        lambda rig: silence_bound_s(rig.config),
        False,
    ),
    Case(
        "replies dropped",
        lambda rig: rig.call("Sim.setDropFraction", 1.0, 7),
        _clear_drops,
        ("no_reply",),
        _none_in_flight,
        lambda rig: silence_bound_s(rig.config),
        False,
    ),
    Case(
        "controller stalls, then resumes",
        lambda rig: rig.call("Sim.stall", STALL_S),
        _nothing,
        ("no_reply",),
        lambda rig: rig.config.servo.max_missed_replies + 1,  # queued in its socket, read when it resumes
        lambda rig: silence_bound_s(rig.config),
        False,
    ),
]


def assert_reconnected_with_backoff(rig: FaultRig, cut: float, first_stop: float) -> None:
    """Both connections (the servo thread's, the driver's) kept trying through the outage, each attempt at
    least the minimum backoff after its previous one (a client hammering the controller would try every tick),
    and stopJoint went out within the longest backoff of the controller being back."""
    assert rig.relay is not None
    arm = rig.config.arm
    attempts = [t for t in rig.relay.refused if t < cut + OUTAGE_S]
    assert len(attempts) >= 2, "no attempt to reconnect during the outage"
    most = 2 * (OUTAGE_S / arm.reconnect_backoff_min_s + 1)
    assert len(attempts) <= most, f"{len(attempts)} attempts in {OUTAGE_S:g} s (with backoff at most {most:.0f})"
    back = cut + OUTAGE_S
    assert first_stop - back <= arm.reconnect_backoff_max_s + VM_SLACK_S, f"stopJoint {first_stop - back:.2f} s late"


@dataclass
class Harvester:
    """One daemon for every case (start-up costs seconds on this VM); each case leaves it homed and idle."""

    rig: FaultRig
    daemon: Daemon
    run: asyncio.Task[int]
    listener: Listener
    reasons: list[str] = field(default_factory=list)


@pytest_asyncio.fixture(loop_scope="module", scope="module")
async def harvester(tmp_path_factory):
    rig = FaultRig(tmp_path_factory.mktemp("faults_controller"), relay=True)
    try:
        daemon = rig.daemon()
        run = await started(daemon)
        yield Harvester(rig, daemon, run, rig.listen())
        if not run.done():
            await shut_down(daemon, run)
    finally:
        rig.close()


@pytest.mark.parametrize("case", CASES, ids=[case.name for case in CASES])
async def test_a_controller_fault_mid_stream_stops_the_arm_and_holds_until_home(harvester, case):
    rig, daemon, listener = harvester.rig, harvester.daemon, harvester.listener
    assert daemon.states.state is State.IDLE
    assert (await daemon.command("start", {})).accepted
    await wait_for(lambda: daemon.states.state in MOVING and not rig.sim.state().steady, "the arm on its way")
    before = rig.accepted_count()
    connections = rig.counters()["connections"]

    injected = time.monotonic()
    case.inject(rig)
    detected = await wait_for(lambda: daemon.states.state is State.FAULT, "the fault")
    reason = daemon.states.snapshot.fault or ""
    harvester.reasons.append(reason)
    assert reason.startswith(case.reasons), reason
    assert detected - injected <= case.bound(rig), f"seen after {detected - injected:.2f} s: {reason}"
    await wait_for(lambda: any(r == reason for _, r in listener.faults()), "the fault on zenoh", timeout=5.0)

    case.clear(rig)
    await wait_for(lambda: any(t > injected for t in rig.stop_joint_times()), "stopJoint at the controller")
    first_stop = min(t for t in rig.stop_joint_times() if t > injected)
    await wait_for(lambda: rig.sim.state().servo_mode == 0, "servo mode left")
    since = rig.accepted(before)[:, 0]
    assert (since > detected).sum() <= case.in_flight(rig), "targets accepted after the fault was detected"
    assert not (since > first_stop).any(), "a target accepted after stopJoint"

    if case.reconnects:
        await wait_for(lambda: rig.counters()["connections_open"] >= 3, "the daemon's connections back")
        assert rig.counters()["connections"] >= connections + 2  # the servo thread's and the driver's
    if case.name == "controller unreachable for a while":
        assert_reconnected_with_backoff(rig, injected, first_stop)
    held, moves = rig.accepted_count(), rig.counters()["moves"]
    await asyncio.sleep(HELD_STILL_S)
    assert rig.accepted_count() == held and rig.counters()["moves"] == moves, "motion while the fault was held"
    assert rig.sim.state().steady
    refused = await daemon.command("start", {})
    assert not refused.accepted and refused.reason.startswith("start: in fault (")

    commanded = await command_until_accepted(daemon, "home")
    await wait_for(lambda: daemon.states.state is State.IDLE, "homed and idle again")
    resumed = rig.accepted(held)[:, 0]
    assert len(resumed) and resumed[0] > commanded, "the stream came back before the command"
    assert rig.sim.state().servo_mode == 1


async def test_the_recording_holds_every_fault_with_its_reason_and_the_recovery(harvester):
    assert harvester.reasons, "run with the cases above"
    await shut_down(harvester.daemon, harvester.run)
    events = harvester.rig.recorded_events()
    for reason in harvester.reasons:
        assert any(event.endswith(f"-> fault ({reason})") for event in events), (reason, events)
    assert sum(event.startswith("command home: accepted") for event in events) == len(harvester.reasons)
    assert sum(event.startswith("recovered from the fault") for event in events) == len(harvester.reasons)
