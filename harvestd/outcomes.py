"""How each truss ends, which targets are worth another try, and the harvest's summary.

A truss is known by its 3-D pick point: perceptions of the same truss agree to a few millimetres, so a
detection within `MATCH_RADIUS_M` of a remembered point is that truss. Each attempt ends with an
`Outcome`; a refusal by the planner (unreachable, no feasible sub-space) is final at once, a failed
attempt (cut failed, fault) is tried again up to `harvest.max_retries` times. A truss whose outcome is
final is remembered and never attempted again, so the daemon does not loop on a truss it cannot pick.
A cut truss is off its plant whatever happens next: it ends picked (released over the bin) or held (still
in the gripper when the daemon stopped), never as a failed attempt to try again.

Pure bookkeeping, no I/O.
"""

from __future__ import annotations

import enum
import statistics
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

MATCH_RADIUS_M = 0.02

Point = tuple[float, float, float]


class Outcome(enum.StrEnum):
    PICKED = "picked"
    NO_TARGET = "no target"
    UNREACHABLE = "unreachable"
    NO_FEASIBLE_SUBSPACE = "no feasible sub-space"
    CUT_FAILED = "cut failed"
    FAULT = "fault"
    HELD = "held"  # cut, and still in the gripper when the daemon stopped

    @property
    def retryable(self) -> bool:
        """Worth another attempt: the same plan may well work the second time."""
        return self in (Outcome.CUT_FAILED, Outcome.FAULT)


@dataclass(frozen=True)
class TrussResult:
    """A truss's final outcome (what `pick` publishes and the daemon prints)."""

    number: int  # 1, 2, ... in the order trusses were finished
    point: Point | None  # None for a truss found in the gripper at start-up
    outcome: Outcome
    attempts: int
    cycle_time_s: float | None  # perceiving to release, summed over the attempts that moved
    plan_time_s: float | None  # of the last plan
    reason: str | None = None  # why it was not picked; for a pick, why no look confirmed it
    planned_ahead: bool = False  # the last plan was made while the arm carried the truss before
    phases: tuple[tuple[str, float], ...] = ()  # where the last attempt's cycle time went: (step, seconds)

    @property
    def ok(self) -> bool:
        return self.outcome is Outcome.PICKED

    def line(self) -> str:
        """`truss 3: picked in 5.4 s (plan 12 ms) [perceive 0.3, plan 0.0, approach 2.1, ...]` or
        `truss 4: unreachable (W_U: no IK solution ...)`."""
        if self.ok:
            unseen = f"; {self.reason}" if self.reason else ""
            return f"truss {self.number}: picked{self._timing()}{unseen}"
        after = f" after {self.attempts} attempts" if self.attempts > 1 else ""
        why = f" ({self.reason})" if self.reason else ""
        return f"truss {self.number}: {self.outcome}{after}{why}"

    def _timing(self) -> str:
        if self.cycle_time_s is None:
            return ""
        plan = _ms(self.plan_time_s) + (" ahead" if self.planned_ahead else "")
        steps = ", ".join(f"{step} {seconds:.1f}" for step, seconds in self.phases)
        where = f" [{steps}]" if steps else ""
        return f" in {self.cycle_time_s:.1f} s (plan {plan}){where}"


def _ms(seconds: float | None) -> str:
    return "-" if seconds is None else f"{seconds * 1000:.0f} ms"


@dataclass
class _Entry:
    point: Point
    attempts: int = 0
    cycle_time_s: float = 0.0
    final: TrussResult | None = None


