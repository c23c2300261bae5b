"""The OPS planner (section 1.2-1.3 and the waypoints of section 2): from stems to a pick pose and a path.

Steps, each a typed value:

1. Sub-spaces (eq. 4, `subspaces.divide`): the free approach yaws at the pick height between the
   stems' blocked intervals, within `planner.yaw_range_deg`.
2. Yaw samples every `planner.yaw_step_deg` in each sub-space.
3. `W_C`: a sub-space is removed when for none of its yaws the held truss has a way out: lifted by
   the least of 0, `lift_step`, ... `max_lift` (when stems converge below, as in the paper's Fig. 8)
   and withdrawn `exit_distance` along -a(theta), the truss keeps `d2` from every stem tube (or the
   clearance it hangs at, if less) and the gripper keeps `arm_clearance` (`subspaces.Sweeps`).
4. `W_U`: of the yaws left, a sub-space is removed when for none of them the gripper enters along
   the approach axis (keeping `arm_clearance`, and its tip `d1` at the entry waypoint), the
   closed-form IK has a solution within the joint limits at
   the pick pose and at every waypoint, and the arm at the pick pose (gripper, wrist, forearm) is clear
   of the stems.
5. Eq. 5: every IK solution of every surviving yaw is scored
   `s = mu1 / ||q_init - q|| + mu2 sqrt(det(J J^T))`; the best is q*, `T_d = fk(q*)` (eq. 6).
6. Waypoints: entry (`entry_distance` back along the approach axis), pick, lift (if any), exit
   (`exit_distance` back, at the lift height), and the place pose: the TCP at `place_point`, the
   approach axis horizontal at the reachable yaw that scores best against q* (eq. 5 again).

When no sub-space is feasible, the plan says which filter removed each one.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum

import numpy as np
from numpy.typing import ArrayLike, NDArray

from harvestd.config import Config
from harvestd.control.collision import RobotCapsules, StemObstacles
from harvestd.control.kinematics import ArmKinematics
from harvestd.control.subspaces import (
    ExitCheck,
    SweepGeometry,
    Sweeps,
    body_direction,
    divide,
    stem_bearings,
    yaw_samples,
)
from harvestd.control.transforms import approach_pose
from harvestd.vision.environment import EnvironmentModel, build_environment_model
from harvestd.vision.stems import StemCurve

FloatArray = NDArray[np.float64]

_PLACE_YAWS = np.radians(np.arange(-180.0, 180.0, 15.0))  # candidate approach yaws at the place point
_PLACE_TRIED = 3  # reachable place yaws nearest the outward direction that get a full IK
_ALTERNATIVES = 3  # picks in other sub-spaces kept for the rollout to fall back on


class Phase(StrEnum):
    APPROACH = "approach"
    CUT = "cut"
    RETRACT = "retract"
    PLACE = "place"


@dataclass(frozen=True)
class Waypoint:
    """A TCP target: position, approach yaw (tool z horizontal, tool y down), and how to pass it."""

    name: str  # entry, pick, lift, exit, place
    phase: Phase
    position: tuple[float, float, float]
    theta: float
    holding_truss: bool
    stop: bool  # come to rest there (pick, place) rather than pass through


@dataclass(frozen=True)
class SubSpace:
    """One sub-space of eq. 4 and what the filters made of it."""

    index: int
    theta_range: tuple[float, float]
    bounding_stems: tuple[int | None, int | None]
    yaws: tuple[float, ...]  # the sampled yaws
    rejection: str | None  # "W_C: ..." or "W_U: ...", None when it is in W_D

    @property
    def feasible(self) -> bool:
        return self.rejection is None


@dataclass(frozen=True)
class PickCandidate:
    """A scored pick configuration (eq. 5) with its way out."""

    sub_space: int
    theta: float
    lift: float
    q: tuple[float, ...]
    score: float


@dataclass(frozen=True)
class OpsPlan:
    ok: bool
    reason: str | None
    pick_point: tuple[float, float, float]
    q_init: tuple[float, ...]
    stems: tuple[StemCurve, ...]
    sub_spaces: tuple[SubSpace, ...]
    chosen: PickCandidate | None
    alternatives: tuple[PickCandidate, ...]  # the best picks of the other feasible sub-spaces, by score
    T_pick: FloatArray | None  # T_d = fk(q*)
    q_place: tuple[float, ...] | None
    waypoints: tuple[Waypoint, ...]
    plan_time_s: float
    environment: EnvironmentModel | None = None

    @property
    def nodes(self) -> int:
        """Waypoints of the OPS path, q_init included (the paper's 'path nodes')."""
        return 1 + len(self.waypoints) if self.ok else 0

    def sub_space(self, index: int) -> SubSpace:
        return next(s for s in self.sub_spaces if s.index == index)


@dataclass(frozen=True)
class OpsParams:
    yaw_range: tuple[float, float]
    yaw_step: float
    mu1: float
    mu2: float
    lifts: tuple[float, ...]
    place_point: tuple[float, float, float]
    arm_clearance: float  # wrist and forearm at the pick pose keep this from the stems
    sweep: SweepGeometry

    @classmethod
    def from_config(cls, config: Config) -> OpsParams:
        p, tool = config.planner, config.tool
        lifts = np.arange(0.0, p.max_lift + 1e-9, p.lift_step) if p.lift_step > 0 else np.zeros(1)
        return cls(
            yaw_range=(math.radians(p.yaw_range_deg[0]), math.radians(p.yaw_range_deg[1])),
            yaw_step=math.radians(p.yaw_step_deg),
            mu1=p.mu1,
            mu2=p.mu2,
            lifts=tuple(float(h) for h in lifts),
            place_point=(p.place_point[0], p.place_point[1], p.place_point[2]),
            arm_clearance=p.arm_clearance,
            sweep=SweepGeometry(
                tool_length=tool.length,
                gripper_radius=tool.radius,
                truss_radius=tool.truss_radius,
                truss_top=tool.truss_top,
                truss_bottom=tool.truss_bottom,
                entry_distance=p.entry_distance,
                exit_distance=p.exit_distance,
                d1=p.d1,
                d2=p.d2,
                gripper_clearance=p.arm_clearance,
            ),
        )


class OpsPlanner:
    """The OPS method for one arm and configuration; `plan` is a pure function of its inputs."""

    def __init__(self, config: Config, kinematics: ArmKinematics | None = None) -> None:
        self.config = config
        self.kinematics = kinematics or ArmKinematics.from_config(config)
        self.params = OpsParams.from_config(config)
        self.capsules = RobotCapsules.from_tool_config(config.tool)
        self._place_cache: dict[tuple[float, float, float], FloatArray] = {}

    def plan(
        self,
        cloud: ArrayLike,
        pick_point: ArrayLike,
        q_init: ArrayLike,
        place_point: ArrayLike | None = None,
    ) -> OpsPlan:
        """Cloud -> environment model -> sub-spaces -> pose -> waypoints, timed as `plan_time_s`."""
        start = time.perf_counter()
        environment = build_environment_model(
            cloud, pick_point, self.config.environment, self.config.camera.base_from_camera_xyz
        )
        plan = self._plan(environment.stems, pick_point, q_init, place_point)
        return _replace(plan, plan_time_s=time.perf_counter() - start, environment=environment)

    def plan_with_stems(
        self,
        stems: Sequence[StemCurve],
        pick_point: ArrayLike,
        q_init: ArrayLike,
        place_point: ArrayLike | None = None,
    ) -> OpsPlan:
        """The same from a known stem model (e.g. the greenhouse's ground truth)."""
        start = time.perf_counter()
        plan = self._plan(tuple(stems), pick_point, q_init, place_point)
        return _replace(plan, plan_time_s=time.perf_counter() - start)

    # The method

    def _plan(
        self, stems: tuple[StemCurve, ...], pick_point: ArrayLike, q_init: ArrayLike, place_point: ArrayLike | None
    ) -> OpsPlan:
        p = self.params
        pick = np.asarray(pick_point, dtype=float)
        q0 = np.asarray(q_init, dtype=float)
        place = np.asarray(p.place_point if place_point is None else place_point, dtype=float)

        def refuse(reason: str, sub_spaces: tuple[SubSpace, ...] = ()) -> OpsPlan:
            return OpsPlan(
                ok=False,
                reason=reason,
                pick_point=_vec3(pick),
                q_init=tuple(q0.tolist()),
                stems=stems,
                sub_spaces=sub_spaces,
                chosen=None,
                alternatives=(),
                T_pick=None,
                q_place=None,
                waypoints=(),
                plan_time_s=0.0,
            )

        bearings = stem_bearings(stems, pick, p.sweep.gripper_radius)
        blocking = [b for b in bearings if b.half_width >= math.pi]
        if blocking:
            b = blocking[0]
            return refuse(
                f"no sub-space: stem {b.stem} passes {b.distance * 1000:.0f} mm from the pick point, "
                f"within the gripper's reach of it ({(stems[b.stem].radius + p.sweep.gripper_radius) * 1000:.0f} mm)"
            )
        sectors = divide(bearings, p.yaw_range)
        if not sectors:
            return refuse("no sub-space: the stems block every approach yaw in planner.yaw_range_deg")

        samples = [yaw_samples(s, p.yaw_step) for s in sectors]
        yaws = np.concatenate(samples)
        owner = np.concatenate([np.full(len(y), i) for i, y in enumerate(samples)])
        sweeps = Sweeps(stems, pick, p.sweep, p.lifts)
        exits = sweeps.exits(yaws)
        entry, entry_tip = sweeps.entry_clearance(yaws)
        has_exit = ~np.isnan(exits.lift)
        enters = (entry >= p.sweep.gripper_clearance) & (entry_tip >= p.sweep.d1)
        reachable = self._reachable_waypoints(pick, yaws, np.nan_to_num(exits.lift))

        survivors = np.flatnonzero(has_exit & enters & reachable)
        solutions = [self.kinematics.ik(approach_pose(pick, float(yaws[j])), q0) for j in survivors]
        which = np.concatenate([np.full(len(q), j) for j, q in zip(survivors, solutions, strict=True)] + [[]])
        q_all = np.concatenate([*solutions, np.zeros((0, 6))])
        scores = self._scores(q0, q_all)
        candidates = [
            PickCandidate(int(owner[j]), float(yaws[j]), float(exits.lift[j]), tuple(q.tolist()), float(score))
            for j, q, score in zip(which.astype(int), q_all, scores, strict=True)
        ]
        verdict = self._clear_per_sub_space(candidates, StemObstacles(stems))
        best = sorted((c for c in verdict.values() if c is not None), key=lambda c: -c.score)
        chosen = best[0] if best else None

        sub_spaces = []
        for i, (sector, yaw) in enumerate(zip(sectors, samples, strict=True)):
            rejection = self._rejection(
                owner == i, has_exit, enters, reachable, exits, entry, verdict.get(i) is not None
            )
            sub_spaces.append(
                SubSpace(
                    index=i,
                    theta_range=(sector.lo, sector.hi),
                    bounding_stems=(sector.left_stem, sector.right_stem),
                    yaws=tuple(float(t) for t in yaw),
                    rejection=rejection,
                )
            )
        sub_spaces_t = tuple(sub_spaces)
        if chosen is None:
            return refuse(_no_feasible_reason(sub_spaces_t), sub_spaces_t)

        q_pick = np.array(chosen.q)
        q_place = self._place_configuration(place, q_pick)
        if q_place is None:
            return refuse(
                f"the place point {np.round(place, 3).tolist()} has no reachable horizontal pose", sub_spaces_t
            )
        place_yaw = _yaw_of(self.kinematics.fk(q_place))
        return OpsPlan(
            ok=True,
            reason=None,
            pick_point=_vec3(pick),
            q_init=tuple(q0.tolist()),
            stems=stems,
            sub_spaces=sub_spaces_t,
            chosen=chosen,
            alternatives=tuple(best[1 : 1 + _ALTERNATIVES]),
            T_pick=self.kinematics.fk(q_pick),
            q_place=tuple(q_place.tolist()),
            waypoints=self.waypoints(pick, chosen.theta, chosen.lift, place, place_yaw),
            plan_time_s=0.0,
        )

    def waypoints(
        self, pick: FloatArray, theta: float, lift: float, place: FloatArray, place_yaw: float
    ) -> tuple[Waypoint, ...]:
        """Entry, pick, lift (if any), exit and place for a pick at yaw `theta`."""
        g = self.params.sweep
        back = body_direction(theta)
        raised = pick + np.array([0.0, 0.0, lift])
        points = [
            Waypoint("entry", Phase.APPROACH, _vec3(pick + g.entry_distance * back), theta, False, False),
            Waypoint("pick", Phase.APPROACH, _vec3(pick), theta, False, True),
        ]
        if lift > 0.0:
            points.append(Waypoint("lift", Phase.RETRACT, _vec3(raised), theta, True, False))
        points.append(Waypoint("exit", Phase.RETRACT, _vec3(raised + g.exit_distance * back), theta, True, False))
        points.append(Waypoint("place", Phase.PLACE, _vec3(place), place_yaw, True, True))
        return tuple(points)

    def _scores(self, q_init: FloatArray, q: FloatArray) -> FloatArray:
        """Eq. 5 for configurations (n, 6): short joint motion and good manipulability."""
        distance = np.maximum(np.linalg.norm(q - q_init, axis=-1), 1e-6)
        frames = self.kinematics.frame_poses_batch(q.reshape(-1, 6))
        return self.params.mu1 / distance + self.params.mu2 * manipulability(frames, self.kinematics.tool_length)

    def _reachable_waypoints(self, pick: FloatArray, yaws: FloatArray, lifts: FloatArray) -> NDArray[np.bool_]:
        """Per yaw: IK solutions exist at the pick pose, the entry, the lift point and the exit."""
        if not len(yaws):
            return np.zeros(0, dtype=bool)
        g = self.params.sweep
        back = body_direction(yaws)  # (n, 3)
        raised = pick + lifts[:, None] * np.array([0.0, 0.0, 1.0])
        points = np.stack(
            (
                np.broadcast_to(pick, back.shape),
                pick + g.entry_distance * back,
                raised,
                raised + g.exit_distance * back,
            ),
            1,
        )
        poses = approach_poses(points, np.broadcast_to(yaws[:, None], points.shape[:2]))
        return self.kinematics.reachable(poses).all(axis=1)

    def _clear_per_sub_space(
        self, candidates: list[PickCandidate], obstacles: StemObstacles
    ) -> dict[int, PickCandidate | None]:
        """Per sub-space with candidates: its best one whose arm is clear of the stems at the pick pose, or None.

        The arm is checked for each sub-space's candidates in score order, one batch per round, so
        usually each sub-space costs one check.
        """
        pending: dict[int, list[PickCandidate]] = {}
        for c in sorted(candidates, key=lambda c: -c.score):
            pending.setdefault(c.sub_space, []).append(c)
        verdict: dict[int, PickCandidate | None] = {}
        while pending:
            group = [queue[0] for queue in pending.values()]
            frames = self.kinematics.frame_poses_batch(np.array([c.q for c in group]))
            clear = self.capsules.clearances(frames, obstacles, holding_truss=False).min(axis=1)
            for c, free in zip(group, clear >= self.params.arm_clearance, strict=True):
                queue = pending[c.sub_space]
                queue.pop(0)
                if free or not queue:
                    verdict[c.sub_space] = c if free else None
                    del pending[c.sub_space]
        return verdict

    def _rejection(
        self,
        mine: NDArray[np.bool_],
        has_exit: NDArray[np.bool_],
        enters: NDArray[np.bool_],
        reachable: NDArray[np.bool_],
        exits: ExitCheck,
        entry: FloatArray,
        arm_clear: bool,
    ) -> str | None:
        """Why a sub-space is not in W_D (the first filter, in the paper's order, that removes it)."""
        g = self.params.sweep
        if not (mine & has_exit).any():
            if exits.start_clearance <= 0.0:
                return (
                    f"W_C: the truss as it hangs at the pick point already overlaps a stem "
                    f"({exits.start_clearance * 1000:.0f} mm)"
                )
            best = float(np.max(exits.truss_clearance[mine]))
            lifted = f", lifted up to {max(self.params.lifts) * 1000:.0f} mm" if max(self.params.lifts) > 0 else ""
            return (
                f"W_C: no way out for the truss{lifted}: it comes within {best * 1000:.0f} mm of a stem, "
                f"needs {exits.required * 1000:.0f} mm"
            )
        if not (mine & has_exit & enters).any():
            best = float(np.max(entry[mine & has_exit]))
            return (
                f"W_U: the gripper cannot enter: its clearance on the way in is at best {best * 1000:.0f} mm "
                f"(needs {g.gripper_clearance * 1000:.0f} mm, and d1 = {g.d1 * 1000:.0f} mm at the entry waypoint)"
            )
        if not (mine & has_exit & enters & reachable).any():
            return "W_U: no IK solution within the joint limits at the pick pose and waypoints for any yaw"
        if not arm_clear:
            return "W_U: the arm would touch a stem at every reachable pick pose"
        return None

    def _place_configuration(self, place: FloatArray, q_pick: FloatArray) -> FloatArray | None:
        """The best-scoring (eq. 5, from q_pick) horizontal-approach pose at the place point."""
        solutions = self._place_solutions(_vec3(place))
        if not len(solutions):
            return None
        return solutions[int(np.argmax(self._scores(q_pick, solutions)))]

    def _place_solutions(self, place: tuple[float, float, float]) -> FloatArray:
        """IK solutions (n, 6) of the horizontal poses at the place point, at the reachable yaws nearest the
        outward direction: the paper's fixed place pose T_p, computed once per place point."""
        if place in self._place_cache:
            return self._place_cache[place]
        point = np.array(place)
        poses = approach_poses(np.broadcast_to(point, (len(_PLACE_YAWS), 3)), _PLACE_YAWS)
        reachable = _PLACE_YAWS[self.kinematics.reachable(poses)]
        outward = math.atan2(point[0], -point[1])
        order = np.argsort(np.abs((reachable - outward + math.pi) % (2 * math.pi) - math.pi))
        solutions = [self.kinematics.ik(approach_pose(point, float(t))) for t in reachable[order[:_PLACE_TRIED]]]
        self._place_cache[place] = np.concatenate([*solutions, np.zeros((0, 6))])
        return self._place_cache[place]


def approach_poses(points: ArrayLike, theta: ArrayLike) -> FloatArray:
    """Pick poses (..., 4, 4) at `points` (..., 3) and yaws (...): tool z = a(theta), tool y = down, x = y × z."""
    p = np.asarray(points, dtype=float)
    t = np.asarray(theta, dtype=float)
    s, c = np.sin(t), np.cos(t)
    T = np.zeros((*p.shape[:-1], 4, 4))
    T[..., 0, 0], T[..., 1, 0] = -c, -s  # x = y × z
    T[..., 2, 1] = -1.0  # y: down
    T[..., 0, 2], T[..., 1, 2] = s, -c  # z: the approach axis
    T[..., :3, 3] = p
    T[..., 3, 3] = 1.0
    return T


def manipulability(frames: ArrayLike, tool_length: float) -> FloatArray:
    """sqrt(det(J J^T)) = |det J| of the TCP's geometric Jacobian, from DH frame poses (..., 7, 4, 4).

    Joint i turns about z of DH frame i, whose origin lies on its axis, so J's column i is
    `[z_i × (p_tcp - o_i); z_i]`.
    """
    T = np.asarray(frames, dtype=float)
    z = T[..., 1:, :3, 2]  # (..., 6, 3)
    origin = T[..., 1:, :3, 3]
    tcp = T[..., 6, :3, 3] + tool_length * T[..., 6, :3, 2]
    linear = np.cross(z, tcp[..., None, :] - origin)
    J = np.concatenate((linear, z), axis=-1)  # (..., 6 columns, 6 rows)
    return np.abs(np.linalg.det(J))


def _no_feasible_reason(sub_spaces: tuple[SubSpace, ...]) -> str:
    parts = "; ".join(
        f"sub-space {s.index} [{math.degrees(s.theta_range[0]):.0f}, {math.degrees(s.theta_range[1]):.0f}] deg: "
        f"{s.rejection}"
        for s in sub_spaces
    )
    return f"no feasible sub-space ({parts})"


def _yaw_of(T: FloatArray) -> float:
    """The approach yaw of a pose whose tool z is horizontal."""
    a = T[:3, 2]
    return math.atan2(a[0], -a[1])


def _vec3(v: ArrayLike) -> tuple[float, float, float]:
    a = np.asarray(v, dtype=float)
    return (float(a[0]), float(a[1]), float(a[2]))


def _replace(plan: OpsPlan, **changes: object) -> OpsPlan:
    return dataclasses.replace(plan, **changes)  # type: ignore[arg-type]
