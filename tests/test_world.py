"""The simulated world on its own: which tool-output sequences at which arm poses cut, hold, harvest or drop.

Poses come from the arm's inverse kinematics (the same nominal geometry the simulated arm moves on), so a
"pick pose" puts the TCP exactly on a truss's true pick point with the approach axis horizontal. One test
drives the world through the simulated controller's real hook, over a socket.
"""

from __future__ import annotations

import dataclasses
import math
import os
import subprocess
import sys
import time

import numpy as np
import pytest

from harvestd.commands.run import simulator_process
from harvestd.config import Config
from harvestd.control.kinematics import ArmKinematics
from harvestd.control.transforms import approach_axis, approach_pose, homogeneous
from harvestd.drivers.aubo_sync import AuboSyncClient
from sim_drivers.arcs import SimArcsThread, SimArmParams
from sim_drivers.greenhouse import generate_greenhouse
from sim_drivers.world import CUT_TOLERANCE_M, SimWorld, WorldEventKind
from sim_drivers.world_rpc import read_world

CONFIG = Config()
GRIPPER, CUTTER = CONFIG.tool.gripper_output, CONFIG.tool.cutter_output
KINEMATICS = ArmKinematics.from_config(CONFIG)
HOME = np.radians(CONFIG.arm.home_deg)
GREENHOUSE = generate_greenhouse(1, CONFIG.scene.trusses, CONFIG)


def ripe_truss() -> tuple[int, np.ndarray, float]:
    """A ripe truss within reach: its index, pick point and an approach yaw with an IK solution there."""
    for i, truss in GREENHOUSE.present():
        for theta in np.radians(np.arange(-45.0, 46.0, 5.0)):
            if truss.ripe and len(KINEMATICS.ik(approach_pose(np.array(truss.pick_point), theta), HOME)):
                return i, np.array(truss.pick_point), float(theta)
    raise AssertionError("seed 1 has no ripe truss within reach")


def ik(T: np.ndarray) -> np.ndarray:
    solutions = KINEMATICS.ik(T, HOME)
    assert len(solutions), f"no IK solution for {T[:3, 3]}"
    return solutions[0]


def pick_q(point: np.ndarray, theta: float, offset: np.ndarray | None = None) -> np.ndarray:
    return ik(approach_pose(point + (0 if offset is None else offset), theta))


def place_q(point: np.ndarray | None = None) -> np.ndarray:
    target = np.asarray(CONFIG.planner.place_point) if point is None else point
    return ik(approach_pose(target, math.radians(150.0)))


@pytest.fixture
def world() -> SimWorld:
    return SimWorld(GREENHOUSE, CONFIG)


def test_a_cut_at_the_pick_point_with_the_gripper_closed_holds_the_truss_and_the_bin_harvests_it(world):
    index, point, theta = ripe_truss()
    q = pick_q(point, theta)
    world.on_tool_output(GRIPPER, True, q)
    world.on_tool_output(CUTTER, True, q)
    assert world.held == index
    assert index in world.removed  # off its plant: the camera must not show it
    world.on_tool_output(CUTTER, False, q)
    world.on_tool_output(GRIPPER, False, place_q())
    assert world.held is None
    assert world.harvested == {index}
    assert world.removed == {index}
    assert [e.kind for e in world.events()] == [WorldEventKind.HELD, WorldEventKind.HARVESTED]
    assert index not in world.ripe_left()


def test_releasing_away_from_the_bin_drops_the_truss(world):
    index, point, theta = ripe_truss()
    q = pick_q(point, theta)
    world.on_tool_output(GRIPPER, True, q)
    world.on_tool_output(CUTTER, True, q)
    away = np.asarray(CONFIG.planner.place_point) + np.array([0.0, 0.0, 0.1])
    world.on_tool_output(GRIPPER, False, place_q(away))
    assert world.dropped == {index} and not world.harvested
    assert world.events()[-1].kind is WorldEventKind.DROPPED


