"""One joint-space query through OMPL: the building block of the sampling-based baselines.

The configuration space is `RealVectorStateSpace(6)` bounded by the joint limits. Configurations
and straight motions are checked by a `SweptCheck` (certified from clearances, vectorised, so that
no stem slips between two checked configurations) installed as OMPL's motion validator.

Each planner stops at its first solution (RRT-Connect by nature; AORRTC through an exact-solution
termination condition; PRM* through an unreachable cost threshold); the asymptotically optimal
ones (AORRTC, PRM*) then keep improving it for `optimize_s`. The result is shortened by OMPL's
`PathSimplifier`. OMPL seeds each sampler from one process-wide seed that can be set only before
anything samples (`seed_process`), which is why every query runs in a fresh worker process.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Literal, TypeGuard

import numpy as np
import ompl.base as ob
import ompl.geometric as og
import ompl.util as ou
from numpy.typing import ArrayLike, NDArray

from harvestd.control.swept_check import SweptCheck

FloatArray = NDArray[np.float64]

BaselineName = Literal["rrtconnect", "aorrtc", "prmstar"]
BASELINES: tuple[BaselineName, ...] = ("rrtconnect", "aorrtc", "prmstar")
_PRM_GOALS = 3  # goals PRM* is tried on, one at a time


def is_baseline(name: str) -> TypeGuard[BaselineName]:
    """`name` is one of the OMPL baselines."""
    return name in BASELINES


def seed_process(seed: int) -> None:
    """Seed OMPL's sampling once per process, before any planner exists; silence its logging."""
    ou.setLogLevel(ou.LOG_NONE)  # failures come back as reasons; AORRTC logs a false error on straight paths
    ou.RNG.setSeed(int(seed))


class _SweptMotionValidator(ob.MotionValidator):  # type: ignore[misc]  # OMPL's bindings carry no types
    """OMPL's motion check through `SweptCheck`: certified, vectorised, once per motion."""

    def __init__(self, si: ob.SpaceInformation, check: SweptCheck) -> None:
        super().__init__(si)
        self._check = check
        self.valid_motions = 0

    def checkMotion(self, s1: ob.State, s2: ob.State) -> bool:
        ok = self._check.motion_is_free(_to_array(s1), _to_array(s2))
        self.valid_motions += ok
        return ok


@dataclass(frozen=True)
class LegResult:
    """One query's outcome: the simplified via points from start to a goal, or why there are none."""

    path: FloatArray | None  # (n, 6), path[0] = start, path[-1] = the goal reached
    nodes: int  # vertices the planner built (AORRTC: motions it accepted into its trees)
    solve_time_s: float  # OMPL's search and the simplification
    reason: str | None = None

    @property
    def ok(self) -> bool:
        return self.path is not None


