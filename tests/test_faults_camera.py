"""The camera or the detector fails on a look: no plan from that look, the reason said, the stream undisturbed.

The worker runs in a thread of this process here, so the test reaches the simulated D415 the daemon reads
(`inject_timeout`, `inject_stale`, `inject_zero_depth`) and the detector it runs. Each case injects one bad
look while the daemon is idle, starts a harvest and checks: the daemon said why the look was no good and
looked again; the arm held still until a good look (so nothing was planned from the bad one) and then went
on to a truss; the servo stream never stopped (no fault, no gap near the fault bound, the controller's log
full). Looks failing `LOOK_ATTEMPTS` times in a row are a fault: held without motion until `home`.
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest
import pytest_asyncio
from fault_rig import FaultRig, Listener, shut_down, started, wait_for

import harvestd.worker
from harvestd.config import Config
from harvestd.daemon import Daemon
from harvestd.harvest_cycle import LOOK_ATTEMPTS
from harvestd.states import State
from harvestd.worker import frame_problem
from sim_drivers.d415 import SimulatedD415
from sim_drivers.greenhouse import generate_greenhouse

in_the_daemons_loop = pytest.mark.asyncio(loop_scope="module")

SEED_FOR_PARTS = 3


def camera() -> SimulatedD415:
    state = harvestd.worker._state  # the worker's thread in this process: its camera is the daemon's
    assert state is not None and isinstance(state.camera, SimulatedD415)
    return state.camera


def fail_the_detector_once() -> None:
    detector: Any = harvestd.worker._state.detector  # type: ignore[union-attr]

    def failing(image: Any) -> Any:
        del detector.detect  # the detector's own method again from the next frame on
        raise RuntimeError("CUDA error: an illegal memory access was encountered")

    detector.detect = failing


@dataclass(frozen=True)
class Case:
    name: str
    inject: Any
    said: str  # in the daemon's line about the failed look


CASES = [
    Case("frame timeout", lambda: camera().inject_timeout(1), "camera: simulated D415: no frame within"),
    Case("stale frame", lambda: camera().inject_stale(1), "s old (limit 0.25 s)"),
    Case("all-zero depth", lambda: camera().inject_zero_depth(1), "has no valid depth"),
    Case("detector exception", fail_the_detector_once, "perception: RuntimeError: CUDA error"),
]


@dataclass
class Harvester:
    rig: FaultRig
    daemon: Daemon
    run: asyncio.Task[int]
    listener: Listener
    said: list[str] = field(default_factory=list)


@pytest_asyncio.fixture(loop_scope="module", scope="module")
async def harvester(tmp_path_factory):
    rig = FaultRig(tmp_path_factory.mktemp("faults_camera"))
    try:
        daemon = rig.daemon(worker_placement="thread")
        run = await started(daemon)
        yield Harvester(rig, daemon, run, rig.listen())
        if not run.done():
            await shut_down(daemon, run)
    finally:
        rig.close()


def assert_stream_undisturbed(rig: FaultRig, rows: np.ndarray, since: float) -> None:
    """Targets all through the window, no gap anywhere near what the fault detection would call silence."""
    servo = rig.config.servo
    window = time.monotonic() - since
    assert len(rows) >= 0.5 * servo.rate_hz * window, f"{len(rows)} targets in {window:.1f} s"
    gaps = np.diff(rows[:, 0])
    assert gaps.max() < servo.max_missed_replies * servo.reply_timeout_s, f"a {gaps.max():.3f} s gap"


@in_the_daemons_loop
@pytest.mark.parametrize("case", CASES, ids=[case.name for case in CASES])
async def test_a_bad_look_gives_no_plan_is_said_and_leaves_the_stream_alone(harvester, case):
    rig, daemon = harvester.rig, harvester.daemon
    assert daemon.states.state is State.IDLE
    faults, lines, before = daemon.faults, len(rig.lines), rig.accepted_count()
    injected = time.monotonic()
    case.inject()
    assert (await daemon.command("start", {})).accepted

    await wait_for(lambda: any(line.startswith("look failed (") for line in rig.lines[lines:]), "the failed look")
    said = next(line for line in rig.lines[lines:] if line.startswith("look failed ("))
    harvester.said.append(said)
    assert case.said in said and said.endswith("): no plan from it; looking again"), said
    planned = await wait_for(lambda: daemon.states.state is State.PLANNING, "a plan from the next look")
    await wait_for(lambda: daemon.states.state is State.APPROACHING, "on to a truss")

    rows = rig.accepted(before)
    still = rows[rows[:, 0] < planned, 1:]
    assert len(still) and np.ptp(still, axis=0).max() < 1e-9, "the arm moved before a good look"
    assert_stream_undisturbed(rig, rows, injected)
    assert daemon.faults == faults and not harvester.listener.faults()
    assert (await daemon.command("stop", {})).accepted
    assert daemon.states.state is State.IDLE


@in_the_daemons_loop
async def test_looks_failing_again_and_again_are_a_fault_held_without_motion(harvester):
    rig, daemon = harvester.rig, harvester.daemon
    assert daemon.states.state is State.IDLE
    camera().inject_timeout(LOOK_ATTEMPTS)
    before = rig.accepted_count()
    assert (await daemon.command("start", {})).accepted
    await wait_for(lambda: daemon.states.state is State.FAULT, "the camera as a fault")
    reason = daemon.states.snapshot.fault or ""
    assert reason.startswith(f"{LOOK_ATTEMPTS} looks in a row failed, the last: camera: "), reason
    await wait_for(lambda: any(r == reason for _, r in harvester.listener.faults()), "the fault on zenoh", timeout=5)
    rows = rig.accepted(before)
    assert np.ptp(rows[:, 1:], axis=0).max() < 1e-9, "the arm moved"
    assert (await daemon.command("home", {})).accepted
    await wait_for(lambda: daemon.states.state is State.IDLE, "recovered and idle")


@in_the_daemons_loop
async def test_the_recording_holds_every_failed_look(harvester):
    assert harvester.said, "run with the cases above"
    await shut_down(harvester.daemon, harvester.run)
    events = harvester.rig.recorded_events()
    for said in harvester.said:
        assert said in events


# --- the parts: the simulated camera's stale frames, the frame check ---------------------------------------


def test_a_stale_frame_is_the_last_one_again_and_the_check_refuses_it():
    config = Config()
    sim = SimulatedD415(generate_greenhouse(SEED_FOR_PARTS, config.scene.trusses, config), config.camera)
    sim.connect()
    fresh = sim.read(timeout=1.0)
    assert frame_problem(fresh, config.camera.max_frame_age_s) is None
    sim.inject_stale(1)
    time.sleep(config.camera.max_frame_age_s + 0.05)
    again = sim.read(timeout=1.0)
    assert again is fresh
    assert "s old (limit" in (frame_problem(again, config.camera.max_frame_age_s) or "")
    assert sim.read(timeout=1.0).frame_number > fresh.frame_number
    sim.inject_zero_depth(1)
    assert "has no valid depth" in (frame_problem(sim.read(timeout=1.0), config.camera.max_frame_age_s) or "")
