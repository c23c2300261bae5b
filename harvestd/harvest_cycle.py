"""One truss after another: perceive, choose, plan from where the arm is, stream, cut, carry, release.

    perceive ─► confirm the last pick ─► choose (best score, not closed) ─► plan from q_now ─► stream
        ▲                                      │ refused: next target                          │
        └──────────── from the place pose ◄── release at the bin ◄── place ◄── retract ◄── cut ┘

On the servo loop's phase events: entering `cut` closes the gripper, then the cutter (the trajectory
dwells there for `tool.cut_dwell_s`); entering `retract` opens the cutter and keeps the gripper closed;
at the end of `place` the gripper opens and the arm waits `tool.release_dwell_s`. The next truss is
perceived from the place pose (the bin is behind the base, out of the camera's view), so the arm only
goes home when the harvest ends.

Whether a pick worked is seen, not assumed: the next perception still showing a truss within
`MATCH_RADIUS_M` of the last pick point makes that attempt a `cut failed` (retried within
`harvest.max_retries`). A truss's cycle time runs from the start of its perceiving to the end of its
release dwell. `CycleHost` is what the cycle needs of the daemon (states, motion, tools, recording).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from harvestd.config import Config
from harvestd.control.limiter import JointLimiter, JointLimits
from harvestd.outcomes import MATCH_RADIUS_M, Outcome, Point, TargetBook, TrussResult
from harvestd.servo_loop import MotionFinished, StreamTrajectory
from harvestd.states import State
from harvestd.worker import Perception, PlannedPick, PlanningWorker, PlanRequest, Refusal, SimScene, WorkerError

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
MAX_JOINT_MOVE_TICKS = 125 * 60  # a joint move longer than a minute is a bug in its limits


class CycleFault(Exception):
    """The control path failed during a pick (servo fault, a tool output refused); the arm is stopped."""


class CycleHost(Protocol):
    """The daemon as the harvest cycle sees it."""

    def enter(self, state: State, phase: str | None = None) -> None: ...
    def current_q(self) -> FloatArray: ...
    async def stream(self, trajectory: StreamTrajectory, on_phase: Callable[[str], Awaitable[None]]) -> MotionFinished:
        """Stream a trajectory, calling `on_phase` as each phase's first sample goes out; CycleFault on a fault."""
        ...

    async def set_tool(self, output: int, value: bool) -> None:
        """A tool output; CycleFault (the arm held) when the controller refuses it."""
        ...

    async def checkpoint(self, resume_to: State) -> None:
        """Returns at once, or after a resume when a pause was asked for (the state is paused meanwhile)."""
        ...

    def scene(self) -> SimScene | None: ...
    def next_scene(self) -> bool: ...
    def report(self, result: TrussResult) -> None: ...
    def note(self, message: str, *, say: bool = False) -> None:
        """Log (and record) a notice; `say` also prints it with the truss lines."""
        ...

    def show_perception(self, perception: Perception) -> None: ...
    def show_plan(self, plan: PlannedPick | Refusal) -> None: ...
    def show_truss(self, held: bool) -> None: ...


@dataclass(frozen=True)
class _Attempt:
    """A pick that went all the way to the bin, waiting for the next look to confirm it."""

    point: Point
    cycle_time_s: float
    plan_time_s: float


