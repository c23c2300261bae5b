"""One truss after another: perceive, choose, plan from where the arm is, stream, cut, carry, release.

    perceive ─► confirm the last pick ─► choose (best score, not closed) ─► plan from q_now ─► stream
        ▲                                      │ refused: next target                          │
        └──────────── from the place pose ◄── release at the bin ◄── place ◄── retract ◄── cut ┘

On the servo loop's phase events: entering `cut` closes the gripper, then the cutter (the trajectory
dwells there for `tool.cut_dwell_s`), once the arm is on the pick pose: not at all if it does not get
there within the dwell, since blades closing anywhere else could cut a stem. Entering `retract` opens
the cutter and keeps the gripper closed; at the end of `place` the gripper opens and the arm waits
`tool.release_dwell_s`. The controller trails its servo targets (its lookahead), so the tools act once
the measured joints have reached the pose the stream rests on, not when the target was sent. The next
truss is perceived from the place pose (the bin is behind the base, out of the camera's view), so the
arm only goes home when the harvest ends.

Planning ahead: while the arm carries out a pick, the worker plans the next open target of the same
perception from the configuration that pick ends in (the last sample of its stream). After the release,
the new perception confirms the last pick and names the best open target; when that is the one planned
ahead (within `MATCH_RADIUS_M`) and the arm stands where that plan starts, the plan is used as it is,
otherwise the target is planned there and then from the arm's configuration. Either way the stream
starts where the arm is; the ahead-made plan is marked as such in the truss's line.

Whether a pick worked is seen, not assumed: the next perception still showing a truss within
`MATCH_RADIUS_M` of the last pick point makes that attempt a `cut failed` (retried within
`harvest.max_retries`). A truss's cycle time runs from the start of its perceiving to the end of its
release dwell; `CycleClock` keeps what each step of it took (perceive, plan, approach, cut, retract, place,
settle, release), printed in the truss's line. `CycleHost` is what the cycle needs of the daemon (states,
motion, tools, recording).

The truss in the gripper (`HeldTruss`, from the cutter's command to the release) is never forgotten: a stop
or a pause lets its pick finish and takes the look that confirms it before the harvest ends or holds; a
fault leaves it with the way out its pick was on, which the recovery finishes from where the arm stopped
(`resumed`) before anything else moves; one found in the gripper at start-up goes to the bin by a joint
move from home; and a daemon that stops with a truss in hand reports it (`conclude`).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray
from scipy.interpolate import CubicSpline

from harvestd.config import Config
from harvestd.control.limiter import JointLimiter, JointLimits
from harvestd.outcomes import MATCH_RADIUS_M, Outcome, Point, TargetBook, TrussResult
from harvestd.servo.messages import MotionFinished
from harvestd.servo.trajectory import StreamTrajectory
from harvestd.states import State
from harvestd.worker import (
    LookFailed,
    Perception,
    PlannedPick,
    PlanningWorker,
    PlanRequest,
    Refusal,
    SimScene,
    WorkerError,
)

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
MAX_JOINT_MOVE_TICKS = 125 * 60  # a joint move longer than a minute is a bug in its limits
SETTLE_TIMEOUT_S = 1.0  # for the arm to come to rest over the bin after the last target went out
LOOKAHEAD_START_TOLERANCE_RAD = 1e-3  # a plan made ahead is used only if the arm ended where it was to start
# The gripper opens once the arm is this near its rest over the bin (a few mm at the TCP; the truss only has to
# fall into the bin), instead of waiting for the controller's last fraction of a millimetre.
RELEASE_TOLERANCE_RAD = 0.01
LOOK_ATTEMPTS = 3  # looks in a row that give nothing fit to plan from before the camera is a fault
# The share of the acceleration and jerk limits that easing a resumed stream into its speed may take; the stream's
# own motion has the rest.
EASE_SHARE = 0.25
FOUND_REASON = "found in the gripper at start-up, so no look can confirm it"


class CycleFault(Exception):
    """The control path failed during a pick (servo fault, a tool output refused); the arm is stopped."""


class ToolRefused(CycleFault):
    """The controller answered a tool output with a refusal: the output did not switch."""


class HarvestStopped(Exception):
    """A stop asked for while a truss was in hand, honoured now that the truss is in the bin (and seen gone)."""


class CycleHost(Protocol):
    """The daemon as the harvest cycle sees it."""

    def enter(self, state: State, phase: str | None = None) -> None: ...
    def current_q(self) -> FloatArray: ...
    async def stream(self, trajectory: StreamTrajectory, on_phase: Callable[[str], Awaitable[None]]) -> MotionFinished:
        """Stream a trajectory, calling `on_phase` as each phase's first sample goes out; CycleFault on a fault."""
        ...

    async def set_tool(self, output: int, value: bool) -> None:
        """A tool output; ToolRefused (the arm held) when the controller refuses it, CycleFault when no answer
        says whether it switched."""
        ...

    async def settle(self, q_target: FloatArray | None, timeout: float, tolerance: float = ...) -> bool:
        """Wait until the measured joints are within `tolerance` (rad) of `q_target` (None: where the stream
        rests; by default the pose itself); False on timeout."""
        ...

    async def checkpoint(self, resume_to: State) -> None:
        """Returns at once, or after a resume when a pause was asked for (the state is paused meanwhile);
        HarvestStopped when a stop waited for the truss in hand."""
        ...

    def interrupted(self) -> bool:
        """A stop or a pause was asked for and waits for the truss in hand."""
        ...

    def scene(self) -> SimScene | None: ...
    def next_scene(self) -> bool: ...
    def report(self, result: TrussResult) -> None: ...
    def note(self, message: str, *, say: bool = False) -> None:
        """Log (and record) a notice; `say` also prints it with the truss lines."""
        ...

    def show_perception(self, perception: Perception) -> None: ...
    def show_plan(self, plan: PlannedPick | Refusal) -> None: ...
    def set_held(self, held: bool) -> None:
        """A truss is in the gripper (the state says so, the recording shows it) or no longer."""
        ...


