"""OPS's free space in joint space: which straight moves between configurations keep the arm (and the
held truss) clear, and the searches that route round blocked ones.

Free means: clear of the modelled stems over the camera's crop box by `arm_clearance`, between the
checked samples too (certified from the joints' lever arms); in front of the row's front line
(`planner.row_front_y`) beyond the box, where the model knows nothing, or inside the volume the arm
filled at the start; and above the floor. Checked moves are cached per stem model, and a search spends
a `MoveBudget` counted in move checks, so that a plan does not depend on how busy the machine is.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import weakref
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from enum import IntEnum
from typing import TypeVar

import numpy as np
from numpy.typing import NDArray

from harvestd.config import Config
from harvestd.control.collision import RobotCapsules, StemObstacles, closest_points_segments
from harvestd.control.joint_routes import lattice_route, sampled_route
from harvestd.control.kinematics import ArmKinematics
from harvestd.control.swept_check import certify, lever_arms
from harvestd.vision.point_cloud import CropBox

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
MoveCheck = Callable[[FloatArray, FloatArray], bool]
_Option = TypeVar("_Option")

_TRANSFER_STEP = 0.05  # rad: samples of a joint-space move checked against the row's front
_MOVE_CHECKS = 800  # free-space moves a plan checks at most before it stops searching round blocked ones
_DEEP_OPTIONS = 3  # entries (exits) of a candidate the searches past the straight one are tried on
_CERTIFY_STEP = 0.002  # m of sweep below which a step between free samples is taken as free
_CERTIFY_EXACT = 0.05  # m: clearances up to this above the needed one are computed exactly (they certify steps)
_START_SLACK = 0.001  # m: the start's own volume is free to this much beyond its capsules' surfaces


class Search(IntEnum):
    """The searches for a free joint-space move, cheapest first (`FreeSpace.transfer`)."""

    STRAIGHT = 0
    GROUPED = 1
    LATTICE = 2
    SAMPLED = 3


class OutOfMoves(Exception):
    """A search's budget of move checks is spent."""


@dataclass
class MoveBudget:
    """Move checks a search may still make: effort counted in work, so that a plan does not depend on how
    busy the machine is."""

    moves: int

    def spend(self) -> None:
        if self.moves <= 0:
            raise OutOfMoves
        self.moves -= 1


@dataclass(frozen=True)
class Surroundings:
    """What the free-space moves keep clear of: the modelled stems over the camera's crop box (by
    `clearance`), the row's front (`wall`) beyond it."""

    obstacles: StemObstacles
    wall: float
    box: CropBox
    clearance: float
    floor_z: float
    start: tuple[FloatArray, FloatArray, FloatArray] | None = None  # the start's capsules: ends (M, 3) and radii


