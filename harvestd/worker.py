"""Perception and planning in a process of their own, so neither can stall the servo thread through the GIL.

The camera reads, the detector (torch), the environment model and the OPS planner with its closed-loop
rollout all run in one worker process (`ProcessPoolExecutor(max_workers=1)`, "spawn" context: the daemon
has threads, which a fork would copy in whatever state they were). Its initializer loads the
configuration, the detector and the camera once. Requests and results are plain picklable dataclasses:

- `perceive(scene)`: one fresh frame -> the ripe pick points seen (`Perception`, best score first),
  plus the colour frame for the recording. `scene` tells the simulated camera which greenhouse it
  looks at and which trusses are gone from it (ignored by a real camera);
- `plan(PlanRequest)`: a target of the last perception, planned from `q_init` (the arm's current
  configuration) -> a `PlannedPick` (the 8 ms joint stream with its phase labels, the stems and the
  filtered cloud) or a typed `Refusal`. The target's obstacle cloud leaves out the other trusses seen
  (`harvestd.hanging_trusses`), and the stream is one the servo loop sends unchanged, slowed if need
  be (`harvestd.servo.stream_check`), clear of the joint limits;
- `prepare(scene)`: let the simulated camera render a changed scene ahead of the next read (ray
  casting a new scene takes most of a second, a real camera none), while the arm carries the truss;
- `place_configuration(q)`: the place pose the planner carries a truss to from `q` (for one found in the
  gripper at start-up, which no plan carries).

The daemon awaits each call through `asyncio`; the process keeps the last perception so a plan request
names its target by index instead of sending the cloud back and forth.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import ctypes
import dataclasses
import logging
import multiprocessing
import os
import signal
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from numpy.typing import NDArray

from harvestd.config import Config
from harvestd.control.dh_params import DHParams
from harvestd.control.limiter import JointLimits
from harvestd.control.rejections import Filter, Reason
from harvestd.errors import HarvestdError
from harvestd.outcomes import Outcome
from harvestd.servo.realtime import make_current_process_ordinary
from harvestd.vision.stems import StemCurve

if TYPE_CHECKING:
    from harvestd.control.ops_types import OpsPlan
    from harvestd.drivers.camera import RgbdFrame

log = logging.getLogger(__name__)
PR_SET_PDEATHSIG = 1  # prctl(2)

FloatArray = NDArray[np.float64]
Point = tuple[float, float, float]
# A controller stops the arm (protective stop) once a joint passes its limit, and it tracks the stream with a
# little overshoot: a stream that runs a joint to the limit itself stops the arm mid-pick.


class WorkerError(HarvestdError):
    """The worker could not perceive or plan (camera failure, worker process gone)."""


class LookFailed(WorkerError):
    """One look gave nothing fit to plan from (no frame, a stale or depthless frame, the detector failing on
    it); the next look may well work, so the cycle looks again instead of holding a fault at once."""


# --- requests and results ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SimScene:
    """What the simulated camera shows: the greenhouse of `seed` without the `removed` trusses."""

    seed: int
    removed: frozenset[int] = frozenset()


@dataclass(frozen=True)
class Sighting:
    """A ripe truss's pick point seen in a frame (base frame)."""

    point: Point
    score: float


@dataclass(frozen=True, eq=False)
class Perception:
    number: int  # counts the worker's perceptions; a plan request names the one its target comes from
    t: float  # host time.monotonic() of the frame
    sightings: tuple[Sighting, ...]  # best score first
    reason: str | None  # why nothing was seen, None when something was
    color: NDArray[np.uint8] | None  # the RGB frame, when asked for (the recording)
    detect_time_s: float
    duration_s: float  # the whole call in the worker: read, detect, deproject

    def sees(self, point: Point, radius: float) -> bool:
        """Whether a truss is seen within `radius` of `point` (a failed cut leaves it there)."""
        p = np.asarray(point)
        return any(float(np.linalg.norm(np.asarray(s.point) - p)) <= radius for s in self.sightings)


@dataclass(frozen=True)
class PlanRequest:
    perception: int  # Perception.number
    target: int  # index into its sightings
    q_init: tuple[float, ...]


@dataclass(frozen=True, eq=False)
class PlanContext:
    """What the planner saw, for the recording: the filtered cloud and the fitted stems."""

    pick_point: Point
    stems: tuple[StemCurve, ...]
    cloud: NDArray[np.float32]  # (m, 3) filtered stem points, base frame