class CycleClock:
    """When each step of one attempt at a truss began, from its perceiving on: where its cycle time goes."""

    def __init__(self) -> None:
        self.started = time.monotonic()
        self._marks: list[tuple[str, float]] = [("perceive", self.started)]

    def mark(self, step: str) -> None:
        self._marks.append((step, time.monotonic()))

    def elapsed(self) -> float:
        return time.monotonic() - self.started

    def phases(self) -> tuple[tuple[str, float], ...]:
        """Seconds per step up to now, in order; a step entered again (planning after a pause) adds up."""
        ends = [t for _, t in self._marks[1:]] + [time.monotonic()]
        totals: dict[str, float] = {}
        for (step, start), end in zip(self._marks, ends, strict=True):
            totals[step] = totals.get(step, 0.0) + end - start
        return tuple(totals.items())


@dataclass(frozen=True)
class _Pick:
    """The truss a pick goes for: where it was, its clock and its plan (what its line says)."""

    point: Point
    clock: CycleClock
    plan_time_s: float
    planned_ahead: bool


@dataclass(frozen=True)
class HeldTruss:
    """A truss in the gripper and the stream that takes it to the bin: its pick's own from sample `out_from` (at
    rest on the pick pose) on, or for one found in the gripper at start-up none until it is placed."""

    pick: _Pick | None  # None: found in the gripper at start-up, its pick point unknown
    way: StreamTrajectory | None = None
    out_from: int = 0


@dataclass(frozen=True)
class _Attempt:
    """A pick that went all the way to the bin, waiting for the next look to confirm it."""

    point: Point
    cycle_time_s: float
    plan_time_s: float
    planned_ahead: bool
    phases: tuple[tuple[str, float], ...]


@dataclass
class Lookahead:
    """The next target planned while the arm carries the current one, from where that motion ends."""

    point: Point
    q_init: FloatArray
    plan: asyncio.Task[PlannedPick | Refusal]

    def fits(self, point: Point, q_now: FloatArray) -> bool:
        return self.misfit(point, q_now) is None

    def misfit(self, point: Point, q_now: FloatArray) -> str | None:
        """Why the plan made ahead is not the one to stream now, None when it is."""
        distance = float(np.linalg.norm(np.asarray(point) - np.asarray(self.point)))
        if distance > MATCH_RADIUS_M:
            return f"another target ({distance * 1000:.0f} mm from the one planned)"
        offset = float(np.max(np.abs(q_now - self.q_init)))
        if offset > LOOKAHEAD_START_TOLERANCE_RAD:
            return f"the arm is {offset:.4f} rad from where that plan starts"
        return None


