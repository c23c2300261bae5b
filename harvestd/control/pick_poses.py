"""IK around one pick: the configurations on the approach line that stay on the pick configuration's branch
(the controller follows straight lines there), their conditioning and eq. 5's score, the arm's clearance
at them, and the place pose."""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
from numpy.typing import ArrayLike, NDArray

from harvestd.config import Config
from harvestd.control.collision import RobotCapsules, StemObstacles
from harvestd.control.kinematics import ArmKinematics
from harvestd.control.ops_types import OpsParams, Phase, PickCandidate, Waypoint
from harvestd.control.rejections import Filter, Reason, Rejection
from harvestd.control.transforms import approach_poses, as_point

FloatArray = NDArray[np.float64]

ALTERNATIVE_YAW_GAP = math.radians(7.5)  # a fallback in the chosen pick's sub-space turns at least this far from it
_ALTERNATIVES = 3  # picks in other sub-spaces (or at other yaws) kept for the rollout to fall back on
_DISTINCT_POSTURE = 0.35  # rad: candidates nearer than this in every joint (same sub-space, way up) are one posture
_PLACE_YAWS = np.radians(np.arange(-180.0, 180.0, 15.0))  # candidate approach yaws at the place point
_PLACE_TRIED = 3  # reachable place yaws nearest the outward direction that get a full IK
_BRANCH_STEP = 1.5  # rad: a waypoint's configuration this near the pick's is on its IK branch
_SINGULAR_AT_ZERO = [2]  # q3 = 0: the stretched elbow (the wrist's, q5 = 0, is crossed: see on_branch)
_LINE_STEP = 0.1  # m between the entry (exit) distances tried when the furthest is off the branch
_BRANCH_END_TOLERANCE = 0.01  # m: where the branch ends along the approach line, found to within this


