"""The harvesting daemon: asyncio owns the drivers, the planner's worker and telemetry, and wires the parts.

Start-up: the settings the arm does not need are put to use first, before the arm moves (the detector's
weights found, the zenoh session opened, the recording created: a bad one is one line and exit 2), then
connect to the controller (bounded retries; unreachable is a `ControllerError`, one line and exit 2),
power up, read the calibrated kinematics when `arm.use_controller_kinematics`, start the perception
worker loading, home with moveJoint, arm the servo loop, and tell systemd READY once homed and the
worker is loaded. Shutdown (SIGTERM, SIGINT, or the end of a `--sim` harvest): the activity is
cancelled (a motion brakes), the servo loop brakes and leaves servo mode, the recording is closed
with its summary, zenoh is closed; exit 0. A recording the disk cannot take is a warning, and the
summary line says what the file holds.

The state machine (`harvestd.states`) says what the robot does; every change is published on `state`
(repeated at 1 Hz by telemetry) and logged in the recording. One activity task runs at a time: a
harvest (`harvestd.harvest_cycle`), a homing, or a recovery from a fault. A fault (the servo loop
stopped the arm, a tool output was refused, the camera or the worker failed) is held: state `fault`
with its reason, no motion, until `resume` or `home` brings the controller back (reconnected,
protective stop unlocked, powered), homes with moveJoint and re-arms the servo loop.

The truss in the gripper is part of the state (`held`), from the cut to the release, or from a start-up
that reads the gripper closed. A `stop` with a truss in hand lets the pick finish (the way out, the place,
the look that confirms it) and then ends in idle; a recovery with a truss held re-arms the servo loop
where the arm stopped and finishes its way out to the bin before it homes or harvests; `start` and `home`
with a truss found at start-up first carry it to the bin. A shutdown brakes at once and reports the truss
held.

Where things run: the servo loop in a process of its own (`harvestd.servo.process`), perception and
planning in the worker process (`harvestd.worker`), the rest on this event loop and its helper threads;
`docs/servo.md` says why, with the figures.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import os
import signal
import time
from collections.abc import Awaitable, Callable, Coroutine, Mapping
from pathlib import Path
from typing import Any, Literal, Protocol

import numpy as np
from numpy.typing import NDArray

from harvestd import foxglove
from harvestd.config import Config
from harvestd.control.dh_params import DHParams
from harvestd.control.kinematics import ArmKinematics
from harvestd.control.limiter import JointLimits
from harvestd.control.transforms import invert
from harvestd.drivers.aubo_rpc import AuboRpcClient
from harvestd.drivers.aubo_sync import AuboSyncClient
from harvestd.drivers.aubo_types import (
    AuboCallError,
    AuboConnectionError,
    AuboError,
    AuboStateError,
    RobotMode,
    RpcError,
    SafetyMode,
)
from harvestd.errors import ConfigError, ControllerError
from harvestd.harvest_cycle import (
    CycleFault,
    HarvestCycle,
    HarvestStopped,
    ToolRefused,
    homing_limits,
    joint_move,
)
from harvestd.outcomes import Summary, TrussResult
from harvestd.recording import Recorder
from harvestd.sd_notify import Notifier, WatchdogFeeder
from harvestd.servo.loop import ServoLoop
from harvestd.servo.messages import (
    ArmStopped,
    MotionFinished,
    PhaseEntered,
    ServoEvent,
    ServoFault,
    ServoSample,
    ServoStateError,
)
from harvestd.servo.process import ServoProcess
from harvestd.servo.realtime import configure_interpreter, set_process_threads
from harvestd.servo.samples import SampleRing
from harvestd.servo.settings import ServoSettings
from harvestd.servo.statistics import LoopStats
from harvestd.servo.trajectory import StreamTrajectory
from harvestd.states import HARVESTING, CommandContext, Snapshot, State, StateMachine, Verb, decide
from harvestd.telemetry import CommandReply, DaemonState, PickReport, Telemetry, from_asyncio
from harvestd.vision.deproject import base_from_camera
from harvestd.worker import Perception, PlannedPick, PlanningWorker, Refusal, SimScene, WorkerError, WorkerPlacement

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
POWER_UP_TIMEOUT_S = 30.0
UNLOCK_TIMEOUT_S = 5.0
TF_INTERVAL_S = 0.1  # frame transforms (and the held truss) in the recording
SERVO_CALL_TIMEOUT_S = 10.0  # arming, holding, disarming: answered within a tick or a brake
SETTLE_TOLERANCE_RAD = 5e-4  # measured joints this close to the last target: the arm is there (~0.3 mm at the TCP)
REST_STEP_RAD = 1e-6  # successive targets this close: the stream is at rest


ServoPlacement = Literal["process", "thread"]  # thread: only to measure what the process buys


class SceneSource(Protocol):
    """The simulated world behind `--sim`: what the simulated camera shows, and the next row when one is done."""

    def scene(self) -> SimScene: ...
    def next_scene(self) -> bool: ...


class Daemon:
    def __init__(
        self,
        config: Config,
        *,
        scene_source: SceneSource | None = None,
        exit_when_done: bool = False,
        say: Callable[[str], None] | None = None,
        worker_placement: WorkerPlacement = "process",
        servo_placement: ServoPlacement = "process",
    ) -> None:
        self.config = config
        self._worker_placement = worker_placement
        self._servo_placement = servo_placement
        self._scene_source = scene_source
        self._exit_when_done = exit_when_done
        self._say = say or _print
        self.states = StateMachine(self._on_state_change)
        self._q_home = np.radians(config.arm.home_deg)
        self._limits = JointLimits.from_arm_config(config.arm)
        self._home_limits = homing_limits(config)
        self._period = 1.0 / config.servo.rate_hz
        self._arm: AuboRpcClient | None = None
        self._servo: ServoProcess | ServoLoop | None = None
        self._samples: SampleRing | None = None
        self._latest: ServoSample | None = None
        self._telemetry: Telemetry | None = None
        self._recorder: Recorder | None = None
        self._worker: PlanningWorker | None = None
        self._kinematics: ArmKinematics | None = None
        self.cycle: HarvestCycle | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._activity: asyncio.Task[None] | None = None
        self._pause_requested = False
        self._stop_requested = False  # a stop waits for the truss in hand to be placed
        self._resumed = asyncio.Event()
        self._resume_to = State.PERCEIVING
        self._phase_sink: Callable[[str], None] | None = None
        self._shutdown = asyncio.Event()
        self._finished = asyncio.Event()
        self._started = asyncio.Event()
        self._ended_in_fault = False
        self.faults = 0
        self.fault_reasons: list[str] = []  # of every fault held, in order (the summary lists them)

    # --- lifecycle -----------------------------------------------------------------------------------------

    async def run(self) -> int:
        """Start up, run until SIGTERM/SIGINT (or, with `exit_when_done`, the end of the harvest), shut down.

        Returns the exit status: 0, or 1 when an `exit_when_done` run ended in a fault.
        """
        self._loop = asyncio.get_running_loop()
        for signum in (signal.SIGTERM, signal.SIGINT):
            self._loop.add_signal_handler(signum, self.request_shutdown)
        try:
            async with contextlib.AsyncExitStack() as stack:
                await self._start_up(stack)
                self._started.set()
                if (self._exit_when_done or self.config.harvest.autostart) and self.states.state is not State.FAULT:
                    self._start_harvest()  # a fault met during start-up is held (and ends a --sim run)
                await self._until_shutdown()
        finally:
            for signum in (signal.SIGTERM, signal.SIGINT):
                self._loop.remove_signal_handler(signum)
        assert self.cycle is not None
        recording = None if self._recorder is None else self._recorder.incomplete
        notes = () if recording is None else (recording,)
        self._say(Summary.of(self.cycle.book.results, self.faults, self.fault_reasons, notes).line())
        return 1 if self._ended_in_fault else 0

    def request_shutdown(self) -> None:
        self._shutdown.set()

    def servo_statistics(self) -> LoopStats | None:
        """The servo loop's own timing over the last second (what `loop` publishes), None before it runs."""
        return None if self._servo is None else self._servo.statistics()

    async def wait_started(self) -> None:
        await self._started.wait()

    async def _until_shutdown(self) -> None:
        waits = [asyncio.ensure_future(self._shutdown.wait())]
        if self._exit_when_done:
            waits.append(asyncio.ensure_future(self._finished.wait()))
        try:
            await asyncio.wait(waits, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for wait in waits:
                wait.cancel()

    async def _start_up(self, stack: contextlib.AsyncExitStack) -> None:
        config = self.config
        self._open_outputs(stack)
        configure_interpreter(config.servo.switch_interval_s)  # before the worker is spawned: it inherits BLAS=1
        arm = AuboRpcClient.from_config(config.arm)
        try:
            await arm.connect_with_retries(config.arm.connect_retries)
        except AuboConnectionError as exc:
            raise ControllerError(str(exc)) from None
        stack.push_async_callback(arm.close)
        self._arm = arm
        try:
            names = await arm.robot_names()
            if config.arm.robot_name not in names:
                raise ControllerError(
                    f"{arm.address}: no robot {config.arm.robot_name!r} (arm.robot_name); "
                    f"the controller has {list(names)}"
                )
            self._say(f"connected, robot {config.arm.robot_name}, safety {await arm.safety_mode()}")
            started = time.monotonic()
            modes = await arm.power_up(POWER_UP_TIMEOUT_S)
            self._say(f"powered up: {' -> '.join(modes)} in {time.monotonic() - started:.1f} s")
            gripper_closed = await self._read_tools(arm)
            dh = await self._controller_kinematics(arm)
        except AuboError as exc:
            raise ControllerError(f"arm start-up failed: {exc}") from None
        self._kinematics = ArmKinematics.from_config(config, dh)
        self._worker = worker = PlanningWorker(config, dh, self._worker_placement)
        worker.start()
        stack.callback(worker.close)
        self.cycle = HarvestCycle(config, worker, self)
        if gripper_closed:
            self.cycle.found_in_gripper()
            self._say("the gripper is closed: a truss may be in it; start or home takes it to the bin first")
        self.states.enter(State.HOMING, phase="home")
        try:
            seconds = await self._home_by_move_joint()
        except AuboError as exc:
            raise ControllerError(f"arm start-up failed: cannot home: {exc}") from None
        self.states.enter(State.IDLE)
        self._say(f"homed to {list(config.arm.home_deg)} deg in {seconds:.1f} s")
        await self._start_servo(stack)
        self._raise_daemon_threads(stack)  # from now on no thread here waits long on a preempted GIL holder
        assert self._servo is not None and self._telemetry is not None
        self._telemetry.follow_servo(self._servo.subscribe(), self._servo.statistics)
        if self._recorder is not None:
            self._servo.add_sink(self._recorder)
        source = await worker.ready()
        if self._recorder is not None:
            transforms = asyncio.create_task(self._record_transforms(), name="transforms")
            stack.push_async_callback(_cancel, transforms)
        stack.push_async_callback(self._stop_arm)  # runs first on the way out: nothing may move after it
        notifier = Notifier()
        feeder = WatchdogFeeder(notifier, lambda: self._servo is not None and self._servo.alive)
        feeder.start()
        stack.callback(feeder.stop)
        stack.callback(notifier.stopping)
        record = f", recording {config.record.path}" if config.record.path else ""
        realtime = self._servo.realtime.describe()
        notifier.ready(f"homed and idle; servo loop {realtime}")
        self._say(f"ready: servo loop {realtime}, detector {Path(source).name}{record}")

    async def _read_tools(self, arm: AuboRpcClient) -> bool:
        """Whether the gripper is closed: it may hold the truss of a run that ended mid-pick, held until placed.
        The cutter opens before the arm moves."""
        tool = self.config.tool
        await arm.set_tool_digital_output(tool.cutter_output, False)
        return await arm.tool_digital_output(tool.gripper_output)

    def _open_outputs(self, stack: contextlib.AsyncExitStack) -> None:
        """Before the arm moves, the settings it does not need, each put to use: the detector's weights are there,
        the zenoh session opens (refusing commands until start-up is done), the recording is created (last: a
        failure before it leaves the previous recording where it is)."""
        config = self.config
        weights = config.detector.weights
        if weights and not Path(weights).is_file():
            raise ConfigError(f"detector.weights: no such file: {weights}")
        self._telemetry = Telemetry(config, handler=from_asyncio(asyncio.get_running_loop(), self.command))
        self._telemetry.open()
        stack.callback(self._telemetry.close)
        self._publish(self.states.snapshot)
        if config.record.path:
            self._recorder = Recorder(config.record.path, config.record, config.tool).open()
            stack.callback(self._recorder.close)

    def _raise_daemon_threads(self, stack: contextlib.AsyncExitStack) -> None:
        """Every thread of this process to SCHED_FIFO below the servo loop (see the module docstring),
        back to SCHED_OTHER on the way out (the process may go on, as a test's does)."""
        priority = self.config.servo.realtime_priority // 2
        raised, why = set_process_threads(os.SCHED_OTHER, os.SCHED_FIFO, priority)
        if why:
            log.warning("daemon threads stay SCHED_OTHER: %s", why)
            return
        log.info("%d daemon threads at SCHED_FIFO %d", raised, priority)
        stack.callback(set_process_threads, os.SCHED_FIFO, os.SCHED_OTHER, 0, only_priority=priority)

    async def _controller_kinematics(self, arm: AuboRpcClient) -> DHParams | None:
        if not self.config.arm.use_controller_kinematics:
            return None
        params = await arm.kinematics_param(True)
        try:
            return DHParams.from_controller(dataclasses.asdict(params))
        except ValueError as exc:
            raise ControllerError(f"arm.use_controller_kinematics: {exc}") from None

    async def _start_servo(self, stack: contextlib.AsyncExitStack) -> None:
        config = self.config
        settings = ServoSettings.from_config(config)
        servo: ServoProcess | ServoLoop
        if self._servo_placement == "thread":
            client = AuboSyncClient.from_config(config.arm, timeout=config.servo.reply_timeout_s)
            servo = ServoLoop(client, self._limits, settings, on_event=self._on_servo_event)
        else:
            servo = ServoProcess(config.arm, self._limits, settings, on_event=self._on_servo_event)
        self._samples = servo.subscribe(256)
        try:
            await asyncio.to_thread(servo.start)
        except (AuboError, ServoStateError) as exc:
            raise ControllerError(f"servo connection: {exc}") from None
        stack.callback(servo.stop)
        self._servo = servo
        try:
            await self._servo_call(servo.arm())
        except (ServoFault, ServoStateError) as exc:
            raise ControllerError(f"cannot enter servo mode: {exc}") from None

    async def _stop_arm(self) -> None:
        """On the way out: end the activity (a motion brakes), report the truss in hand, brake the stream and leave
        servo mode."""
        await self._end_activity()
        if self.cycle is not None:
            self.cycle.conclude("the daemon stopped")
        if self._servo is not None:
            try:
                await self._servo_call(self._servo.disarm())
            except (ServoFault, ServoStateError, TimeoutError) as exc:
                log.warning("shutdown: leaving servo mode: %s", exc)

    # --- commands (telemetry's queryables) -------------------------------------------------------------------

    async def command(self, verb: str, args: Mapping[str, Any]) -> CommandReply:
        if not self._started.is_set():  # telemetry is up before the worker has loaded
            return CommandReply.refuse(f"{verb}: the daemon is starting up")
        decision = decide(Verb(verb), self._command_context())
        if not decision.accepted:
            return CommandReply.refuse(decision.reason or f"{verb}: refused")
        action = {
            Verb.START: self._on_start,
            Verb.STOP: self._on_stop,
            Verb.PAUSE: self._on_pause,
            Verb.RESUME: self._on_resume,
            Verb.HOME: self._on_home,
        }[Verb(verb)]
        await action()
        leads_to = decision.leads_to or self.states.state
        self._note(f"command {verb}: accepted, leads to {leads_to}")
        return CommandReply.accept(DaemonState(str(leads_to)))

    def _command_context(self) -> CommandContext:
        snapshot = self.states.snapshot
        return CommandContext(
            state=snapshot.state,
            fault=snapshot.fault,
            pause_pending=self._pause_requested and snapshot.state is not State.PAUSED,
            resume_state=self._resume_to,
            controller_connected=self._arm is not None and self._arm.is_connected,
            holding=snapshot.held,
            stop_pending=self._stop_requested,
        )

    async def _on_start(self) -> None:
        self._start_harvest()

    async def _on_stop(self) -> None:
        self._pause_requested = False
        if self.states.state in HARVESTING and self.cycle is not None and self.cycle.in_hand:
            self._stop_requested = True  # the pick in hand finishes: the way out, the release, the look
            return
        await self._end_activity()
        await self._open_tools_quietly()
        if self.states.state is State.FAULT:
            return
        if self._servo is not None and not self._servo.armed:  # stopped in the middle of a recovery
            self._fault("stopped before servo mode was on again; home or resume to recover")
            return
        self.states.enter(State.IDLE)

    async def _on_pause(self) -> None:
        self._pause_requested = True
        if self.states.state is State.APPROACHING and self._servo is not None:
            self._servo.hold()  # the motion ends held; the cycle pauses and plans again on resume

    async def _on_resume(self) -> None:
        if self.states.state is State.FAULT:
            await self._end_activity()  # a harvest that met the fault may not have noticed yet
            self._begin(self._recover(then_harvest=True))
            return
        self._pause_requested = False
        self._resumed.set()

    async def _on_home(self) -> None:
        await self._end_activity()
        if self.states.state is State.FAULT:
            self._begin(self._recover(then_harvest=False))
            return
        self._pause_requested = False
        self._begin(self._home_then_idle())

    # --- activities ------------------------------------------------------------------------------------------

    def _begin(self, activity: Coroutine[Any, Any, None]) -> None:
        assert self._activity is None or self._activity.done(), "one activity at a time"
        self._activity = asyncio.create_task(activity, name="activity")
        self._activity.add_done_callback(self._activity_ended)

    def _activity_ended(self, task: asyncio.Task[None]) -> None:
        """An activity that died of an error nobody expected (a bug): the arm holds and the daemon says why."""
        if task.cancelled() or task.exception() is None:
            return
        exc = task.exception()
        log.error("the %s failed", task.get_name(), exc_info=exc)
        self._hold_now()
        self._fault(f"internal error: {exc!r}")

    async def _end_activity(self) -> None:
        task, self._activity = self._activity, None
        if task is not None and not task.done():
            await _cancel(task)

    def _start_harvest(self) -> None:
        self._pause_requested = self._stop_requested = False
        if not self.states.snapshot.held:
            self.states.enter(State.PERCEIVING)
        self._begin(self._harvest())

    async def _harvest(self) -> None:
        """Harvest (a truss found in the gripper goes to the bin first), then home; a stop that waited for the
        truss in hand ends it in idle."""
        assert self.cycle is not None
        try:
            if self.cycle.holding:
                await self.cycle.place_held()
            await self.cycle.run(self.config.harvest.bunches)
            await self.checkpoint(State.HOMING)  # a stop or pause that waited for the last truss
            await self._home_streamed()
            self.states.enter(State.IDLE)
            self._finished.set()
        except HarvestStopped:
            self._stop_requested = False
            self.states.enter(State.IDLE)
        except CycleFault:
            pass  # the fault is held (state fault, reason published); resume or home recovers
        except WorkerError as exc:
            self._hold_now()
            self._fault(str(exc))

    async def _home_then_idle(self) -> None:
        """Home, the truss in the gripper to the bin first (and seen gone); a stop meanwhile ends it in idle."""
        assert self.cycle is not None
        try:
            if self.cycle.holding:
                await self.cycle.place_held()
                await self.cycle.confirm_pending()
                await self.checkpoint(State.HOMING)
            await self._home_streamed()
        except HarvestStopped:
            self._stop_requested = False
        except CycleFault:
            return
        except WorkerError as exc:
            self._hold_now()
            self._fault(str(exc))
            return
        self.states.enter(State.IDLE)

    async def _home_streamed(self) -> None:
        """Home through the servo loop (a jerk-limited joint move), so the stream and its telemetry go on."""
        self.states.enter(State.HOMING, phase="home")
        trajectory = joint_move(self.current_q(), self._q_home, self._home_limits, self._period, "home")
        await self.stream(trajectory, _no_phase_action)

    async def _home_by_move_joint(self) -> float:
        """Home with the controller's own moveJoint (start-up, recovery): the servo loop must be disarmed."""
        assert self._arm is not None
        return await self._arm.home(
            self._q_home, speed=self.config.arm.home_speed, acceleration=self.config.arm.home_acceleration
        )

    async def _recover(self, then_harvest: bool) -> None:
        """Out of a fault: the controller back and able to move, home, servo mode again, tools open. With a truss
        in the gripper the arm stays where it stopped: its way out to the bin comes first, then home or harvest."""
        assert self._arm is not None and self._servo is not None and self._worker is not None
        assert self.cycle is not None
        self.states.enter(State.HOMING, phase="recovery")
        holding = self.cycle.holding
        try:
            await self._bring_back_controller()
            if not holding:
                await self._servo_call(self._servo.disarm())
                await self._home_by_move_joint()
            await self._servo_call(self._servo.arm())
            if not holding:
                await self._open_tools(self._arm)
            self._worker.restart_if_broken()
        except (AuboError, ServoFault, ServoStateError, TimeoutError) as exc:
            self._fault(f"recovery failed: {exc}")
            return
        where = "servo mode on where the arm stopped, the truss to the bin next" if holding else "homed, servo mode on"
        self._note(f"recovered from the fault: controller back, {where}")
        if then_harvest:
            if not holding:
                self.states.enter(State.PERCEIVING)
            await self._harvest()
        elif holding:
            await self._home_then_idle()
        else:
            self.states.enter(State.IDLE)

    async def _open_tools(self, arm: AuboRpcClient) -> None:
        tool = self.config.tool
        await arm.set_tool_digital_output(tool.cutter_output, False)
        await arm.set_tool_digital_output(tool.gripper_output, False)

    async def _bring_back_controller(self) -> None:
        assert self._arm is not None
        arm = self._arm
        await arm.wait_connected(self.config.arm.connect_timeout_s)
        safety = await arm.safety_mode()
        if safety is SafetyMode.PROTECTIVE_STOP:
            await arm.unlock_protective_stop()
            deadline = time.monotonic() + UNLOCK_TIMEOUT_S
            while not (safety := await arm.safety_mode()).allows_motion and time.monotonic() < deadline:
                await asyncio.sleep(0.05)
        if not safety.allows_motion:
            raise AuboStateError(f"safety mode is {safety}: release it at the controller first")
        if await arm.robot_mode() is not RobotMode.RUNNING:
            await arm.power_up(POWER_UP_TIMEOUT_S)

    # --- faults and servo events -----------------------------------------------------------------------------

    def _on_servo_event(self, event: ServoEvent) -> None:
        """Called on the servo thread: hand over to the event loop, never block."""
        loop = self._loop
        if loop is not None and not loop.is_closed():
            loop.call_soon_threadsafe(self._handle_servo_event, event)

    def _handle_servo_event(self, event: ServoEvent) -> None:
        if isinstance(event, ServoFault):
            self._fault(f"{event.reason.value}: {event.detail}")
        elif isinstance(event, PhaseEntered):
            if self._phase_sink is not None:
                self._phase_sink(event.phase)
        elif isinstance(event, ArmStopped):
            self._note("the arm acknowledged the stop after the fault")

    def _fault(self, reason: str) -> None:
        """Hold a fault: state fault with its reason; whatever runs stops at its next step."""
        if self.states.state is State.FAULT:
            return
        self.faults += 1
        self.fault_reasons.append(reason)
        paused = self.states.state is State.PAUSED
        self._pause_requested = self._stop_requested = False
        self.states.enter(State.FAULT, fault=reason)
        log.error("fault: %s", reason)
        self._say(f"fault: {reason}")
        if self._exit_when_done:  # nobody is there to resume: the arm is stopped, the run ends (exit 1)
            self._ended_in_fault = True
            self._finished.set()
        if paused and self._activity is not None and self._activity is not asyncio.current_task():
            self._activity.cancel()  # nothing moves while paused: the waiting harvest just ends

    def _raise_if_faulted(self) -> None:
        if self.states.state is State.FAULT:
            raise CycleFault(self.states.snapshot.fault or "fault")

    def _hold_now(self) -> None:
        if self._servo is not None and self._servo.armed:
            self._servo.hold()

    async def _servo_call(self, future: Any) -> Any:
        return await asyncio.wait_for(asyncio.wrap_future(future), SERVO_CALL_TIMEOUT_S)

    async def _open_tools_quietly(self) -> None:
        """After a stop: the cutter open, and the gripper too unless a truss is in it."""
        if self._arm is not None:
            with contextlib.suppress(AuboError):
                await self._arm.set_tool_digital_output(self.config.tool.cutter_output, False)
                if not self.states.snapshot.held:
                    await self._arm.set_tool_digital_output(self.config.tool.gripper_output, False)

    # --- the harvest cycle's host (harvestd.harvest_cycle.CycleHost) -----------------------------------------

    def enter(self, state: State, phase: str | None = None) -> None:
        self._raise_if_faulted()
        self.states.enter(state, phase=phase)

    def current_q(self) -> FloatArray:
        """Where the stream is: the last target sent (the arm at rest there between motions)."""
        self._drain_samples()
        if self._latest is None:
            raise CycleFault("no servo sample yet: the stream is not running")
        return self._latest.q_cmd.copy()

    async def stream(self, trajectory: StreamTrajectory, on_phase: Callable[[str], Awaitable[None]]) -> MotionFinished:
        self._raise_if_faulted()
        assert self._servo is not None
        phases: asyncio.Queue[str] = asyncio.Queue()
        self._phase_sink = phases.put_nowait
        arrival: asyncio.Future[str] | None = None
        try:
            motion = asyncio.wrap_future(self._servo.execute(trajectory))
            while not (motion.done() and phases.empty()):
                if phases.empty():
                    arrival = asyncio.ensure_future(phases.get())
                    await asyncio.wait({motion, arrival}, return_when=asyncio.FIRST_COMPLETED)
                    if not arrival.done():
                        arrival.cancel()
                        continue
                    phase = arrival.result()
                else:
                    phase = phases.get_nowait()
                await on_phase(phase)
            return motion.result()
        except (ServoFault, ServoStateError) as exc:
            self._fault(_fault_text(exc))
            raise CycleFault(_fault_text(exc)) from None
        except asyncio.CancelledError:
            await self._brake_quietly()
            raise
        finally:
            self._phase_sink = None
            if arrival is not None:
                arrival.cancel()  # a stop, a shutdown or a fault ended the motion while it waited for a phase

    async def settle(
        self, q_target: FloatArray | None, timeout: float, tolerance: float = SETTLE_TOLERANCE_RAD
    ) -> bool:
        """Until the measured joints are within `tolerance` of `q_target` (None: where the stream comes to rest).

        A controller trails its servo targets (its lookahead), so the last target sent is not yet the pose.
        """
        deadline = time.monotonic() + timeout
        previous: FloatArray | None = None
        while True:
            self._raise_if_faulted()
            self._drain_samples()
            latest = self._latest
            if latest is not None:
                resting = q_target is not None or (
                    previous is not None and float(np.max(np.abs(latest.q_cmd - previous))) <= REST_STEP_RAD
                )
                target = latest.q_cmd if q_target is None else q_target
                if resting and float(np.max(np.abs(latest.q - target))) <= tolerance:
                    return True
                previous = latest.q_cmd
            if time.monotonic() >= deadline:
                return False
            await asyncio.sleep(self._period)

    async def _brake_quietly(self) -> None:
        if self._servo is not None and self._servo.armed:
            with contextlib.suppress(ServoFault, ServoStateError, TimeoutError):
                await self._servo_call(self._servo.hold())

    async def set_tool(self, output: int, value: bool) -> None:
        assert self._arm is not None
        self._raise_if_faulted()
        try:
            await self._arm.set_tool_digital_output(output, value)
        except AuboError as exc:
            reason = f"tool output {output} -> {value}: {exc}"
            self._hold_now()
            self._fault(reason)
            answered = isinstance(exc, AuboCallError | RpcError)  # a refusal: the output did not switch
            raise (ToolRefused if answered else CycleFault)(reason) from None

    async def checkpoint(self, resume_to: State) -> None:
        self._raise_if_faulted()
        if self._stop_requested:
            raise HarvestStopped
        if not self._pause_requested:
            return
        self._resume_to = resume_to
        self._resumed.clear()
        self.states.enter(State.PAUSED)
        await self._resumed.wait()
        self._raise_if_faulted()

    def interrupted(self) -> bool:
        return self._stop_requested or self._pause_requested

    def scene(self) -> SimScene | None:
        return None if self._scene_source is None else self._scene_source.scene()

    def next_scene(self) -> bool:
        return self._scene_source is not None and self._scene_source.next_scene()

    def report(self, result: TrussResult) -> None:
        line = result.line()
        self._say(line)
        if self._telemetry is not None:
            parts = (result.reason,) if result.ok else (result.outcome, result.reason)
            reason = ": ".join(str(part) for part in parts if part) or None
            report = PickReport(result.ok, str(result.outcome), result.cycle_time_s, result.plan_time_s, reason)
            self._telemetry.publish_pick(report)
        if self._recorder is not None:
            level = foxglove.INFO if result.ok else foxglove.WARNING
            self._recorder.event(time.monotonic(), line, level)

    def note(self, message: str, *, say: bool = False) -> None:
        if say:
            self._say(message)
        self._note(message)

    def show_perception(self, perception: Perception) -> None:
        if self._recorder is not None and perception.color is not None:
            self._recorder.image(perception.t, perception.color)

    def show_plan(self, plan: PlannedPick | Refusal) -> None:
        if self._recorder is None:
            return
        now = time.monotonic()
        context = plan.context
        self._recorder.point_cloud(now, context.cloud)
        self._recorder.environment(now, context.stems, context.pick_point)

    def set_held(self, held: bool) -> None:
        self.states.set_held(held)
        if self._recorder is not None and not held:
            self._recorder.truss(time.monotonic(), None)

    # --- telemetry and recording -----------------------------------------------------------------------------

    def _on_state_change(self, old: Snapshot, new: Snapshot) -> None:
        self._publish(new)
        detail = f" ({new.fault})" if new.fault else f" [{new.phase}]" if new.phase else ""
        truss = "" if new.held == old.held else ", truss held" if new.held else ", truss released"
        log.info("state %s -> %s%s%s", old.state, new.state, detail, truss)
        if self._recorder is not None:
            level = foxglove.ERROR if new.state is State.FAULT else foxglove.INFO
            self._recorder.event(time.monotonic(), f"state {old.state} -> {new.state}{detail}{truss}", level)

    def _publish(self, snapshot: Snapshot) -> None:
        if self._telemetry is not None:
            state = DaemonState(str(snapshot.state), snapshot.phase, snapshot.fault, snapshot.held)
            self._telemetry.publish_state(state)

    def _note(self, message: str) -> None:
        log.info("%s", message)
        if self._recorder is not None:
            self._recorder.event(time.monotonic(), message)

    def _drain_samples(self) -> None:
        if self._samples is not None:
            drained = self._samples.drain()
            if drained:
                self._latest = drained[-1]

    async def _record_transforms(self) -> None:
        """base -> flange -> tcp and base -> camera at 10 Hz from the measured joints, and the held truss."""
        assert self._kinematics is not None
        kinematics = self._kinematics
        camera = base_from_camera(self.config.camera)
        tool = invert(kinematics.fk_flange(self._q_home)) @ kinematics.fk(self._q_home)
        while True:
            await asyncio.sleep(TF_INTERVAL_S)
            self._drain_samples()
            sample = self._latest
            if sample is None or self._recorder is None:
                continue
            flange = kinematics.fk_flange(sample.q)
            self._recorder.transforms(
                sample.t, [("base", "flange", flange), ("flange", "tcp", tool), ("base", "camera_color", camera)]
            )
            if self.states.snapshot.held:
                self._recorder.truss(sample.t, (flange @ tool)[:3, 3])


async def _no_phase_action(phase: str) -> None:
    """Homing has one phase and nothing to do on it."""


async def _cancel(task: asyncio.Task[Any]) -> None:
    task.cancel()
    with contextlib.suppress(asyncio.CancelledError):
        await task


def _fault_text(exc: Exception) -> str:
    if isinstance(exc, ServoFault):
        return f"{exc.reason.value}: {exc.detail}"
    return str(exc)


def _print(line: str) -> None:
    print(line, flush=True)