class HarvestCycle:
    def __init__(self, config: Config, worker: PlanningWorker, host: CycleHost) -> None:
        self._config = config
        self._worker = worker
        self._host = host
        self.book = TargetBook(config.harvest.max_retries)
        self._pending: _Attempt | None = None
        self._held: HeldTruss | None = None
        self._preparing: asyncio.Task[None] | None = None
        self._lookahead: Lookahead | None = None
        self._ended_before = 0  # trusses ended before this harvest (`limit` counts this one's)

    @property
    def recording_images(self) -> bool:
        return bool(self._config.record.path)

    @property
    def holding(self) -> bool:
        """A truss is in the gripper (or, found closed at start-up, may be)."""
        return self._held is not None

    @property
    def in_hand(self) -> bool:
        """A truss is in the gripper, or in the bin and not yet seen gone from its plant."""
        return self._held is not None or self._pending is not None

    async def run(self, limit: int = 0) -> None:
        """Harvest until no target is left or `limit` more trusses have ended (0: no limit)."""
        self._ended_before = len(self.book.results)
        try:
            await self._run(limit)
        finally:
            self._drop_lookahead()

    async def _run(self, limit: int) -> None:
        while True:
            if self._host.interrupted():
                await self.confirm_pending()  # the last pick is reported before the harvest stops or holds
            await self._host.checkpoint(State.PERCEIVING)
            clock = CycleClock()
            perception = await self._perceive()
            self._confirm(perception)
            if self._reached(limit):
                return
            await self._host.checkpoint(State.PLANNING)  # a stop or pause asked for during that look
            candidates = self._planned_first(
                perception, self.book.open_targets([s.point for s in perception.sightings])
            )
            if not candidates:
                if self._host.next_scene():
                    continue
                why = perception.reason or "every truss in view has ended"
                self._host.note(f"{Outcome.NO_TARGET} left: {why}", say=True)
                return
            await self._plan_and_pick(perception, candidates, clock, limit)
            if self._reached(limit) and self._pending is None:
                return

    def _reached(self, limit: int) -> bool:
        return bool(limit) and len(self.book.results) - self._ended_before >= limit

    # --- perceiving ----------------------------------------------------------------------------------------

    async def _perceive(self) -> Perception:
        self._host.enter(State.PERCEIVING)
        if self._preparing is not None:
            preparing, self._preparing = self._preparing, None
            with contextlib.suppress(WorkerError):  # the read below meets the same problem and reports it
                await preparing
        failed = 0
        while True:
            try:
                perception = await self._worker.perceive(self._host.scene(), with_color=self.recording_images)
            except LookFailed as exc:
                failed += 1
                if failed == LOOK_ATTEMPTS:
                    raise WorkerError(f"{LOOK_ATTEMPTS} looks in a row failed, the last: {exc}") from None
                self._host.note(f"look failed ({exc}): no plan from it; looking again", say=True)
                continue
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
            attempt.point,
            outcome,
            cycle_time_s=attempt.cycle_time_s,
            plan_time_s=attempt.plan_time_s,
            planned_ahead=attempt.planned_ahead,
            reason=reason,
            phases=attempt.phases,
        )
        if result is None:
            why = f": {reason}" if reason else ""
            self._host.note(f"{outcome} at {_format(attempt.point)}{why}; trying again", say=True)
        else:
            self._host.report(result)

    # --- planning and picking ------------------------------------------------------------------------------

    async def _plan_and_pick(
        self, perception: Perception, candidates: list[int], clock: CycleClock, limit: int
    ) -> None:
        """Plan the best open target; on a refusal the next. Returns after one pick (or when all refused)."""
        for position, index in enumerate(candidates):
            point = perception.sightings[index].point
            if self.book.is_closed(point):  # seen twice in this look: ended by the refusal just recorded
                continue
            while True:
                self._host.enter(State.PLANNING)
                clock.mark("plan")
                plan, ahead = await self._plan(perception, index)
                self._host.show_plan(plan)
                if isinstance(plan, Refusal):
                    result = self.book.record(
                        point, plan.outcome, plan_time_s=plan.plan_time_s, planned_ahead=ahead, reason=plan.reason
                    )
                    if result is not None:
                        self._host.report(result)
                    break
                await self._host.checkpoint(State.APPROACHING)
                following = self._next_open(perception, candidates[position + 1 :])
                if await self._pick(plan, point, clock, ahead, perception, following):
                    return
                # Held by a pause on the way in: once resumed, plan again from where the arm stopped.
                await self._host.checkpoint(State.PLANNING)
            if self._reached(limit):
                return

    async def _plan(self, perception: Perception, index: int) -> tuple[PlannedPick | Refusal, bool]:
        """The target planned from the arm's configuration now: ahead of time if that plan fits, else here."""
        point = perception.sightings[index].point
        q_now = self._host.current_q()
        lookahead, self._lookahead = self._lookahead, None
        if lookahead is not None and lookahead.fits(point, q_now):
            with contextlib.suppress(WorkerError):  # planned again just below, where the error is reported
                return await lookahead.plan, True
        elif lookahead is not None:
            log.info("the plan made ahead does not fit: %s", lookahead.misfit(point, q_now))
            lookahead.plan.cancel()
        request = PlanRequest(perception.number, index, tuple(q_now.tolist()))
        return await self._worker.plan(request), False

    def _planned_first(self, perception: Perception, candidates: list[int]) -> list[int]:
        """The open targets, the one planned ahead first: any order among them is as good, and that one is planned."""
        if self._lookahead is None:
            return candidates
        planned = np.asarray(self._lookahead.point)
        distances = [float(np.linalg.norm(np.asarray(perception.sightings[i].point) - planned)) for i in candidates]
        if not distances or min(distances) > MATCH_RADIUS_M:
            return candidates
        first = candidates[int(np.argmin(distances))]
        return [first, *(i for i in candidates if i != first)]

    def _next_open(self, perception: Perception, later: list[int]) -> int | None:
        return next((i for i in later if not self.book.is_closed(perception.sightings[i].point)), None)

    def _plan_ahead(self, perception: Perception, index: int | None, q_end: FloatArray) -> None:
        """While the arm moves, the worker plans the next target from where this motion ends."""
        self._drop_lookahead()
        if index is None:
            return
        request = PlanRequest(perception.number, index, tuple(q_end.tolist()))
        task = asyncio.ensure_future(self._worker.plan(request))
        self._lookahead = Lookahead(perception.sightings[index].point, q_end.copy(), task)

    def _drop_lookahead(self) -> None:
        lookahead, self._lookahead = self._lookahead, None
        if lookahead is not None:
            lookahead.plan.cancel()

    async def _pick(
        self,
        plan: PlannedPick,
        point: Point,
        clock: CycleClock,
        planned_ahead: bool,
        perception: Perception,
        following: int | None,
    ) -> bool:
        """Stream the pick and release at the bin; False when it was held on the way in (a pause), before the cut."""
        trajectory = StreamTrajectory.from_samples(plan.q, plan.phase, plan.dt)
        tool = self._config.tool
        at_pick = max(i for i, phase in enumerate(plan.phase) if phase == "cut")  # at rest on the pick pose
        pick = _Pick(point, clock, plan.plan_time_s, planned_ahead)

        async def on_phase(phase: str) -> None:
            clock.mark(phase)
            if phase == "approach":
                self._host.enter(State.APPROACHING, phase)
                self._plan_ahead(perception, following, plan.q[-1])
            elif phase == "cut":
                self._host.enter(State.CUTTING, phase)
                if await self._host.settle(plan.q[at_pick], tool.cut_dwell_s):
                    await self._host.set_tool(tool.gripper_output, True)
                    await self._cut(HeldTruss(pick, trajectory, at_pick))
                else:  # blades closed anywhere else could cut a stem: the pass goes on empty, the look after tells
                    self._host.note("the arm did not reach the pick pose within the cut dwell: no cut", say=True)
            elif phase == "retract":
                await self._on_way_out(phase)
            elif phase == "place":
                self._host.enter(State.PLACING, phase)

        try:
            finished = await self._host.stream(trajectory, on_phase)
            if not finished.completed and self._held is None:
                self._drop_lookahead()
                return False
            if finished.completed:
                await self._release(pick)
            else:  # held as the cut began (a pause that came late): the rest of the way out from where it stopped
                await self.place_held()
        except CycleFault as exc:
            self._drop_lookahead()
            self._fault_met(pick, str(exc))
            raise
        return True

    async def _cut(self, held: HeldTruss) -> None:
        """Close the cutter: the truss is held from the command on, unless the controller refuses it."""
        self._hold(held)
        try:
            await self._host.set_tool(self._config.tool.cutter_output, True)
        except ToolRefused:
            self._hold(None)
            raise

    async def _on_way_out(self, phase: str) -> None:
        """The truss cut: open the cutter (the gripper keeps it) and let the camera see the plant without it."""
        self._host.enter(State.RETRACTING, phase)
        if self._held is not None:
            await self._host.set_tool(self._config.tool.cutter_output, False)
            self._prepare_next_view()

    async def _release(self, pick: _Pick | None) -> None:
        """Over the bin: let go once the arm is there and the truss has had time to fall; the next look confirms it."""
        clock = None if pick is None else pick.clock
        if clock is not None:
            clock.mark("settle")
        if not await self._host.settle(None, SETTLE_TIMEOUT_S, RELEASE_TOLERANCE_RAD):
            self._host.note("the arm had not settled over the bin; releasing now")
        if clock is not None:
            clock.mark("release")
        await self._host.set_tool(self._config.tool.gripper_output, False)
        self._hold(None)
        await asyncio.sleep(self._config.tool.release_dwell_s)
        if pick is None:
            self._host.report(self.book.record_unlocated(Outcome.PICKED, FOUND_REASON))
        else:
            assert clock is not None
            self._pending = _Attempt(pick.point, clock.elapsed(), pick.plan_time_s, pick.planned_ahead, clock.phases())

    def _hold(self, held: HeldTruss | None) -> None:
        was, self._held = self._held is not None, held
        if was != (held is not None):
            self._host.set_held(held is not None)

    def _fault_met(self, pick: _Pick, reason: str) -> None:
        """A fault during a pick: a failed attempt, to try again, unless the truss is cut: then it waits in the
        gripper for the recovery to take it to the bin."""
        if self._held is not None:
            self._host.note(f"fault with the truss of {_format(pick.point)} in the gripper: {reason}", say=True)
            return
        result = self.book.record(
            pick.point,
            Outcome.FAULT,
            cycle_time_s=pick.clock.elapsed(),
            plan_time_s=pick.plan_time_s,
            reason=reason,
        )
        if result is None:  # tried again after the recovery; the attempt is on record meanwhile
            self._host.note(f"{Outcome.FAULT} at {_format(pick.point)}: {reason}; trying again", say=True)
        else:
            self._host.report(result)

    # --- the truss in the gripper, whatever interrupted its pick -----------------------------------------

    def found_in_gripper(self) -> None:
        """Start-up found the gripper closed: a truss may be in it, of a pick an earlier run did not finish."""
        self._hold(HeldTruss(None))

    async def place_held(self) -> None:
        """Take the truss in the gripper to the bin from where the arm is at rest, and let it go: on the rest of its
        pick's way out, or (found at start-up) by a joint move to the place pose. CycleFault leaves it held."""
        held = self._held
        assert held is not None, "no truss in the gripper"
        await self._host.settle(None, SETTLE_TIMEOUT_S)  # the stream's samples are the arm's again (after a fault)
        q_now = self._host.current_q()
        if held.way is None:
            held = HeldTruss(held.pick, await self._way_to_bin(q_now))
            self._held = held
        assert held.way is not None
        trajectory = resumed(held.way, held.out_from, q_now, JointLimits.for_plans(self._config))
        clock = None if held.pick is None else held.pick.clock

        async def on_phase(phase: str) -> None:
            if clock is not None:
                clock.mark(phase)
            if phase == "retract":
                await self._on_way_out(phase)
            else:
                self._host.enter(State.PLACING, phase)

        self._prepare_next_view()
        await self._host.stream(trajectory, on_phase)
        await self._release(held.pick)

    async def _way_to_bin(self, q_now: FloatArray) -> StreamTrajectory:
        """A joint move from the arm's configuration to the place pose the planner would carry a truss to."""
        q_place = await self._worker.place_configuration(tuple(q_now.tolist()))
        if q_place is None:
            raise WorkerError(f"planner.place_point {list(self._config.planner.place_point)} has no reachable pose")
        period = 1.0 / self._config.servo.rate_hz
        return joint_move(q_now, np.asarray(q_place), homing_limits(self._config), period, "place")

    async def confirm_pending(self) -> None:
        """The look that tells whether the last pick worked, taken now (a stop, a pause, a home); a look that fails
        leaves it picked but unseen, with why."""
        if self._pending is None:
            return
        try:
            perception = await self._perceive()
        except WorkerError as exc:
            self._settle_unseen(f"not seen gone: the look failed ({exc})")
            return
        self._confirm(perception)

    def conclude(self, why: str) -> None:
        """The daemon stops: the truss in the gripper ends held, and a pick not seen yet ends picked, unseen."""
        held, self._held = self._held, None  # still in the gripper: the state keeps saying so
        if held is not None:
            self._host.report(self._held_result(held.pick, f"in the gripper when {why}"))
        self._settle_unseen(f"not seen gone: {why} before the next look")

    def _held_result(self, pick: _Pick | None, reason: str) -> TrussResult:
        if pick is None:
            return self.book.record_unlocated(Outcome.HELD, reason)
        result = self.book.record(
            pick.point,
            Outcome.HELD,
            cycle_time_s=pick.clock.elapsed(),
            plan_time_s=pick.plan_time_s,
            planned_ahead=pick.planned_ahead,
            reason=reason,
            phases=pick.clock.phases(),
        )
        assert result is not None  # held is final
        return result

    def _settle_unseen(self, reason: str) -> None:
        attempt, self._pending = self._pending, None
        if attempt is None:
            return
        result = self.book.record(
            attempt.point,
            Outcome.PICKED,
            cycle_time_s=attempt.cycle_time_s,
            plan_time_s=attempt.plan_time_s,
            planned_ahead=attempt.planned_ahead,
            reason=reason,
            phases=attempt.phases,
        )
        assert result is not None  # picked is final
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


