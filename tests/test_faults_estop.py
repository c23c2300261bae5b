"""The controller raises a protective stop or an emergency stop while the arm approaches, cuts or retracts.

Checked from the simulated controller's logs: the stream stops at once (no servo target accepted after
the daemon saw the stop, at most the one target whose refusal revealed it refused), the stop is seen
within a bound derived from the mode poll, the truss's attempt is recorded as a fault with the stop's
reason (or, cut already, the truss waits in the gripper and `home` takes it to the bin first), and nothing
moves until a command: a protective stop is unlocked by `home`, an emergency stop must first be released at
the controller (until then `home` fails and the fault is held again).
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass, field

import pytest
import pytest_asyncio
from fault_rig import FaultRig, Listener, command_until_accepted, mode_poll_bound_s, shut_down, started, wait_for

from harvestd.daemon import Daemon
from harvestd.states import State

pytestmark = pytest.mark.asyncio(loop_scope="module")

HELD_STILL_S = 0.5
# Whichever part of the daemon meets the stop first names it: the mode poll, the refused target, the
# refused tool output (the cutter or gripper switched in the cut and retract phases).
STOP_REASONS = ("safety_mode: ", "robot_mode: ", "call_refused: ", "tool output ")


@dataclass
class Harvester:
    rig: FaultRig
    daemon: Daemon
    run: asyncio.Task[int]
    listener: Listener
    reasons: list[str] = field(default_factory=list)
    notes: list[tuple[str, str]] = field(default_factory=list)  # how each truss's attempt was noted: start, end


@pytest_asyncio.fixture(loop_scope="module", scope="module")
async def harvester(tmp_path_factory):
    rig = FaultRig(tmp_path_factory.mktemp("faults_estop"), max_retries=10)
    try:
        daemon = rig.daemon()
        run = await started(daemon)
        yield Harvester(rig, daemon, run, rig.listen())
        if not run.done():
            await shut_down(daemon, run)
    finally:
        rig.close()


PROTECTIVE, EMERGENCY = "Sim.triggerProtectiveStop", "Sim.triggerEmergencyStop"


def note_of(reason: str, in_gripper: bool) -> tuple[str, str]:
    """How the daemon notes the truss a stop interrupted: a failed attempt, or a truss cut and in the gripper."""
    if in_gripper:
        return "fault with the truss of (", f" in the gripper: {reason}"
    return "fault at (", f": {reason}; trying again"


# Each phase under some stop, and each stop in more than one phase (the suite's time is shared).
CASES = [
    (PROTECTIVE, State.APPROACHING),
    (EMERGENCY, State.APPROACHING),
    (EMERGENCY, State.CUTTING),
    (PROTECTIVE, State.RETRACTING),
]


@pytest.mark.parametrize(("stop", "phase"), CASES, ids=[f"{s.split('trigger')[1]}-{p}" for s, p in CASES])
async def test_a_stop_raised_by_the_controller_ends_the_stream_records_the_truss_and_waits_for_a_command(
    harvester, stop, phase
):
    rig, daemon, listener = harvester.rig, harvester.daemon, harvester.listener
    assert daemon.states.state is State.IDLE
    assert (await daemon.command("start", {})).accepted
    await wait_for(lambda: daemon.states.state is phase, f"the arm {phase}")
    refused_before = rig.counters()["servo_refused"]
    notes_before = len(rig.log.lines)

    raised = time.monotonic()
    rig.call(stop)
    seen = await wait_for(lambda: daemon.states.state is State.FAULT, "the fault")
    reason = daemon.states.snapshot.fault or ""
    harvester.reasons.append(reason)
    assert reason.startswith(STOP_REASONS), reason
    assert seen - raised <= mode_poll_bound_s(rig.config), f"seen after {seen - raised:.2f} s"
    assert not (rig.accepted(0)[:, 0] > seen).any(), "a target accepted after the stop was seen"
    assert rig.counters()["servo_refused"] - refused_before <= 1, "the stream went on into a stopped controller"
    await wait_for(lambda: any(r == reason for _, r in listener.faults()), "the fault on zenoh", timeout=5.0)

    in_gripper = rig.world.held  # cut before the stop: it waits in the gripper, no failed attempt
    start, end = note_of(reason, in_gripper is not None)
    harvester.notes.append((start, end))
    await wait_for(lambda: any(line.endswith(end) for line in rig.log.lines[notes_before:]), "the outcome")
    assert next(line for line in rig.log.lines[notes_before:] if line.endswith(end)).startswith(start)

    held = rig.accepted_count()
    await asyncio.sleep(HELD_STILL_S)
    assert rig.accepted_count() == held and rig.sim.state().steady, "motion while the stop was held"
    if stop == EMERGENCY:
        assert (await daemon.command("home", {})).accepted  # refused by the controller: still held
        await wait_for(lambda: (daemon.states.snapshot.fault or "").startswith("recovery failed"), "recovery refused")
        assert "RobotEmergencyStop: release it at the controller first" in (daemon.states.snapshot.fault or "")
        rig.call("Sim.releaseEmergencyStop")
        await asyncio.sleep(HELD_STILL_S)
        assert daemon.states.state is State.FAULT and rig.accepted_count() == held, "released, yet it moved"
    commanded = await command_until_accepted(daemon, "home")
    await wait_for(lambda: daemon.states.state is State.IDLE, "homed and idle again")
    resumed = rig.accepted(held)[:, 0]
    assert len(resumed) and resumed[0] > commanded
    state = rig.sim.state()
    assert state.safety == "Normal" and state.mode == "Running" and not any(state.tool_outputs)
    assert rig.world.held is None and (in_gripper is None or in_gripper in rig.world.harvested)


async def test_the_recording_holds_every_stop_and_its_truss(harvester):
    assert harvester.reasons, "run with the cases above"
    await shut_down(harvester.daemon, harvester.run)
    events = harvester.rig.recorded_events()
    for reason in harvester.reasons:
        assert any(event.endswith(f"-> fault ({reason})") for event in events), (reason, events)
    for start, end in harvester.notes:
        assert any(event.startswith(start) and event.endswith(end) for event in events), (start, end)
