"""The simulated AUBO controller: power and safety state machines, motion commands, one step per cycle.

Pure model, no I/O: the server calls the command methods as requests arrive and `step()` every
cycle. Every command returns the ARCS integer code (0 OK, 2 queue full, -1 not Running / not
operable, -5 invalid argument, -13 not in servo mode).

Robot mode: `PowerOff -(poweron)-> PowerOn -(poweron_s)-> Idle -(startup)-> BrakeReleasing
-(brake_release_s)-> Running`; `poweroff` from any powered mode: `PowerOffing -(poweroff_s)-> PowerOff`.
Motion is accepted only while `Running` with safety `Normal` or `ReducedMode` ("operable").

Safety mode: `Normal`; `ProtectiveStop` when a command asks for a position beyond the joint limits
(the command is refused with -5), when the integrated motion reaches a limit, or on
`trigger_protective_stop` (a simulated collision: `isCollisionOccurred` is true until unlocked).
A protective stop brakes at the hard-stop rate, exits servo mode, drops queued moves and refuses
motion until `set_unlock_protective_stop`; the arm stays powered. `RobotEmergencyStop` also brakes
hard and powers the arm off; it must be released (`release_emergency_stop`) before `poweron`.

Motion (see `motion.py`): `move_joint` queues a synchronized trapezoidal move (blend radius not
modelled; queued moves run one after another). Servo mode 1 is planned servo: each `servo_joint`
replaces the target, which the joints track within their speed and acceleration limits. Servo mode
and planned moves exclude each other (-1). A joint jump over `servo_max_jump_deg` from the last
accepted target (from the current position for the first target) is refused with -5. There is no
servo watchdog (as on the real controller): when a stream stops, the arm settles on its last target within its
acceleration limit (a stream that ends at speed overshoots by about v^2 / 2a). `stop_joint(acc)`
brakes every joint at `acc` and drops queued moves; `stop_move(quick, all_tasks)` brakes at the
hard-stop rate (quick) or the acceleration limit, and keeps queued moves unless `all_tasks`.
`steady` (isSteady): no move active or queued, not braking, joints at rest on the servo target.
Tool outputs need a powered arm (-1 otherwise).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np
from numpy.typing import NDArray

from sim_drivers.arcs.arm_model import ArmModel
from sim_drivers.arcs.motion import TrapezoidMove, brake_step, track_step
from sim_drivers.arcs.servo_log import ServoLog

FloatArray = NDArray[np.float64]
# Called on every accepted setToolDigitalOutput with (index, value, q): the simulated greenhouse decides from
# the arm's position whether a cut really happened.
ToolOutputCallback = Callable[[int, bool, FloatArray], None]

OK, QUEUE_FULL, NOT_OPERABLE, INVALID_ARGUMENT, NOT_SERVO_MODE = 0, 2, -1, -5, -13
# A servo target's velocity (from the previous target) feeds forward this many send periods after it
# arrives, so arrival jitter does not make the arm brake between targets; then the arm settles on it.
SERVO_FEED_FORWARD_PERIODS = 1.5
STOP_JOINT_LOG_SIZE = 1000  # the arrival times of the last stopJoint calls (Sim.getState), for fault tests
_STEADY_SPEED = 1e-4  # rad/s
_STEADY_ERROR = 1e-5  # rad


class RobotMode(StrEnum):
    NoController = "NoController"
    Disconnected = "Disconnected"
    ConfirmSafety = "ConfirmSafety"
    Booting = "Booting"
    PowerOff = "PowerOff"
    PowerOn = "PowerOn"
    Idle = "Idle"
    BrakeReleasing = "BrakeReleasing"
    BackDrive = "BackDrive"
    Running = "Running"
    Maintaince = "Maintaince"  # sic: the ARCS spelling
    Error = "Error"
    PowerOffing = "PowerOffing"


class SafetyMode(StrEnum):
    Undefined = "Undefined"
    Normal = "Normal"
    ReducedMode = "ReducedMode"
    Recovery = "Recovery"
    Violation = "Violation"
    ProtectiveStop = "ProtectiveStop"
    SafeguardStop = "SafeguardStop"
    SystemEmergencyStop = "SystemEmergencyStop"
    RobotEmergencyStop = "RobotEmergencyStop"
    Fault = "Fault"


_POWERED = (RobotMode.PowerOn, RobotMode.Idle, RobotMode.BrakeReleasing, RobotMode.Running)
_OPERABLE_SAFETY = (SafetyMode.Normal, SafetyMode.ReducedMode)
_EMERGENCY = (SafetyMode.RobotEmergencyStop, SafetyMode.SystemEmergencyStop)


@dataclass(frozen=True)
class SimArmParams:
    """Everything about the simulated arm except its model and cycle (durations in s, angles in rad)."""

    poweron_s: float = 0.3
    brake_release_s: float = 0.5
    poweroff_s: float = 0.2
    max_speed: tuple[float, ...] = (2.596, 2.596, 2.596, 3.110, 3.110, 3.110)
    max_acceleration: tuple[float, ...] = (8.0,) * 6
    hard_stop_acceleration: float = 20.0
    joint_limit_deg: float = 175.0
    servo_max_jump_deg: float = 15.0
    move_queue_size: int = 8
    tool_outputs: int = 4
    initial_q: tuple[float, ...] = (0.0,) * 6
    calibration_seed: int = 0
    servo_log_capacity: int = 100_000


@dataclass(frozen=True)
class RobotSnapshot:
    """The model's state at one instant (what `Sim.getState` reports)."""

    mode: RobotMode
    safety: SafetyMode
    q: tuple[float, ...]
    qd: tuple[float, ...]
    servo_mode: int
    steady: bool
    collision: bool
    tool_outputs: tuple[bool, ...]
    counters: dict[str, int] = field(default_factory=dict)