def test_a_cut_just_outside_the_tolerance_cuts_nothing(world):
    _, point, theta = ripe_truss()
    sideways = approach_axis(theta + math.pi / 2) * (CUT_TOLERANCE_M + 0.002)
    q = pick_q(point, theta, sideways)
    world.on_tool_output(GRIPPER, True, q)
    world.on_tool_output(CUTTER, True, q)
    assert world.held is None and world.removed == frozenset()
    event = world.events()[-1]
    assert event.kind is WorldEventKind.MISSED and "mm away" in event.detail


def test_a_cut_just_inside_the_tolerance_holds(world):
    index, point, theta = ripe_truss()
    q = pick_q(point, theta, np.array([0.0, 0.0, CUT_TOLERANCE_M - 0.001]))
    world.on_tool_output(GRIPPER, True, q)
    world.on_tool_output(CUTTER, True, q)
    assert world.held == index


def test_a_tilted_approach_axis_cuts_nothing(world):
    _, point, theta = ripe_truss()
    tilt = math.radians(10.0)
    pose = approach_pose(point, theta)
    # Turn the tool about its own x axis: the TCP stays on the pick point, tool z leaves the horizontal.
    c, s = math.cos(tilt), math.sin(tilt)
    tilted = pose @ homogeneous([[1, 0, 0], [0, c, -s], [0, s, c]], [0, 0, 0])
    q = ik(tilted)
    world.on_tool_output(GRIPPER, True, q)
    world.on_tool_output(CUTTER, True, q)
    assert world.held is None
    assert "from horizontal" in world.events()[-1].detail


def test_cutting_with_the_gripper_open_drops_the_truss(world):
    index, point, theta = ripe_truss()
    q = pick_q(point, theta)
    world.on_tool_output(CUTTER, True, q)
    assert world.held is None and world.dropped == {index}
    assert world.removed == {index}


def test_repeated_outputs_are_not_new_edges(world):
    index, point, theta = ripe_truss()
    q = pick_q(point, theta)
    world.on_tool_output(GRIPPER, True, q)
    world.on_tool_output(CUTTER, True, q)
    world.on_tool_output(CUTTER, True, q)  # already closed: no second cut
    world.on_tool_output(GRIPPER, True, place_q())
    assert world.held == index
    assert len(world.events()) == 1


def test_a_new_greenhouse_brings_every_truss_back(world):
    _, point, theta = ripe_truss()
    q = pick_q(point, theta)
    world.on_tool_output(CUTTER, True, q)
    assert world.removed
    other = generate_greenhouse(2, CONFIG.scene.trusses, CONFIG)
    world.replace_greenhouse(other)
    assert world.removed == frozenset()
    assert world.greenhouse.seed == 2
    assert world.ripe_left() == [i for i, t in other.present() if t.ripe]


def test_the_simulated_controller_drives_the_world_through_its_tool_output_hook(world):
    """A moveJoint to the pick pose, tool outputs over the wire, a move to the bin: harvested."""
    index, point, theta = ripe_truss()
    quick = SimArmParams(poweron_s=0.01, brake_release_s=0.01, initial_q=tuple(HOME))
    sim = SimArcsThread(arm=quick, on_tool_output=world.on_tool_output)
    host, port = sim.start()
    try:
        with AuboSyncClient(host, port, timeout=5.0) as client:
            client.call("rob1.RobotManage.poweron")
            _wait(lambda: client.call("rob1.RobotState.getRobotModeType") == "Idle")
            client.call("rob1.RobotManage.startup")
            _wait(lambda: client.call("rob1.RobotState.getRobotModeType") == "Running")
            for q, outputs in ((pick_q(point, theta), [(GRIPPER, True), (CUTTER, True)]), (place_q(), [])):
                assert client.call("rob1.MotionControl.moveJoint", [q.tolist(), 8.0, 3.0, 0.0, 0.0]) == 0
                _wait(lambda: client.call("rob1.RobotState.isSteady"))
                for output, value in outputs:
                    assert client.call("rob1.IoControl.setToolDigitalOutput", [output, value]) == 0
            assert world.held == index
            assert client.call("rob1.IoControl.setToolDigitalOutput", [GRIPPER, False]) == 0
    finally:
        sim.stop()
    assert world.harvested == {index}