@dataclass
class TargetBook:
    """Every truss attempted so far: attempts, accumulated cycle time, final outcome."""

    max_retries: int
    match_radius_m: float = MATCH_RADIUS_M
    _entries: list[_Entry] = field(default_factory=list)
    results: list[TrussResult] = field(default_factory=list)

    def find(self, point: Sequence[float]) -> _Entry | None:
        p = np.asarray(point, dtype=float)
        best: _Entry | None = None
        best_distance = self.match_radius_m
        for entry in self._entries:
            distance = float(np.linalg.norm(np.asarray(entry.point) - p))
            if distance <= best_distance:
                best, best_distance = entry, distance
        return best

    def is_closed(self, point: Sequence[float]) -> bool:
        """True for a truss with a final outcome (refused, failed its retries, picked)."""
        entry = self.find(point)
        return entry is not None and entry.final is not None

    def attempts(self, point: Sequence[float]) -> int:
        entry = self.find(point)
        return 0 if entry is None else entry.attempts

    def open_targets(self, points: Iterable[Sequence[float]]) -> list[int]:
        """Indices of `points` not yet closed, in the given order (best first, as perception ranks them)."""
        return [i for i, point in enumerate(points) if not self.is_closed(point)]

    def last_chance(self, point: Sequence[float]) -> bool:
        """The next attempt at `point` is its last one."""
        return self.attempts(point) >= self.max_retries

    def record(
        self,
        point: Sequence[float],
        outcome: Outcome,
        *,
        cycle_time_s: float | None = None,
        plan_time_s: float | None = None,
        planned_ahead: bool = False,
        reason: str | None = None,
        phases: tuple[tuple[str, float], ...] = (),
    ) -> TrussResult | None:
        """One attempt's outcome; returns the truss's final result when this one settles it, else None."""
        entry = self.find(point)
        if entry is None:
            entry = _Entry(_point(point))
            self._entries.append(entry)
        if entry.final is not None:
            raise ValueError(f"truss at {entry.point} already ended: {entry.final.outcome}")
        entry.attempts += 1
        entry.cycle_time_s += cycle_time_s or 0.0
        if outcome.retryable and entry.attempts <= self.max_retries:
            return None
        result = TrussResult(
            number=len(self.results) + 1,
            point=entry.point,
            outcome=outcome,
            attempts=entry.attempts,
            cycle_time_s=entry.cycle_time_s if entry.cycle_time_s > 0 else None,
            plan_time_s=plan_time_s,
            reason=reason,
            planned_ahead=planned_ahead,
            phases=phases,
        )
        entry.final = result
        self.results.append(result)
        return result

    def record_unlocated(self, outcome: Outcome, reason: str) -> TrussResult:
        """The final outcome of a truss whose pick point is not known (found in the gripper at start-up): it is
        no target, so no perception can match it."""
        result = TrussResult(len(self.results) + 1, None, outcome, 1, None, None, reason)
        self.results.append(result)
        return result


def _point(values: Sequence[float]) -> Point:
    x, y, z = (float(v) for v in values)
    return x, y, z


@dataclass(frozen=True)
class Summary:
    picked: int
    attempted: int
    median_cycle_time_s: float | None
    faults: int
    fault_reasons: tuple[str, ...] = ()  # of the faults held, in order
    notes: tuple[str, ...] = ()  # what else went wrong without stopping the harvest (e.g. the recording)

    @classmethod
    def of(
        cls,
        results: Sequence[TrussResult],
        faults: int,
        fault_reasons: Sequence[str] = (),
        notes: Sequence[str] = (),
    ) -> Summary:
        cycles = [r.cycle_time_s for r in results if r.ok and r.cycle_time_s is not None]
        return cls(
            picked=sum(r.ok for r in results),
            attempted=len(results),
            median_cycle_time_s=statistics.median(cycles) if cycles else None,
            faults=faults,
            fault_reasons=tuple(fault_reasons),
            notes=tuple(notes),
        )

    def line(self) -> str:
        """`summary: picked 2 / 3 attempted, median cycle time 5.8 s, faults 1 (no_reply: ...); recording ...`."""
        median = "-" if self.median_cycle_time_s is None else f"{self.median_cycle_time_s:.1f} s"
        reasons = f" ({'; '.join(self.fault_reasons)})" if self.fault_reasons else ""
        notes = "".join(f"; {note}" for note in self.notes)
        return (
            f"summary: picked {self.picked} / {self.attempted} attempted, median cycle time {median}, "
            f"faults {self.faults}{reasons}{notes}"
        )