def homing_limits(config: Config) -> JointLimits:
    """The arm's limits capped at `arm.home_speed` and `arm.home_acceleration`: for joint moves outside a plan."""
    limits = JointLimits.from_arm_config(config.arm)
    return dataclasses.replace(
        limits,
        max_velocity=tuple(min(v, config.arm.home_speed) for v in limits.max_velocity),
        max_acceleration=tuple(min(a, config.arm.home_acceleration) for a in limits.max_acceleration),
    )


def resumed(way: StreamTrajectory, start: int, q_now: FloatArray, limits: JointLimits) -> StreamTrajectory:
    """The rest of `way` for an arm stopped on or near it: a joint move onto its nearest sample from `start` on,
    then along it, eased in from rest; within plan `limits` the servo loop sends it unchanged. Cut samples left
    are the way out's (the truss is cut)."""
    q = np.asarray(way.q)
    k = start + int(np.argmin(np.max(np.abs(q[start:] - q_now), axis=1)))
    phases = tuple("retract" if phase == "cut" else phase for phase in way.phase[k:])
    lead = joint_move(q_now, q[k], limits, way.dt, phases[0])
    q_rest, phase_rest = _eased_in(q[k:], phases, way.dt, limits)
    return StreamTrajectory.from_samples(np.vstack([lead.q, q_rest[1:]]), (*lead.phase, *phase_rest[1:]), way.dt)


