"""The method table: ARCS method names and their positional parameters, bound to the controller model.

`rob1.*` are the controller methods of `docs/interfaces.md`. `Sim.*` are the simulator's own fault
injection and inspection calls; their effects on replies and connections start after their own
reply has been queued (so `Sim.setReplyCorruption` never corrupts its own answer, `Sim.stall` answers
at once and then freezes, `Sim.closeConnections` answers and then closes). Their own reply still
passes through the faults already in force.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, Protocol

from sim_drivers.arcs.faults import CORRUPTIONS, ReplyFaults
from sim_drivers.arcs.protocol import Kind, Method, method
from sim_drivers.arcs.robot import INVALID_ARGUMENT, OK, SimRobot

ROBOT_NAME = "rob1"
SERVO_LOG_PAGE = 1000  # entries per Sim.getServoLog reply (~100 kB): page with "next"
MAX_STALL_S = 600.0
JOINTS, NUMBER, INT, BOOL, STRING = Kind.JOINTS, Kind.NUMBER, Kind.INT, Kind.BOOL, Kind.STRING


class ServerHooks(Protocol):
    """What the `Sim.*` methods need from the server around them."""

    faults: ReplyFaults

    def after_reply(self, action: Callable[[], None]) -> None: ...

    def close_connections(self) -> None: ...

    def stall(self, seconds: float) -> None: ...

    def counters(self) -> dict[str, int]: ...


def build_methods(robot: SimRobot, server: ServerHooks) -> dict[str, Method]:
    sim = _SimMethods(robot, server)
    manage, state, motion = f"{ROBOT_NAME}.RobotManage", f"{ROBOT_NAME}.RobotState", f"{ROBOT_NAME}.MotionControl"
    config, io = f"{ROBOT_NAME}.RobotConfig", f"{ROBOT_NAME}.IoControl"
    return {
        "getRobotNames": method(lambda: [ROBOT_NAME]),
        f"{manage}.poweron": method(robot.poweron),
        f"{manage}.startup": method(robot.startup),
        f"{manage}.poweroff": method(robot.poweroff),
        f"{manage}.setUnlockProtectiveStop": method(robot.set_unlock_protective_stop),
        f"{state}.getRobotModeType": method(lambda: str(robot.mode)),
        f"{state}.getSafetyModeType": method(lambda: str(robot.safety)),
        f"{state}.getJointPositions": method(lambda: robot.q.tolist()),
        f"{state}.getJointSpeeds": method(lambda: robot.qd.tolist()),
        f"{state}.getTcpPose": method(robot.tcp_pose),
        f"{state}.isSteady": method(lambda: robot.steady),
        f"{state}.isCollisionOccurred": method(lambda: robot.collision),
        f"{motion}.moveJoint": method(
            robot.move_joint, q=JOINTS, a=NUMBER, v=NUMBER, blend_radius=NUMBER, duration=NUMBER
        ),
        f"{motion}.setServoModeSelect": method(robot.set_servo_mode_select, mode=INT),
        f"{motion}.getServoModeSelect": method(lambda: robot.servo_mode),
        f"{motion}.servoJoint": method(
            robot.servo_joint, q=JOINTS, a=NUMBER, v=NUMBER, t=NUMBER, lookahead_time=NUMBER, gain=NUMBER
        ),
        f"{motion}.stopJoint": method(robot.stop_joint, acc=NUMBER),
        f"{motion}.stopMove": method(robot.stop_move, quick=BOOL, all_tasks=BOOL),
        f"{config}.getJointMaxSpeeds": method(lambda: list(robot.params.max_speed)),
        f"{config}.getJointMaxAccelerations": method(lambda: list(robot.params.max_acceleration)),
        f"{config}.getKinematicsParam": method(robot.arm.kinematics_param, real=BOOL),
        f"{io}.setToolDigitalOutput": method(robot.set_tool_digital_output, index=INT, value=BOOL),
        f"{io}.getToolDigitalOutput": method(robot.get_tool_digital_output, index=INT),
        "Sim.closeConnections": method(sim.close_connections),
        "Sim.setReplyDelay": method(sim.set_reply_delay, seconds=NUMBER),
        "Sim.stall": method(sim.stall, seconds=NUMBER),
        "Sim.setDropFraction": method(sim.set_drop_fraction, fraction=NUMBER, seed=INT),
        "Sim.setReplyCorruption": method(sim.set_reply_corruption, kind=STRING, count=INT),
        "Sim.triggerProtectiveStop": method(robot.trigger_protective_stop),
        "Sim.triggerEmergencyStop": method(robot.trigger_emergency_stop),
        "Sim.releaseEmergencyStop": method(robot.release_emergency_stop),
        "Sim.getServoLog": method(sim.get_servo_log, start_index=INT),
        "Sim.getState": method(sim.get_state),
        "Sim.setJointPositions": method(robot.set_joint_positions, q=JOINTS),
        "Sim.reset": method(sim.reset),
    }


class _SimMethods:
    def __init__(self, robot: SimRobot, server: ServerHooks) -> None:
        self._robot = robot
        self._server = server

    def close_connections(self) -> int:
        self._server.after_reply(self._server.close_connections)
        return OK

    def set_reply_delay(self, seconds: float) -> int:
        if seconds < 0:
            return INVALID_ARGUMENT
        self._server.after_reply(lambda: self._server.faults.set_delay(seconds))
        return OK

    def stall(self, seconds: float) -> int:
        if not 0 <= seconds <= MAX_STALL_S:
            return INVALID_ARGUMENT
        self._server.after_reply(lambda: self._server.stall(seconds))
        return OK

    def set_drop_fraction(self, fraction: float, seed: int) -> int:
        if not 0.0 <= fraction <= 1.0:
            return INVALID_ARGUMENT
        self._server.after_reply(lambda: self._server.faults.set_drop(fraction, seed))
        return OK

    def set_reply_corruption(self, kind: str, count: int) -> int:
        if kind not in CORRUPTIONS or count < 0:
            return INVALID_ARGUMENT
        self._server.after_reply(lambda: self._server.faults.set_corruption(kind, count))
        return OK

    def get_servo_log(self, start_index: int) -> dict[str, Any] | int:
        if start_index < 0:
            return INVALID_ARGUMENT
        next_index, rows = self._robot.servo_log.read(start_index, SERVO_LOG_PAGE)
        return {"next": next_index, "entries": rows.tolist()}

    def get_state(self) -> dict[str, Any]:
        state = dataclasses.asdict(self._robot.snapshot(self._server.counters()))  # enums are str, tuples lists
        state["servo_log_next"] = self._robot.servo_log.count
        state["stop_joint_times"] = list(self._robot.stop_joint_log)
        return state

    def reset(self) -> int:
        self._robot.reset()
        self._server.after_reply(self._server.faults.clear)
        self._server.after_reply(lambda: self._server.stall(0.0))
        return OK