def behind_the_row_known(a: FloatArray, b: FloatArray, radius: FloatArray, scene: Surroundings) -> BoolArray:
    """Per capsule (axis ends a, b (..., M, 3), radii (M,)): its part behind the row's front lies over the
    crop box, or inside the volume the arm filled at the start (`scene.start`), or there is none. The
    part is the stretch of the axis whose discs reach behind the front (y at most `wall` + radius, an
    interval of the segment), grown by the radius. Over the box when its plan-view bounding box, cut at
    the front, is; inside the start's volume when both its ends lie within one start capsule's radius
    less its own of that capsule's axis (a capsule is convex)."""
    limit = scene.wall + radius
    dy = b[..., 1] - a[..., 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        crossing = (limit - a[..., 1]) / dy
    rising, falling = dy > 0.0, dy < 0.0
    t0 = np.where(falling, np.maximum(crossing, 0.0), 0.0)
    t1 = np.where(rising, np.minimum(crossing, 1.0), 1.0)
    level = ~rising & ~falling
    behind = np.where(level, a[..., 1] <= limit, t0 <= t1)
    p0 = a + np.where(level, 0.0, t0)[..., None] * (b - a)
    p1 = a + np.where(level, 1.0, t1)[..., None] * (b - a)
    lo = np.minimum(p0, p1) - radius[:, None]
    hi = np.maximum(p0, p1) + radius[:, None]
    hi[..., 1] = np.minimum(hi[..., 1], scene.wall)
    box_lo, box_hi = scene.box.lo[:2], scene.box.hi[:2]
    known: BoolArray = ~behind | np.all((lo[..., :2] >= box_lo) & (hi[..., :2] <= box_hi), axis=-1)
    if scene.start is not None and not known.all():
        starts, ends, start_radii = scene.start
        d0, _, _ = closest_points_segments(p0[..., None, :], p0[..., None, :], starts, ends)  # (..., M, M0)
        d1, _, _ = closest_points_segments(p1[..., None, :], p1[..., None, :], starts, ends)
        room = start_radii + _START_SLACK - radius[:, None]
        known |= np.any((d0 <= room) & (d1 <= room), axis=-1)
    return known


class FreeSpace:
    """The free-space test and the move searches for one arm and configuration (`OpsPlanner` owns one)."""

    def __init__(self, config: Config, kinematics: ArmKinematics, capsules: RobotCapsules) -> None:
        self.config = config
        self.kinematics = kinematics
        self.capsules = capsules
        levers = lever_arms(kinematics.dh.a, kinematics.dh.d, config.tool.length)
        self._levers, self._levers_held = levers, levers + config.tool.truss_bottom
        self._margin = math.radians(config.planner.joint_margin_deg)
        # Free-space moves already checked, per stem model (one per plan; the pick point comes with it).
        self._checked_moves: weakref.WeakKeyDictionary[
            StemObstacles, dict[tuple[bytes, bytes, bool, float, bool], bool]
        ] = weakref.WeakKeyDictionary()

    def around(self, pick: FloatArray, obstacles: StemObstacles) -> Surroundings:
        """What the moves of a pick at `pick` keep clear of: the stem model over the crop box around it, the
        row's front (`row_front_y`, a fact of the cart's place beside the row: the box sees only the stems
        around the pick point) and the floor."""
        p = self.config.planner
        box = CropBox.around(pick, self.config.environment)
        return Surroundings(obstacles, p.row_front_y, box, p.arm_clearance, p.floor_z)

    def from_start(self, scene: Surroundings, q_init: FloatArray) -> Surroundings:
        """`scene` for the moves from `q_init`: the volume the arm fills there is free, behind the row's front
        too, and they may come as near the modelled stems as half the start's clearance."""
        frames = self.kinematics.frame_poses(q_init)
        a, b = self.capsules.segments(frames, False)
        clearance = float(self.capsules.clearances(frames, scene.obstacles, False).min())
        start = (a, b, self.capsules.radii(False))
        return dataclasses.replace(scene, clearance=min(scene.clearance, max(0.0, 0.5 * clearance)), start=start)

    def move_check(self, holding_truss: bool, scene: Surroundings, budget: MoveBudget | None) -> MoveCheck:
        """`is_free` for moves in `scene`, cached per stem model, each new check spending one of `budget`."""
        checked = self._checked_moves.setdefault(scene.obstacles, {})

        def free(x: FloatArray, y: FloatArray) -> bool:
            key = (x.tobytes(), y.tobytes(), holding_truss, scene.clearance, scene.start is not None)
            if key not in checked:
                if budget is not None:
                    budget.spend()
                checked[key] = self.is_free(x, y, holding_truss, scene)
            return checked[key]

        return free

    def transfer(
        self,
        q_a: FloatArray,
        q_b: FloatArray,
        holding_truss: bool,
        scene: Surroundings,
        turn_last: bool,
        search: Search | None = None,
        budget: MoveBudget | None = None,
    ) -> list[FloatArray] | None:
        """Via configurations (possibly none) of a free joint-space move from q_a to q_b (`is_free`) found by
        one search (all of them, cheapest first, when `search` is None), or None (`OutOfMoves` once
        `budget` is spent):

        - `Search.STRAIGHT`: the straight move, if it is free;
        - `Search.GROUPED`: in pieces that move groups of joints one after the other: the base joint on
          its own last (q_b's posture first, at q_a's base angle; `turn_last`) or first, then orders of
          the base, the shoulder and elbow, and the wrist;
        - `Search.LATTICE`: the shortest free route of single group moves through the arm tucked up
          (`joint_routes.lattice_route`);
        - `Search.SAMPLED`: a route of moves of several joints at once (`joint_routes.sampled_route`),
          where the arm must pull in as it turns.

        The plan's move checks are shared (cached per stem model); after `_MOVE_CHECKS` of them only the
        straight and grouped searches still run: the plan has searched long enough, its other candidates' moves are as
        likely blocked."""
        checked = self._checked_moves.setdefault(scene.obstacles, {})
        free = self.move_check(holding_truss, scene, budget)

        route: list[FloatArray] | None
        for level in Search if search is None else (search,):
            if level is Search.STRAIGHT:
                route = [] if free(q_a, q_b) else None
            elif level is Search.GROUPED:
                route = grouped_route(q_a, q_b, free, turn_last)
            elif len(checked) >= _MOVE_CHECKS and budget is None:
                return None
            elif level is Search.LATTICE:
                route = lattice_route(q_a, q_b, free)
            else:
                m = self._margin
                route = sampled_route(q_a, q_b, free, self.kinematics.lower + m, self.kinematics.upper - m)
            if route is not None:
                return route
        return None

    def is_free(self, q_a: FloatArray, q_b: FloatArray, holding_truss: bool, scene: Surroundings) -> bool:
        """The straight joint-space move, sampled every `_TRANSFER_STEP`, is free: every capsule stays where
        the stems are known, and keeps `arm_clearance` (`scene.clearance`) from the modelled ones, between
        the samples too (`_certified`). Known, in plan view (the
        stems are near vertical): in front of the row (y above `scene.wall`), and behind it over the
        camera's crop box, whose stems the model has. So the part of a capsule behind the row's front
        must lie over the box, or inside the volume the arm filled at the start (`behind_the_row_known`).
        A capsule may then leave the box towards the base where the box ends less than its radius in front
        of the row (it used to be held inside: each capsule end had to be over the box or a whole radius
        in front of the row), and may not reach
        past the box's sides behind the row (which ends over the box used to)."""
        count = max(2, math.ceil(float(np.max(np.abs(q_b - q_a))) / _TRANSFER_STEP) + 1)
        q = q_a + np.linspace(0.0, 1.0, count)[:, None] * (q_b - q_a)
        frames = self.kinematics.frame_poses_batch(q)
        a, b = self.capsules.segments(frames, holding_truss)
        r = self.capsules.radii(holding_truss)
        if not np.all(behind_the_row_known(a, b, r, scene)):
            return False
        if float(np.min(np.minimum(a[..., 2], b[..., 2]) - r)) - scene.floor_z < scene.clearance:
            return False
        lo, hi = np.minimum(a[..., :2], b[..., :2]) - r[:, None], np.maximum(a[..., :2], b[..., :2]) + r[:, None]
        box_lo, box_hi = scene.box.lo[:2], scene.box.hi[:2]
        near = np.any(np.all((hi > box_lo) & (lo < box_hi), axis=-1), axis=1)  # a capsule's bounding box meets it
        if not near.any() or not len(scene.obstacles):
            return True
        needed = scene.clearance
        clear = np.full(len(q), np.inf)
        exact = needed + _CERTIFY_EXACT
        clear[near] = self.capsules.clearances(frames[near], scene.obstacles, holding_truss, exact).min(axis=1)
        if clear.min() < needed:
            return False
        return self._certified(q, clear, holding_truss, scene.obstacles, needed)

    def _certified(
        self, q: FloatArray, clear: FloatArray, holding_truss: bool, obstacles: StemObstacles, needed: float
    ) -> bool:
        """Between samples `q` (n, 6) whose clearances `clear` keep `needed`, the straight moves keep it too
        (`swept_check.certify`, from the joints' lever arms), down to steps of `_CERTIFY_STEP` of sweep."""

        def clearance(x: FloatArray) -> FloatArray:
            frames = self.kinematics.frame_poses_batch(x)
            per_capsule = self.capsules.clearances(frames, obstacles, holding_truss, needed + _CERTIFY_EXACT)
            nearest: FloatArray = per_capsule.min(axis=1)
            return nearest

        levers = self._levers_held if holding_truss else self._levers
        ends = (q[:-1], q[1:], clear[:-1], clear[1:])
        return bool(certify(*ends, clearance, levers, needed, _CERTIFY_STEP, all_or_none=True).all())


def grouped_route(
    q_a: FloatArray, q_b: FloatArray, free: Callable[[FloatArray, FloatArray], bool], turn_last: bool
) -> list[FloatArray] | None:
    """Vias of the first free order of group moves."""
    base, arm, wrist = (0,), (1, 2), (3, 4, 5)
    two = [(arm + wrist, base), (base, arm + wrist)] if turn_last else [(base, arm + wrist), (arm + wrist, base)]
    for order in [*two, (wrist, arm, base), (arm, wrist, base), (base, wrist, arm), (base, arm, wrist)]:
        points, q = [q_a], q_a.copy()
        for group in order:
            q = q.copy()
            q[list(group)] = q_b[list(group)]
            points.append(q)
        if all(free(x, y) for x, y in itertools.pairwise(points)):
            return points[1:-1]
    return None


def first_routed(
    options: Iterable[_Option], route: Callable[[_Option, Search], list[FloatArray] | None], deepest: Search
) -> tuple[_Option, list[FloatArray]] | None:
    """The first of `options` (in their order of preference) with a route by the cheapest search, up to
    `deepest`, that finds one for any of them, and that route: a further entry with a direct move is
    taken before a nearer one that needs the lattice. The options are drawn as the direct search needs
    them."""
    drawn: list[_Option] = []
    for option in options:
        drawn.append(option)
        vias = route(option, Search.STRAIGHT)
        if vias is not None:
            return option, vias
    # The deeper searches only for the nearest two and the furthest (the most tucked): the others lie between.
    deep = drawn if len(drawn) <= _DEEP_OPTIONS else [*drawn[: _DEEP_OPTIONS - 1], drawn[-1]]
    for search in (s for s in Search if Search.STRAIGHT < s <= deepest):
        for option in deep:
            vias = route(option, search)
            if vias is not None:
                return option, vias
    return None