class HarvestCycle:
    def __init__(self, config: Config, worker: PlanningWorker, host: CycleHost) -> None:
        self._config = config
        self._worker = worker
        self._host = host
        self.book = TargetBook(config.harvest.max_retries)
        self._pending: _Attempt | None = None
        self._preparing: asyncio.Task[None] | None = None

    @property
    def recording_images(self) -> bool:
        return bool(self._config.record.path)

    async def run(self, limit: int = 0) -> None:
        """Harvest until no target is left or `limit` trusses have ended (0: no limit)."""
        while True:
            await self._host.checkpoint(State.PERCEIVING)
            started = time.monotonic()
            perception = await self._perceive()
            self._confirm(perception)
            if self._reached(limit):
                return
            candidates = self.book.open_targets([s.point for s in perception.sightings])
            if not candidates:
                if self._host.next_scene():
                    continue
                why = perception.reason or "every truss in view has ended"
                self._host.note(f"{Outcome.NO_TARGET} left: {why}", say=True)
                return
            await self._plan_and_pick(perception, candidates, started, limit)
            if self._reached(limit) and self._pending is None:
                return

    def _reached(self, limit: int) -> bool:
        return bool(limit) and len(self.book.results) >= limit

    # --- perceiving ----------------------------------------------------------------------------------------

    async def _perceive(self) -> Perception:
        self._host.enter(State.PERCEIVING)
        if self._preparing is not None:
            preparing, self._preparing = self._preparing, None
            with contextlib.suppress(WorkerError):  # the read below meets the same problem and reports it
                await preparing
        perception = await self._worker.perceive(self._host.scene(), with_color=self.recording_images)
        self._host.show_perception(perception)
        return perception

    def _confirm(self, perception: Perception) -> None:
        """The last pick worked if its truss is gone from its pick point."""
        attempt, self._pending = self._pending, None
        if attempt is None:
            return
        if perception.sees(attempt.point, MATCH_RADIUS_M):
            outcome, reason = Outcome.CUT_FAILED, "the truss is still at its pick point"
        else:
            outcome, reason = Outcome.PICKED, None
        result = self.book.record(
            attempt.point, outcome, cycle_time_s=attempt.cycle_time_s, plan_time_s=attempt.plan_time_s, reason=reason
        )
        if result is None:
            self._host.note(f"{outcome} at {_format(attempt.point)}; trying again")
        else:
            self._host.report(result)

    # --- planning and picking ------------------------------------------------------------------------------

    async def _plan_and_pick(self, perception: Perception, candidates: list[int], started: float, limit: int) -> None:
        """Plan the best open target; on a refusal the next. Returns after one pick (or when all refused)."""
        for index in candidates:
            point = perception.sightings[index].point
            while True:
                self._host.enter(State.PLANNING)
                q_now = self._host.current_q()
                plan = await self._worker.plan(PlanRequest(perception.number, index, tuple(q_now.tolist())))
                self._host.show_plan(plan)
                if isinstance(plan, Refusal):
                    result = self.book.record(point, plan.outcome, plan_time_s=plan.plan_time_s, reason=plan.reason)
                    if result is not None:
                        self._host.report(result)
                    break
                await self._host.checkpoint(State.APPROACHING)
                if await self._pick(plan, point, started):
                    return
                # Held by a pause on the way in: once resumed, plan again from where the arm stopped.
                await self._host.checkpoint(State.PLANNING)
            if self._reached(limit):
                return

    async def _pick(self, plan: PlannedPick, point: Point, started: float) -> bool:
        """Stream the pick and release at the bin; False when it was held before the end (a pause)."""
        trajectory = StreamTrajectory.from_samples(plan.q, plan.phase, plan.dt)
        tool = self._config.tool
        cut_started = False

        async def on_phase(phase: str) -> None:
            nonlocal cut_started
            if phase == "approach":
                self._host.enter(State.APPROACHING, phase)
            elif phase == "cut":
                self._host.enter(State.CUTTING, phase)
                cut_started = True
                await self._host.set_tool(tool.gripper_output, True)
                await self._host.set_tool(tool.cutter_output, True)
            elif phase == "retract":
                self._host.enter(State.RETRACTING, phase)
                await self._host.set_tool(tool.cutter_output, False)
                self._host.show_truss(True)
                self._prepare_next_view()
            elif phase == "place":
                self._host.enter(State.PLACING, phase)

        try:
            finished = await self._host.stream(trajectory, on_phase)
        except CycleFault as exc:
            self._record_fault(point, started, plan, str(exc))
            raise
        if not finished.completed:
            if cut_started:
                await self._host.set_tool(tool.cutter_output, False)
            return False
        await self._host.set_tool(tool.gripper_output, False)
        self._host.show_truss(False)
        await asyncio.sleep(tool.release_dwell_s)
        self._pending = _Attempt(point, time.monotonic() - started, plan.plan_time_s)
        return True

    def _record_fault(self, point: Point, started: float, plan: PlannedPick, reason: str) -> None:
        result = self.book.record(
            point,
            Outcome.FAULT,
            cycle_time_s=time.monotonic() - started,
            plan_time_s=plan.plan_time_s,
            reason=reason,
        )
        if result is not None:
            self._host.report(result)

    def _prepare_next_view(self) -> None:
        """The truss is off its plant: let the simulated camera render the new scene while the arm carries it."""
        scene = self._host.scene()
        if scene is not None and self._preparing is None:
            self._preparing = asyncio.create_task(self._worker.prepare(scene))


def joint_move(q_from: FloatArray, q_to: FloatArray, limits: JointLimits, dt: float, phase: str) -> StreamTrajectory:
    """A jerk-limited joint-space move from rest to rest (ruckig, the servo loop's own limiter), e.g. homing."""
    limiter = JointLimiter(limits, dt, np.asarray(q_from, dtype=float))
    target = np.asarray(q_to, dtype=float)
    samples = [limiter.q]
    for _ in range(MAX_JOINT_MOVE_TICKS):
        samples.append(limiter.step_track(target))
        if limiter.at_rest and np.allclose(limiter.q, target, atol=1e-9):
            break
    else:
        raise ValueError(f"a joint move did not reach its target within {MAX_JOINT_MOVE_TICKS} ticks")
    return StreamTrajectory.from_samples(np.array(samples), [phase] * len(samples), dt)


def _format(point: Point) -> str:
    return "(" + ", ".join(f"{v:+.3f}" for v in point) + ")"