@dataclass(frozen=True, eq=False)
class PlannedPick:
    context: PlanContext
    q: FloatArray  # (n, 6) every 8 ms, from q_init through the cut to the place pose
    phase: tuple[str, ...]
    dt: float
    theta: float  # the chosen approach yaw
    nodes: int
    plan_time_s: float  # OPS, the rollout and the check of the stream
    time_scale: float = 1.0  # below 1: the rollout's stream slowed down so the servo loop sends it unchanged

    @property
    def duration_s(self) -> float:
        return len(self.q) * self.dt


@dataclass(frozen=True, eq=False)
class Refusal:
    context: PlanContext
    outcome: Outcome  # UNREACHABLE or NO_FEASIBLE_SUBSPACE
    reason: str
    plan_time_s: float


PlanResult = PlannedPick | Refusal


def refusal_outcome(plan: OpsPlan) -> Outcome:
    """Unreachable when only the arm's reach (`W_U`, the place pose) stood in the way, else no sub-space."""
    rejections = [s.rejection for s in plan.sub_spaces if s.rejection is not None]
    if rejections and all(r.filter is Filter.W_U for r in rejections):
        return Outcome.UNREACHABLE
    if not rejections and any(r.reason is Reason.PLACE_UNREACHABLE for r in plan.rejections):
        return Outcome.UNREACHABLE
    return Outcome.NO_FEASIBLE_SUBSPACE


def refusal_reason(plan: OpsPlan) -> str:
    """The planner's reason, shortened to the filter's words when every sub-space fell to the same one."""
    distinct = list(dict.fromkeys(s.rejection for s in plan.sub_spaces if s.rejection is not None))
    if len(distinct) == 1:
        return str(distinct[0])
    return plan.reason or "the planner refused"


# --- the worker process --------------------------------------------------------------------------------------