@dataclass(frozen=True)
class _MoveRequest:
    goal: FloatArray
    acceleration: float
    speed: float
    duration: float


class SimRobot:
    def __init__(
        self,
        model: str,
        cycle_s: float,
        params: SimArmParams,
        clock: Callable[[], float],
        on_tool_output: ToolOutputCallback | None = None,
    ) -> None:
        if cycle_s <= 0:
            raise ValueError(f"cycle_s must be > 0, got {cycle_s}")
        self.arm = ArmModel(model, params.calibration_seed)
        self.dt = cycle_s
        self.params = params
        self.servo_log = ServoLog(params.servo_log_capacity)
        self.stop_joint_log: deque[float] = deque(maxlen=STOP_JOINT_LOG_SIZE)  # arrival times of stopJoint
        self._clock = clock
        self._on_tool_output = on_tool_output
        self._limit = math.radians(params.joint_limit_deg)
        self._max_jump = math.radians(params.servo_max_jump_deg)
        self._vmax = np.asarray(params.max_speed, dtype=float)
        self._amax = np.asarray(params.max_acceleration, dtype=float)
        self.reset()

    def reset(self) -> None:
        """Back to a powered-off arm at `initial_q`, all outputs low, no log."""
        self.mode = RobotMode.PowerOff
        self.safety = SafetyMode.Normal
        self.q = np.asarray(self.params.initial_q, dtype=float).copy()
        self.qd = np.zeros(6)
        self.collision = False
        self.tool_outputs = [False] * self.params.tool_outputs
        self.servo_mode = 0
        self.servo_log.clear()
        self.stop_joint_log.clear()
        self.counters = {"cycles": 0, "servo_accepted": 0, "servo_refused": 0, "moves": 0, "protective_stops": 0}
        self._time = 0.0  # simulated time, advanced by step()
        self._transition: tuple[RobotMode, float] | None = None
        self._queue: deque[_MoveRequest] = deque()
        self._move: TrapezoidMove | None = None
        self._move_start = 0.0
        self._brake: float | None = None  # deceleration while braking to rest
        self._servo_target: FloatArray | None = None
        self._servo_velocity = np.zeros(6)
        self._servo_period = self.dt
        self._servo_stale_at = 0.0

    # ---- the cycle ----

    def step(self) -> None:
        """Advance the model by one cycle."""
        self._time += self.dt
        self.counters["cycles"] += 1
        self._advance_transition()
        if self._brake is not None:
            self.q, self.qd = brake_step(self.q, self.qd, self._brake, self.dt)
            if not np.any(self.qd):
                self._brake = None
        elif self._move is not None or self._queue:
            self._step_move()
        elif self._servo_target is not None:
            feed_forward = self._servo_velocity if self._time <= self._servo_stale_at else np.zeros(6)
            self.q, self.qd = track_step(
                self.q, self.qd, self._servo_target, feed_forward, self._servo_period, self._vmax, self._amax, self.dt
            )
        else:
            self.qd = np.zeros(6)
        if np.any(np.abs(self.q) > self._limit):
            self.q = np.clip(self.q, -self._limit, self._limit)
            self.qd = np.zeros(6)
            self._protective_stop()

    def _advance_transition(self) -> None:
        if self._transition is None or self._time < self._transition[1]:
            return
        mode = self._transition[0]
        self._transition = None
        self.mode = mode
        if mode is RobotMode.PowerOff:
            self._brake = None
            self.qd = np.zeros(6)  # the brakes hold the arm where it is

    def _step_move(self) -> None:
        if self._move is None:
            request = self._queue.popleft()
            vmax = np.minimum(self._vmax, request.speed)
            amax = np.minimum(self._amax, request.acceleration)
            self._move = TrapezoidMove.plan(self.q, request.goal, vmax, amax, request.duration)
            self._move_start = self._time - self.dt
        elapsed = self._time - self._move_start
        self.q, self.qd = self._move.sample(elapsed)
        if elapsed >= self._move.duration:
            self._move = None
            self.qd = np.zeros(6)

    def _begin(self, now: RobotMode, then: RobotMode, duration: float) -> None:
        self.mode = now
        self._transition = (then, self._time + duration)

    # ---- state ----

    @property
    def operable(self) -> bool:
        return self.mode is RobotMode.Running and self._transition is None and self.safety in _OPERABLE_SAFETY

    @property
    def steady(self) -> bool:
        if self._brake is not None or self._move is not None or self._queue:
            return False
        if np.any(np.abs(self.qd) > _STEADY_SPEED):
            return False
        return self._servo_target is None or bool(np.all(np.abs(self._servo_target - self.q) < _STEADY_ERROR))

    def snapshot(self, extra_counters: dict[str, int] | None = None) -> RobotSnapshot:
        return RobotSnapshot(
            mode=self.mode,
            safety=self.safety,
            q=tuple(float(x) for x in self.q),
            qd=tuple(float(x) for x in self.qd),
            servo_mode=self.servo_mode,
            steady=self.steady,
            collision=self.collision,
            tool_outputs=tuple(self.tool_outputs),
            counters={**self.counters, **(extra_counters or {})},
        )

    def tcp_pose(self) -> list[float]:
        """The flange pose `[x, y, z, rx, ry, rz]` (no tool offset is configured on the controller)."""
        return self.arm.flange_pose(self.q)

    # ---- RobotManage ----

    def poweron(self) -> int:
        if self.safety in _EMERGENCY or self.mode is RobotMode.PowerOffing:
            return NOT_OPERABLE
        if self.mode is RobotMode.PowerOff:
            self._begin(RobotMode.PowerOn, RobotMode.Idle, self.params.poweron_s)
        return OK

    def startup(self) -> int:
        if self.safety in _EMERGENCY or self.mode not in (RobotMode.Idle, RobotMode.BrakeReleasing, RobotMode.Running):
            return NOT_OPERABLE
        if self.mode is RobotMode.Idle:
            self._begin(RobotMode.BrakeReleasing, RobotMode.Running, self.params.brake_release_s)
        return OK

    def poweroff(self) -> int:
        if self.mode in _POWERED:
            self._halt(self.params.hard_stop_acceleration)
            self._begin(RobotMode.PowerOffing, RobotMode.PowerOff, self.params.poweroff_s)
        return OK

    def set_unlock_protective_stop(self) -> int:
        if self.safety in _EMERGENCY:
            return NOT_OPERABLE
        if self.safety is SafetyMode.ProtectiveStop:
            self.safety = SafetyMode.Normal
            self.collision = False
        return OK

    # ---- MotionControl ----

    def move_joint(self, q: FloatArray, acceleration: float, speed: float, blend_radius: float, duration: float) -> int:
        if not self.operable or self.servo_mode:
            return NOT_OPERABLE
        if acceleration <= 0 or speed <= 0 or blend_radius < 0 or duration < 0:
            return INVALID_ARGUMENT
        if self._refuse_beyond_limits(q):
            return INVALID_ARGUMENT
        if len(self._queue) + (self._move is not None) >= self.params.move_queue_size:
            return QUEUE_FULL
        self._queue.append(_MoveRequest(q.copy(), acceleration, speed, duration))
        self.counters["moves"] += 1
        return OK

    def set_servo_mode_select(self, mode: int) -> int:
        if mode not in (0, 1):
            return INVALID_ARGUMENT
        if mode == 0:
            if self.servo_mode and self._servo_target is not None and not self.steady:
                self._halt(float(np.min(self._amax)))
            self._exit_servo()
            return OK
        if not self.operable or self._move is not None or self._queue:
            return NOT_OPERABLE
        self.servo_mode = 1
        return OK

    def servo_joint(
        self, q: FloatArray, acceleration: float, speed: float, period: float, lookahead_time: float, gain: float
    ) -> int:
        """Planned servo: only `q` and `period` act; `acceleration` and `speed` are accepted and ignored."""
        code = self._check_servo(q, period, lookahead_time, gain)
        if code != OK:
            self.counters["servo_refused"] += 1
            return code
        previous = self._servo_target
        if previous is not None and self._time <= self._servo_stale_at + period:  # a stream, not a restart
            self._servo_velocity = (q - previous) / period
        else:
            self._servo_velocity = np.zeros(6)
        self._servo_target = q.copy()
        self._servo_period = period
        self._servo_stale_at = self._time + SERVO_FEED_FORWARD_PERIODS * period
        self.servo_log.append(self._clock(), q)
        self.counters["servo_accepted"] += 1
        return OK

    def _check_servo(self, q: FloatArray, period: float, lookahead_time: float, gain: float) -> int:
        if not self.operable:
            return NOT_OPERABLE
        if not self.servo_mode:
            return NOT_SERVO_MODE
        if period <= 0 or not 0.03 <= lookahead_time <= 0.2 or not 100 <= gain <= 200:
            return INVALID_ARGUMENT
        if self._refuse_beyond_limits(q):
            return INVALID_ARGUMENT
        reference = self.q if self._servo_target is None else self._servo_target
        if np.any(np.abs(q - reference) > self._max_jump):
            return INVALID_ARGUMENT
        return OK

    def stop_joint(self, acceleration: float) -> int:
        if acceleration <= 0:
            return INVALID_ARGUMENT
        self.stop_joint_log.append(self._clock())
        self._stop(min(acceleration, self.params.hard_stop_acceleration), all_tasks=True)
        return OK

    def stop_move(self, quick: bool, all_tasks: bool) -> int:
        rate = self.params.hard_stop_acceleration if quick else float(np.min(self._amax))
        self._stop(rate, all_tasks)
        return OK

    # ---- IoControl ----

    def set_tool_digital_output(self, index: int, value: bool) -> int:
        if not 0 <= index < len(self.tool_outputs):
            return INVALID_ARGUMENT
        if self.mode not in _POWERED:
            return NOT_OPERABLE
        self.tool_outputs[index] = value
        if self._on_tool_output is not None:
            self._on_tool_output(index, value, self.q.copy())
        return OK

    def get_tool_digital_output(self, index: int) -> bool | int:
        if not 0 <= index < len(self.tool_outputs):
            return INVALID_ARGUMENT
        return self.tool_outputs[index]

    # ---- fault injection ----

    def trigger_protective_stop(self) -> int:
        if self.mode not in _POWERED or self.safety in _EMERGENCY:
            return NOT_OPERABLE
        self._protective_stop()
        self.collision = True
        return OK

    def trigger_emergency_stop(self) -> int:
        self.safety = SafetyMode.RobotEmergencyStop
        self.poweroff()
        self._exit_servo()
        return OK

    def release_emergency_stop(self) -> int:
        if self.safety in _EMERGENCY:
            self.safety = SafetyMode.Normal
        return OK

    def set_joint_positions(self, q: FloatArray) -> int:
        """Teleport the arm (test set-up), only while it is at rest."""
        if not self.steady:
            return NOT_OPERABLE
        if np.any(np.abs(q) > self._limit):
            return INVALID_ARGUMENT
        self.q = q.copy()
        self.qd = np.zeros(6)
        self._servo_target = None
        return OK

    # ---- helpers ----

    def _refuse_beyond_limits(self, q: FloatArray) -> bool:
        """True (and a protective stop) when a commanded position is beyond the joint limits."""
        if np.all(np.abs(q) <= self._limit):
            return False
        self._protective_stop()
        return True

    def _protective_stop(self) -> None:
        if self.safety is not SafetyMode.ProtectiveStop:
            self.counters["protective_stops"] += 1
        self.safety = SafetyMode.ProtectiveStop
        self._halt(self.params.hard_stop_acceleration)
        self._exit_servo()

    def _stop(self, deceleration: float, all_tasks: bool) -> None:
        self._move = None
        self._servo_target = None
        if all_tasks:
            self._queue.clear()
        if np.any(self.qd):
            self._brake = deceleration

    def _halt(self, deceleration: float) -> None:
        self._stop(deceleration, all_tasks=True)

    def _exit_servo(self) -> None:
        self.servo_mode = 0
        self._servo_target = None