def plan_leg(
    planner: BaselineName,
    q_start: ArrayLike,
    q_goals: ArrayLike,
    check: SweptCheck,
    lower: ArrayLike,
    upper: ArrayLike,
    timeout_s: float,
    optimize_s: float,
    simplify_s: float,
) -> LegResult:
    """Plan one collision-free joint-space path with OMPL's `planner` from `q_start` to any of `q_goals` (k, 6)."""
    started = time.perf_counter()
    start_q = np.asarray(q_start, dtype=float)
    goals_q = np.asarray(q_goals, dtype=float).reshape(-1, 6)
    if not bool(check.is_free(start_q)[0]):
        return LegResult(None, 0, time.perf_counter() - started, "the start configuration collides")
    goals_q = goals_q[check.is_free(goals_q)]
    if not len(goals_q):
        return LegResult(None, 0, time.perf_counter() - started, "every goal configuration collides")
    if planner == "prmstar" and len(goals_q) > 1:
        # OMPL 2.0.1's PRM* never returns with several goal states: one goal at a time, nearest first.
        nodes = 0
        for goal_q in goals_q[np.argsort(np.abs(goals_q - start_q).max(axis=1))][:_PRM_GOALS]:
            leg = plan_leg(planner, start_q, goal_q, check, lower, upper, timeout_s, optimize_s, simplify_s)
            nodes += leg.nodes
            if leg.ok:
                return dataclasses.replace(leg, nodes=nodes, solve_time_s=time.perf_counter() - started)
        return LegResult(None, nodes, time.perf_counter() - started, "no path within the time limit")
    space = ob.RealVectorStateSpace(6)
    bounds = ob.RealVectorBounds(6)
    for j, (lo, hi) in enumerate(zip(np.asarray(lower, float), np.asarray(upper, float), strict=True)):
        bounds.setLow(j, float(lo))
        bounds.setHigh(j, float(hi))
    space.setBounds(bounds)
    si = ob.SpaceInformation(space)
    si.setStateValidityChecker(lambda state: bool(check.is_free(_to_array(state))[0]))
    validator = _SweptMotionValidator(si, check)
    si.setMotionValidator(validator)
    si.setup()
    pdef = ob.ProblemDefinition(si)
    pdef.addStartState(_to_state(space, start_q))
    goal = ob.GoalStates(si)
    for q in goals_q:
        goal.addState(_to_state(space, q))
    pdef.setGoal(goal)
    objective = ob.PathLengthOptimizationObjective(si)
    objective.setCostThreshold(ob.Cost(math.inf))  # any solution satisfies it: stop at the first
    pdef.setOptimizationObjective(objective)
    search = _make_planner(planner, si)
    search.setProblemDefinition(pdef)
    search.setup()

    first = ob.timedPlannerTerminationCondition(timeout_s)
    if planner == "aorrtc":  # it ignores the threshold and improves until told to stop
        first = ob.plannerOrTerminationCondition(first, ob.exactSolnPlannerTerminationCondition(pdef))
    search.solve(first)
    if not pdef.hasExactSolution():
        return LegResult(
            None, _node_count(search, si, validator), time.perf_counter() - started, "no path within the time limit"
        )
    if optimize_s > 0.0 and planner != "rrtconnect":
        objective.setCostThreshold(ob.Cost(0.0))  # never satisfied: improve for the whole budget
        search.solve(ob.timedPlannerTerminationCondition(optimize_s))
    nodes = _node_count(search, si, validator)
    path = pdef.getSolutionPath()
    _shorten(si, path, simplify_s)
    via = np.array([_to_array(path.getState(k)) for k in range(path.getStateCount())])
    reached = goals_q[np.argmin(np.abs(goals_q - via[-1]).max(axis=1))]
    via[0], via[-1] = start_q, reached  # exactly, not as float round-trips through OMPL
    return LegResult(_drop_repeats(via), nodes, time.perf_counter() - started)


def _shorten(si: ob.SpaceInformation, path: og.PathGeometric, budget_s: float) -> None:
    """Shortcut the path within the budget: OMPL's vertex reduction and partial shortcuts, no B-spline
    smoothing (its many extra states would each become a via point; the timing blends corners instead)."""
    simplifier = og.PathSimplifier(si)
    deadline = time.perf_counter() + budget_s
    simplifier.reduceVertices(path)
    simplifier.collapseCloseVertices(path)
    while time.perf_counter() < deadline:
        length = path.length()
        simplifier.partialShortcutPath(path)
        simplifier.reduceVertices(path)
        if path.length() > length - 1e-6:
            break


def _make_planner(name: BaselineName, si: ob.SpaceInformation) -> ob.Planner:
    if name == "rrtconnect":
        return og.RRTConnect(si)
    if name == "aorrtc":
        return og.AORRTC(si)
    if name == "prmstar":
        return og.PRMstar(si)
    raise ValueError(f"unknown baseline planner {name!r}; expected one of {', '.join(BASELINES)}")


def _node_count(search: ob.Planner, si: ob.SpaceInformation, validator: _SweptMotionValidator) -> int:
    """The planner data's vertices; AORRTC exports none, so its accepted motions stand in."""
    data = ob.PlannerData(si)
    search.getPlannerData(data)
    return int(data.numVertices()) or validator.valid_motions


def _drop_repeats(via: FloatArray) -> FloatArray:
    """Without consecutive duplicates; start and goal stay."""
    kept = [via[0]]
    for q in via[1:-1]:
        if np.linalg.norm(q - kept[-1]) > 1e-9:
            kept.append(q)
    if len(kept) > 1 and np.linalg.norm(via[-1] - kept[-1]) <= 1e-9:
        kept.pop()
    kept.append(via[-1])
    return np.array(kept)


def _to_state(space: ob.RealVectorStateSpace, q: FloatArray) -> ob.State:
    state = space.allocState()
    for j in range(6):
        state[j] = float(q[j])
    return state


def _to_array(state: ob.State) -> FloatArray:
    return np.array([state[j] for j in range(6)])