def _eased_in(
    q: FloatArray, phase: tuple[str, ...], dt: float, limits: JointLimits
) -> tuple[FloatArray, tuple[str, ...]]:
    """The path of `q` from rest, resampled on its spline: its clock runs at a rate rising from 0 to 1 as
    (1 - cos) / 2 over a ramp long enough that the extra acceleration and jerk keep within `EASE_SHARE` of the
    limits."""
    if len(q) < 2:
        return q, phase
    speed = np.max(np.abs(np.diff(q, axis=0)), axis=0) / dt
    acceleration = EASE_SHARE * np.asarray(limits.max_acceleration)
    jerk = EASE_SHARE * np.asarray(limits.max_jerk)
    ramp = max(dt, float(np.max(np.pi * speed / (2 * acceleration))), float(np.max(np.pi * np.sqrt(speed / 2 / jerk))))
    end = (len(q) - 1) * dt
    t = np.arange(0.0, end + ramp, dt)
    clock = np.where(t < ramp, (t - ramp / np.pi * np.sin(np.pi * t / ramp)) / 2, t - ramp / 2)
    clock = np.append(clock[clock < end], end)
    path = CubicSpline(np.arange(len(q)) * dt, q, axis=0)(clock)
    path[-1] = q[-1]
    source = np.minimum((clock / dt + 1e-9).astype(int), len(q) - 1)
    return path, tuple(phase[i] for i in source)


def _format(point: Point) -> str:
    return "(" + ", ".join(f"{v:+.3f}" for v in point) + ")"