class _WorkerState:
    """Everything the worker process keeps between calls (built once by the initializer)."""

    def __init__(self, config: Config, dh: DHParams | None) -> None:
        from harvestd.control.kinematics import ArmKinematics
        from harvestd.control.ops import OpsPlanner
        from harvestd.vision.detector import Detector

        self.config = config
        self.detector = Detector.from_config(config.detector)
        self.kinematics = ArmKinematics.from_config(config, dh)
        self.planner = OpsPlanner(config, self.kinematics)
        self.limits = JointLimits.from_arm_config(config.arm)
        self.camera: Any = None
        self.scene: SimScene | None = None
        self.perceptions = 0
        self.targets: tuple[Any, ...] = ()  # PickTarget of the last perception
        if config.camera.driver != "sim":  # a camera that is not there is a start-up error, not a fault later
            from harvestd.drivers.realsense import RealSenseCamera

            self.camera = RealSenseCamera(config.camera)
            self.camera.connect()
        else:  # the first scene rendered while the daemon homes, not at the first look
            self.prepare(SimScene(config.scene.seed))

    # The camera

    def camera_for(self, scene: SimScene | None) -> Any:
        if self.config.camera.driver == "sim":
            if scene is None:
                raise WorkerError('the simulated camera needs a scene (camera.driver = "sim")')
            self._show(scene)
        return self.camera

    def _show(self, scene: SimScene) -> None:
        if (
            self.camera is None
            or self.scene is None
            or scene.seed != self.scene.seed
            or not (self.scene.removed <= scene.removed)
        ):
            from sim_drivers.cell import true_camera_config
            from sim_drivers.d415 import SimulatedD415
            from sim_drivers.greenhouse import generate_greenhouse

            greenhouse = generate_greenhouse(scene.seed, self.config.scene.trusses, self.config)
            if self.camera is not None:
                self.camera.disconnect()
            self.camera = SimulatedD415(greenhouse, true_camera_config(self.config), scene.seed)
            self.camera.connect()
            self.scene = SimScene(scene.seed)
        for index in sorted(scene.removed - self.scene.removed):
            self.camera.remove_truss(index)
        self.scene = scene

    # The calls

    def perceive(self, scene: SimScene | None, with_color: bool) -> Perception:
        from harvestd.drivers.camera import CameraError
        from harvestd.hanging_trusses import hanging_trusses, without_hanging_trusses
        from harvestd.vision.perception import perceive_frame

        started = time.perf_counter()
        try:
            camera = self.camera_for(scene)
            frame = camera.read(self.config.camera.frame_timeout_s)
        except CameraError as exc:
            raise LookFailed(f"camera: {exc}") from None
        problem = frame_problem(frame, self.config.camera.max_frame_age_s)
        if problem is not None:
            raise LookFailed(problem)
        try:
            result = perceive_frame(frame, self.detector, self.config, with_stems=False)
        except Exception as exc:  # the detector (torch) failing on one frame: no plan from that look
            raise LookFailed(f"perception: {type(exc).__name__}: {exc}") from None
        trusses = hanging_trusses(frame, result.detections, self.config)
        self.perceptions += 1
        self.targets = tuple(
            dataclasses.replace(t, cloud=without_hanging_trusses(t.cloud, trusses, frame.intrinsics, self.config))
            for t in result.targets
        )
        return Perception(
            number=self.perceptions,
            t=frame.received_at,
            sightings=tuple(Sighting(t.point, t.score) for t in result.targets),
            reason=result.reason,
            color=frame.color if with_color else None,
            detect_time_s=result.detect_time_s,
            duration_s=time.perf_counter() - started,
        )

    def prepare(self, scene: SimScene) -> None:
        if self.config.camera.driver == "sim":
            self._show(scene)
            self.camera.render()

    def plan(self, request: PlanRequest) -> PlanResult:
        """OPS and the controller's rollout (`plan_pick_ops`, as `harvestd plan` runs them) for one target."""
        from harvestd.control.acceptance import stream_for
        from harvestd.control.pick_plan import plan_pick_ops

        if request.perception != self.perceptions or not 0 <= request.target < len(self.targets):
            raise WorkerError(f"plan request for target {request.target} of perception {request.perception}: stale")
        target = self.targets[request.target]
        started = time.perf_counter()
        pick, ops, _ = plan_pick_ops(
            target.cloud, target.point, np.asarray(request.q_init), None, self.config, self.planner
        )
        elapsed = time.perf_counter() - started  # the daemon waits for all of it: OPS and the rollout
        environment = ops.environment
        cloud = np.zeros((0, 3), np.float32) if environment is None else environment.points.astype(np.float32)
        context = PlanContext(target.point, tuple(ops.stems), cloud)
        if not pick.ok or pick.trajectory is None:
            if not ops.ok:
                outcome, reason = refusal_outcome(ops), refusal_reason(ops)
            else:  # OPS found poses, the controller could not complete any of them on the stem model
                outcome, reason = Outcome.UNREACHABLE, pick.reason or "the rollout failed"
            return Refusal(context, outcome, reason, elapsed)
        trajectory = pick.trajectory
        stream = stream_for(np.asarray(trajectory.q), tuple(trajectory.phase), trajectory.dt, self.limits)
        elapsed = time.perf_counter() - started  # with the check of the stream, which the daemon waits for too
        if isinstance(stream, str):
            return Refusal(context, Outcome.UNREACHABLE, stream, elapsed)
        return PlannedPick(
            context=context,
            q=stream.q,
            phase=stream.phase,
            dt=trajectory.dt,
            theta=pick.subspace.theta if pick.subspace is not None else float("nan"),
            nodes=pick.nodes,
            plan_time_s=elapsed,
            time_scale=stream.scale,
        )


def frame_problem(frame: RgbdFrame, max_age_s: float) -> str | None:
    """Why a frame (`RgbdFrame`) must not be planned from, None when it may: older than `max_age_s` (a driver
    handing back a frame it already delivered), or without a single valid depth pixel."""
    age = frame.age()
    if age > max_age_s:
        return f"camera: frame {frame.frame_number} is {age:.2f} s old (limit {max_age_s:g} s)"
    if not frame.depth.any():
        return f"camera: frame {frame.frame_number} has no valid depth"
    return None


_state: _WorkerState | None = None
_load_error: str | None = None


def _die_with_the_daemon(daemon_pid: int | None) -> None:
    """SIGKILL this process when the daemon dies, however it dies (kill -9 included): an orphaned worker would
    hold the camera and a core from the daemon restarted in its place. The daemon's main thread spawns it."""
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL) != 0:
        log.warning("worker: cannot follow the daemon's death: %s", os.strerror(ctypes.get_errno()))
    if os.getppid() != daemon_pid:  # it died before the line above
        os._exit(1)