def _wait(condition, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError("condition not reached")
        time.sleep(0.01)


def test_sim_arm_with_a_world_reports_what_the_cuts_did_and_builds_the_next_greenhouse():
    """`harvestd sim-arm --world 1` in its own process, as `run --sim` starts it: a cut and a release over the
    wire, read back with `Sim.getWorld`; `Sim.setWorld` answers at once and the new greenhouse follows."""
    index, point, theta = ripe_truss()
    command = [sys.executable, "-m", "harvestd", "sim-arm", "--port", "0", "--world", "1", "--parent", str(os.getpid())]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, text=True)
    try:
        assert process.stdout is not None
        line = process.stdout.readline()
        assert f"({CONFIG.arm.model}, greenhouse 1) listening on 127.0.0.1:" in line
        port = int(line.rsplit(":", 1)[1])
        with AuboSyncClient("127.0.0.1", port, timeout=5.0) as client:
            client.call("rob1.RobotManage.poweron")
            _wait(lambda: client.call("rob1.RobotState.getRobotModeType") == "Idle")
            client.call("rob1.RobotManage.startup")
            _wait(lambda: client.call("rob1.RobotState.getRobotModeType") == "Running")
            assert read_world(client.call).removed == frozenset()
            for q, outputs in ((pick_q(point, theta), [(GRIPPER, True), (CUTTER, True)]), (place_q(), [])):
                assert client.call("rob1.MotionControl.moveJoint", [q.tolist(), 8.0, 3.0, 0.0, 0.0]) == 0
                _wait(lambda: client.call("rob1.RobotState.isSteady"))
                for output, value in outputs:
                    assert client.call("rob1.IoControl.setToolDigitalOutput", [output, value]) == 0
            held = read_world(client.call)
            assert held.held == index and held.removed == {index} and held.seed == 1
            assert client.call("rob1.IoControl.setToolDigitalOutput", [GRIPPER, False]) == 0
            world = read_world(client.call)
            assert world.harvested == {index} and [e.kind for e in world.events] == [
                WorldEventKind.HELD,
                WorldEventKind.HARVESTED,
            ]

            assert client.call("Sim.setWorld", [2]) == 0
            _wait(lambda: read_world(client.call).seed == 2)
            assert read_world(client.call).removed == frozenset()
    finally:
        process.terminate()
        assert process.wait(10.0) == 0


def _children(pid: int) -> list[int]:
    return [int(child) for task in os.listdir(f"/proc/{pid}/task") for child in _read(pid, task).split()]


def _read(pid: int, task: str) -> str:
    with open(f"/proc/{pid}/task/{task}/children") as children:
        return children.read()


def test_the_greenhouse_builder_of_a_real_time_simulator_is_there_from_the_start_at_the_ordinary_scheduler():
    """`run --sim` puts its simulator at SCHED_FIFO; a greenhouse builder spawned from it at the first
    `Sim.setWorld` inherited that, and its start held the controller's replies. It must be running before
    any greenhouse change, and compute at SCHED_OTHER."""
    config = dataclasses.replace(CONFIG.with_sim(), sim=dataclasses.replace(CONFIG.sim, port=0))
    with simulator_process(config, None) as (host, port), AuboSyncClient(host, port, timeout=5.0) as client:
        simulator = next(pid for pid in _children(os.getpid()) if "sim-arm" in _cmdline(pid))
        if os.sched_getscheduler(simulator) != os.SCHED_FIFO:
            pytest.skip("SCHED_FIFO not permitted here: the simulator runs at the ordinary scheduler anyway")
        builders = [pid for pid in _children(simulator) if "spawn_main" in _cmdline(pid)]
        assert builders, "no greenhouse builder process before the first Sim.setWorld"
        assert client.call("Sim.setWorld", [2]) == 0
        _wait(lambda: read_world(client.call).seed == 2, timeout=30.0)
        assert [pid for pid in _children(simulator) if "spawn_main" in _cmdline(pid)] == builders
        assert [os.sched_getscheduler(pid) for pid in builders] == [os.SCHED_OTHER] * len(builders)


def _cmdline(pid: int) -> str:
    with open(f"/proc/{pid}/cmdline") as cmdline:
        return cmdline.read().replace("\0", " ")