class PickPoses:
    """The IK queries of one planner (`OpsPlanner` owns one); place poses are cached per place point."""

    def __init__(self, config: Config, kinematics: ArmKinematics, capsules: RobotCapsules, params: OpsParams) -> None:
        self.config = config
        self.kinematics = kinematics
        self.capsules = capsules
        self.params = params
        self._place_cache: dict[tuple[float, float, float], FloatArray] = {}

    def joint_waypoint(self, name: str, phase: Phase, q: FloatArray, held: bool, stop: bool) -> Waypoint:
        """A waypoint reached in joint space, at configuration q."""
        T = self.kinematics.fk(q)
        return Waypoint(name, phase, as_point(T[:3, 3]), _yaw_of(T), held, stop, tuple(q.tolist()), bool(T[2, 1] > 0))

    def within_margin(self, q: FloatArray) -> FloatArray:
        """The configurations (n, 6) at least `joint_margin` inside every joint limit (the controller may
        not drive a joint further toward a limit it is near)."""
        m = self.params.joint_margin
        inside = np.all((q >= self.kinematics.lower + m) & (q <= self.kinematics.upper - m), axis=1)
        return q[inside]

    def on_line(
        self,
        start: FloatArray,
        theta: float,
        y_up: bool,
        direction: FloatArray,
        q_ref: FloatArray,
        shortest: float,
        longest: float,
    ) -> Iterator[tuple[FloatArray, FloatArray]]:
        """Points out along the horizontal `direction` from `start`, from `shortest` to `longest` in steps of
        `_LINE_STEP`, whose configuration (the gripper at yaw `theta`) is on q_ref's branch and well
        conditioned, with that configuration. Where the branch ends between two steps (a wrist joint at its
        limit, often), its last point (to within `_BRANCH_END_TOLERANCE`) comes too: the furthest out,
        whose moves in joint space are the easiest."""

        def on_line(distance: float) -> tuple[FloatArray, FloatArray] | None:
            point = start + distance * direction
            q = self.on_branch(point, theta, y_up, q_ref)
            return (point, q) if q is not None and self.conditioned(q[None])[0] else None

        count = max(1, math.ceil((longest - shortest) / _LINE_STEP))
        distances = np.linspace(shortest, max(shortest, longest), count + 1)
        points = start + distances[:, None] * direction
        on_grid = self.on_branch_batch(points, theta, y_up, q_ref)  # one IK pass for the whole grid
        conditioned = iter(self.conditioned(np.array([q for q in on_grid if q is not None]).reshape(-1, 6)).tolist())
        grid = [(p, q) if q is not None and next(conditioned) else None for p, q in zip(points, on_grid, strict=True)]
        last = None  # the distance of the last point found on the branch
        for distance, found in zip(distances.tolist(), grid, strict=True):
            if found is not None:
                last = float(distance)
                yield found
                continue
            if last is None:
                continue
            inside, outside, end = last, distance, None
            while outside - inside > _BRANCH_END_TOLERANCE:
                middle = 0.5 * (inside + outside)
                probe = on_line(middle)
                if probe is None:
                    outside = middle
                else:
                    inside, end = middle, probe
            if end is not None:
                yield end
            last = None

    def conditioned(self, q: FloatArray) -> NDArray[np.bool_]:
        """Per configuration (n, 6): far enough from singularities for the controller's straight moves, the
        5-DOF task's manipulability at least the controller's `singular_threshold` (no damping needed)."""
        frames = self.kinematics.frame_poses_batch(q)
        return task_manipulability(frames, self.kinematics.tool_length) >= self.config.controller.singular_threshold

    def on_branch(self, point: FloatArray, theta: float, y_up: bool, q_ref: FloatArray) -> FloatArray | None:
        """The IK solution at the horizontal pose at `point` nearest `q_ref`, if it is on q_ref's branch: no
        joint more than `_BRANCH_STEP` away, and the elbow (q3) on the same side of its singularity at
        zero. The wrist singularity (q5 = 0) lies across many approaches of this arm and the controller's
        damped least squares crosses it, so only the ends' conditioning (`conditioned`) is asked."""
        return self.on_branch_batch(np.asarray(point, dtype=float)[None], theta, y_up, q_ref)[0]

    def on_branch_batch(
        self, points: FloatArray, theta: float, y_up: bool, q_ref: FloatArray
    ) -> list[FloatArray | None]:
        """`on_branch` of every point (n, 3), by one IK pass."""
        found: list[FloatArray | None] = []
        for solutions in self.kinematics.ik_batch(approach_poses(points, theta, y_up), q_ref):
            within = self.within_margin(solutions)
            found.append(within[0] if len(within) and self._same_branch(within[0], q_ref) else None)
        return found

    def _same_branch(self, q: FloatArray, q_ref: FloatArray) -> bool:
        return float(np.max(np.abs(q - q_ref))) <= _BRANCH_STEP and bool(
            np.all(np.sign(q[_SINGULAR_AT_ZERO]) == np.sign(q_ref[_SINGULAR_AT_ZERO]))
        )

    def scores(self, q_init: FloatArray, q: FloatArray) -> FloatArray:
        """Eq. 5 for configurations (n, 6): short joint motion and good manipulability."""
        distance = np.maximum(np.linalg.norm(q - q_init, axis=-1), 1e-6)
        frames = self.kinematics.frame_poses_batch(q.reshape(-1, 6))
        scores: FloatArray = self.params.mu1 / distance + self.params.mu2 * manipulability(
            frames, self.kinematics.tool_length
        )
        return scores

    def back_distance(self, pick: FloatArray, directions: FloatArray, minimum: float) -> FloatArray:
        """How far out along horizontal `directions` (n, 2) (b(theta) for the entry) the entry or exit
        waypoint lies: at least `minimum`, and further until the line comes within `transfer_radius` of the
        base's z axis (or as near as it comes), up to `max_transfer_distance`. The free-space moves in joint
        space then begin and end well in front of the row, where the camera's crop knows nothing of the
        stems."""
        p = self.params
        b = np.asarray(directions, dtype=float).reshape(-1, 2)
        along = b @ pick[:2]  # s at which the line is nearest the axis is -along
        across2 = float(pick[:2] @ pick[:2]) - along**2
        reach = np.sqrt(np.maximum(p.transfer_radius**2 - across2, 0.0))
        nearest = np.maximum(-along, 0.0)
        s = np.where(across2 <= p.transfer_radius**2, np.maximum(nearest - reach, 0.0), nearest)
        return np.clip(s, minimum, max(minimum, p.max_transfer_distance))

    def arm_clear_holding(self, q: FloatArray, obstacles: StemObstacles) -> bool:
        """The arm's capsules (not the gripper's or the truss's, which W_C's sweeps judge) clear at q."""
        frames = self.kinematics.frame_poses(q)
        needed = self.params.arm_clearance
        return bool(self.capsules.clearances(frames, obstacles, True, needed)[:4].min() >= needed)

    def arm_clear(self, candidate: PickCandidate, obstacles: StemObstacles) -> bool:
        frames = self.kinematics.frame_poses(np.array(candidate.q))
        needed = self.params.arm_clearance
        return bool(self.capsules.clearances(frames, obstacles, False, needed).min() >= needed)

    def unplaceable(self, place: FloatArray) -> Rejection | None:
        if len(self.place_solutions(as_point(place))):
            return None
        detail = f"the place point {np.round(place, 3).tolist()} has no reachable horizontal pose"
        return Rejection(Filter.PLACE, Reason.PLACE_UNREACHABLE, detail)

    def place_configuration(self, place: FloatArray, q_pick: FloatArray) -> FloatArray:
        """The best-scoring (eq. 5, from q_pick) horizontal-approach pose at the place point (which has some)."""
        solutions = self.place_solutions(as_point(place))
        best: FloatArray = solutions[int(np.argmax(self.scores(q_pick, solutions)))]
        return best

    def place_solutions(self, place: tuple[float, float, float]) -> FloatArray:
        """IK solutions (n, 6) of the horizontal poses at the place point, at the reachable yaws nearest the
        outward direction: the paper's fixed place pose T_p, computed once per place point."""
        if place in self._place_cache:
            return self._place_cache[place]
        point = np.array(place)
        poses = approach_poses(point, _PLACE_YAWS)
        reachable = _PLACE_YAWS[self.kinematics.reachable(poses)]
        outward = math.atan2(point[0], -point[1])
        order = np.argsort(np.abs((reachable - outward + math.pi) % (2 * math.pi) - math.pi))
        ups = (False, True) if self.params.either_way_up else (False,)
        solutions = [
            self.kinematics.ik(approach_poses(point, float(t), up))
            for t in reachable[order[:_PLACE_TRIED]]
            for up in ups
        ]
        self._place_cache[place] = np.concatenate([*solutions, np.zeros((0, 6))])
        return self._place_cache[place]

    def alternatives(
        self, chosen: PickCandidate, lower: list[PickCandidate], clear: set[int], obstacles: StemObstacles
    ) -> tuple[PickCandidate, ...]:
        """Up to `_ALTERNATIVES` picks for the rollout to fall back on, by score: the best of each other
        feasible sub-space, then other yaws (at least `ALTERNATIVE_YAW_GAP` from the chosen one) of any
        sub-space whose arm is clear at the pick pose."""
        others = [c for c in lower if id(c) in clear]
        for c in lower:
            if len(others) >= _ALTERNATIVES:
                break
            if (
                id(c) not in clear
                and abs(c.theta - chosen.theta) >= ALTERNATIVE_YAW_GAP
                and self.arm_clear(c, obstacles)
            ):
                others.append(c)
        return tuple(others[:_ALTERNATIVES])

    def clear_ones(
        self, ranked: list[PickCandidate], clear: set[int], obstacles: StemObstacles, count: int
    ) -> list[PickCandidate]:
        """The first `count` of `ranked` whose arm is clear of the stems at the pick pose (`clear`: known to
        be), checked a batch at a time, each in another posture than those before it (a joint
        `_DISTINCT_POSTURE` apart, or the other way up, or another sub-space): the moves of a posture next
        to one that has none are as blocked."""
        found: list[PickCandidate] = []
        needed = self.params.arm_clearance
        for start in range(0, len(ranked), count):
            batch = ranked[start : start + count]
            frames = self.kinematics.frame_poses_batch(np.array([c.q for c in batch]))
            free = self.capsules.clearances(frames, obstacles, False, needed).min(axis=1) >= needed
            for c, ok in zip(batch, free, strict=True):
                if (ok or id(c) in clear) and not any(_same_posture(c, f) for f in found):
                    found.append(c)
            if len(found) >= count:
                break
        return found[:count]

    def clear_per_sub_space(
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
            clear = self.capsules.clearances(frames, obstacles, False, self.params.arm_clearance).min(axis=1)
            for c, free in zip(group, clear >= self.params.arm_clearance, strict=True):
                queue = pending[c.sub_space]
                queue.pop(0)
                if free or not queue:
                    verdict[c.sub_space] = c if free else None
                    del pending[c.sub_space]
        return verdict


def manipulability(frames: ArrayLike, tool_length: float) -> FloatArray:
    """sqrt(det(J J^T)) = |det J| of the TCP's geometric Jacobian, from DH frame poses (..., 7, 4, 4)."""
    volume: FloatArray = np.abs(np.linalg.det(_jacobian_columns(frames, tool_length)))
    return volume


def task_manipulability(frames: ArrayLike, tool_length: float) -> FloatArray:
    """sqrt(det(J_d J_d^T)) of the 5-DOF pick task (the TCP position and the two tilts: the Jacobian's first
    five rows), from DH frame poses (..., 7, 4, 4)."""
    columns = _jacobian_columns(frames, tool_length)[..., :5]  # J_d^T: (..., 6, 5)
    gram = np.swapaxes(columns, -1, -2) @ columns
    volume: FloatArray = np.sqrt(np.maximum(np.linalg.det(gram), 0.0))
    return volume


def _jacobian_columns(frames: ArrayLike, tool_length: float) -> FloatArray:
    """The TCP's geometric Jacobian, transposed: (..., 6 joints, 6 rows [linear; angular]).

    Joint i turns about z of DH frame i, whose origin lies on its axis, so J's column i is
    `[z_i × (p_tcp - o_i); z_i]`.
    """
    T = np.asarray(frames, dtype=float)
    z = T[..., 1:, :3, 2]  # (..., 6, 3)
    origin = T[..., 1:, :3, 3]
    tcp = T[..., 6, :3, 3] + tool_length * T[..., 6, :3, 2]
    linear = np.cross(z, tcp[..., None, :] - origin)
    return np.concatenate((linear, z), axis=-1)


def _yaw_of(T: FloatArray) -> float:
    """The approach yaw of a pose whose tool z is horizontal."""
    a = T[:3, 2]
    return math.atan2(a[0], -a[1])


def _same_posture(a: PickCandidate, b: PickCandidate) -> bool:
    return (
        a.y_up == b.y_up
        and a.sub_space == b.sub_space
        and float(np.max(np.abs(np.subtract(a.q, b.q)))) < _DISTINCT_POSTURE
    )