def _initialize(config: Config, dh: DHParams | None) -> None:
    """Load once. A user's mistake (no weights file, no camera) is kept for `_ready` to report in one line:
    raised here, it would break the pool and print a traceback from the child instead."""
    global _state, _load_error
    daemon = multiprocessing.parent_process()
    if daemon is not None:  # the worker process, not the thread placement
        _die_with_the_daemon(daemon.pid)
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the daemon's to handle: it ends this process
    # Spawned from a real-time thread of the daemon (at a higher nice value planning took 5-10x as long on
    # a busy machine).
    make_current_process_ordinary()
    try:
        _state = _WorkerState(config, dh)
    except HarvestdError as exc:
        _load_error = str(exc)


def _loaded() -> _WorkerState:
    if _state is None:
        raise WorkerError(_load_error or "the perception worker did not load")
    return _state


def _ready() -> str:
    return _loaded().detector.source


def _perceive(scene: SimScene | None, with_color: bool) -> Perception:
    return _loaded().perceive(scene, with_color)


def _prepare(scene: SimScene) -> None:
    _loaded().prepare(scene)


def _plan(request: PlanRequest) -> PlanResult:
    return _loaded().plan(request)


def _place_configuration(q_from: tuple[float, ...]) -> tuple[float, ...] | None:
    q_place = _loaded().planner.place_configuration(q_from)
    return None if q_place is None else tuple(float(v) for v in q_place)


# --- the daemon's side ---------------------------------------------------------------------------------------


WorkerPlacement = Literal["process", "thread"]


class PlanningWorker:
    """The worker process seen from the daemon's event loop.

    `placement = "thread"` runs the same calls in a thread of the daemon's process instead: not for use,
    but to measure what the process buys the servo loop (`benchmarks/bench_daemon_timing.py --worker`).
    """

    def __init__(self, config: Config, dh: DHParams | None = None, placement: WorkerPlacement = "process") -> None:
        self._config = config
        self._dh = dh
        self._placement = placement
        self._pool: concurrent.futures.Executor | None = None
        self._ready: concurrent.futures.Future[str] | None = None
        self._broken = False

    def start(self) -> None:
        """Spawn the process and start loading (detector weights, camera) without waiting for it."""
        if self._placement == "thread":
            self._pool = concurrent.futures.ThreadPoolExecutor(
                max_workers=1, thread_name_prefix="worker", initializer=_initialize, initargs=(self._config, self._dh)
            )
        else:
            self._pool = concurrent.futures.ProcessPoolExecutor(
                max_workers=1,
                mp_context=multiprocessing.get_context("spawn"),
                initializer=_initialize,
                initargs=(self._config, self._dh),
            )
        self._ready = self._pool.submit(_ready)

    async def ready(self) -> str:
        """Once loaded: where the detector's weights came from. A failed load raises its error here."""
        assert self._ready is not None, "start() first"
        return await self._await(asyncio.wrap_future(self._ready))

    async def perceive(self, scene: SimScene | None, *, with_color: bool) -> Perception:
        return await self._call(_perceive, scene, with_color)

    async def prepare(self, scene: SimScene) -> None:
        await self._call(_prepare, scene)

    async def plan(self, request: PlanRequest) -> PlanResult:
        return await self._call(_plan, request)

    async def place_configuration(self, q_from: tuple[float, ...]) -> tuple[float, ...] | None:
        """Where the planner's place pose puts the joints, reached from `q_from`; None if it has no pose."""
        return await self._call(_place_configuration, q_from)

    def restart_if_broken(self) -> None:
        """After the process died (a crash in torch, the OOM killer): a fresh one, loading again."""
        if self._broken:
            self.close()
            self._broken = False
            self.start()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    async def _call(self, function: Any, *args: Any) -> Any:
        if self._pool is None:
            raise WorkerError("the perception worker is not running")
        try:
            future = self._pool.submit(function, *args)
        except concurrent.futures.BrokenExecutor:
            self._broken = True
            raise WorkerError("the perception worker process died") from None
        return await self._await(asyncio.wrap_future(future))

    async def _await(self, future: asyncio.Future[Any]) -> Any:
        try:
            return await future
        except concurrent.futures.BrokenExecutor:
            self._broken = True
            raise WorkerError("the perception worker process died") from None
