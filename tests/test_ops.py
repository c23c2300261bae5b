"""The OPS planner on hand-made scenes: sub-spaces (eq. 4), W_C and W_U, eq. 5-6, waypoints."""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest
from stem_scenes import stem

from harvestd.config import Config
from harvestd.control.collision import StemObstacles, clearance
from harvestd.control.free_space import Search, Surroundings, behind_the_row_known
from harvestd.control.joint_routes import lattice_route, sampled_route
from harvestd.control.ops import OpsPlanner
from harvestd.control.ops_types import PlanSearch
from harvestd.control.pick_poses import manipulability, task_manipulability
from harvestd.control.rejections import Filter, Reason, Rejection
from harvestd.control.subspaces import Sweeps, body_direction, divide, stem_bearings, yaw_samples
from harvestd.control.transforms import approach_pose, approach_poses
from harvestd.vision.point_cloud import CropBox
from sim_drivers.greenhouse import pick_scene

CONFIG = Config()
PICK = np.array([0.0, -0.55, 0.25])
Q_INIT = np.radians(CONFIG.arm.home_deg)
R = 0.008 + CONFIG.tool.radius  # eq. 4's r: stem plus gripper radius
YAW_RANGE = (math.radians(-60.0), math.radians(60.0))  # a range short of a whole turn, for eq. 4's sectors


@pytest.fixture(scope="module")
def planner() -> OpsPlanner:
    return OpsPlanner(CONFIG)


def at_bearing(pick: np.ndarray, bearing_deg: float, distance: float, **kwargs: object):
    """A stem whose axis crosses the pick height `distance` from the pick point, at `bearing_deg` (eq. 4's phi)."""
    phi = math.radians(bearing_deg)
    return stem(pick[0] - distance * math.sin(phi), pick[1] + distance * math.cos(phi), z=pick[2], **kwargs)


def test_eq4_one_stem_in_front_splits_the_yaws_in_two():
    s = at_bearing(PICK, 0.0, 0.12)
    [b] = stem_bearings([s], PICK, CONFIG.tool.radius)
    assert b.bearing == pytest.approx(0.0, abs=1e-12)
    assert b.distance == pytest.approx(0.12)
    assert b.half_width == pytest.approx(math.asin(R / 0.12))
    sectors = divide([b], YAW_RANGE)
    assert [(x.lo, x.hi) for x in sectors] == [
        pytest.approx((YAW_RANGE[0], -math.asin(R / 0.12))),
        pytest.approx((math.asin(R / 0.12), YAW_RANGE[1])),
    ]
    assert [(x.left_stem, x.right_stem) for x in sectors] == [(None, 0), (0, None)]


def test_eq4_two_stems_give_three_sub_spaces_between_their_bearings():
    stems = [at_bearing(PICK, -30.0, 0.12), at_bearing(PICK, 30.0, 0.15, radius=0.005)]
    sectors = divide(stem_bearings(stems, PICK, CONFIG.tool.radius), YAW_RANGE)
    w0, w1 = math.asin(R / 0.12), math.asin((0.005 + CONFIG.tool.radius) / 0.15)
    expected = [
        (YAW_RANGE[0], math.radians(-30) - w0),
        (math.radians(-30) + w0, math.radians(30) - w1),
        (math.radians(30) + w1, YAW_RANGE[1]),
    ]
    assert [(x.lo, x.hi) for x in sectors] == [pytest.approx(e) for e in expected]
    assert [(x.left_stem, x.right_stem) for x in sectors] == [(None, 0), (0, 1), (1, None)]
    middle = yaw_samples(sectors[1], math.radians(5.0))
    assert np.allclose(np.diff(middle), math.radians(5.0)) and middle.min() > sectors[1].lo
    assert np.allclose(np.round(np.degrees(middle) / 5.0), np.degrees(middle) / 5.0)  # on the 5 degree grid


def test_all_round_the_sectors_either_side_of_half_a_turn_are_one():
    s = at_bearing(PICK, 0.0, 0.12)
    bearings = stem_bearings([s], PICK, CONFIG.tool.radius)
    [sector] = divide(bearings, (-math.pi, math.pi))
    half = math.asin(R / 0.12)
    assert (sector.lo, sector.hi) == pytest.approx((half - 2.0 * math.pi, -half))  # across -pi
    assert (sector.left_stem, sector.right_stem) == (0, 0)
    samples = yaw_samples(sector, math.radians(5.0))
    assert np.all(samples > half - 2.0 * math.pi) and np.all(samples < -half)
    lo, hi = math.degrees(half) - 360.0, -math.degrees(half)
    assert len(samples) == math.floor(hi / 5.0) - math.ceil(lo / 5.0) + 1  # every 5 degrees strictly inside


def test_a_stem_nearer_than_the_gripper_blocks_everything(planner):
    plan = planner.plan_with_stems([at_bearing(PICK, 40.0, 0.03)], PICK, Q_INIT)
    assert not plan.ok and "no sub-space" in plan.reason and plan.sub_spaces == ()


def test_a_stem_straight_ahead_behind_the_pick_point_blocks_no_yaw(planner):
    plan = planner.plan_with_stems([at_bearing(PICK, 180.0, 0.09)], PICK, Q_INIT)
    assert plan.ok, plan.reason
    half = math.asin(R / 0.09)
    assert len(plan.sub_spaces) == 1 and plan.sub_spaces[0].theta_range == pytest.approx(
        (-math.pi + half, math.pi - half)
    )


def test_a_stem_straight_ahead_in_front_of_the_pick_point_turns_the_approach_aside(planner):
    plan = planner.plan_with_stems([at_bearing(PICK, 0.0, 0.12)], PICK, Q_INIT)
    assert plan.ok, plan.reason
    assert [s.bounding_stems for s in plan.sub_spaces] == [(0, 0)]  # all round but the stem's blocked yaws
    assert abs(math.remainder(plan.chosen.theta, 2.0 * math.pi)) > math.asin(R / 0.12)
    # eq. 6: T_d = fk(q*) is the pick pose: at the pick point, approach axis horizontal along a(theta)
    T = plan.T_pick
    assert np.allclose(T[:3, 3], PICK, atol=1e-9)
    assert np.allclose(T[:3, :3], approach_pose(PICK, plan.chosen.theta, plan.chosen.y_up)[:3, :3], atol=1e-9)


def test_a_narrow_gap_the_truss_cannot_leave_through_is_refused_by_w_c(planner):
    # The gripper (60 mm) fits between the two stems, the truss (120 mm) does not.
    stems = [stem(-0.06, -0.50, z=0.25), stem(0.06, -0.50, z=0.25)]
    plan = planner.plan_with_stems(stems, PICK, Q_INIT)
    assert not plan.ok
    [gap] = [s for s in plan.sub_spaces if s.bounding_stems == (1, 0)]  # between them; (0, 1) is behind them
    assert gap.rejection is not None and (gap.rejection.filter, gap.rejection.reason) == (Filter.W_C, Reason.NO_WAY_OUT)
    assert str(gap.rejection).startswith("W_C: no way out for the truss")
    assert "W_C" in plan.reason


def test_w_c_tells_a_gripper_that_blocks_the_way_out_from_a_truss_that_does(planner):
    # A stem beyond the truss's way out but within the gripper's reach behind it: the truss passes, the gripper
    # does not. Between the narrow gap's stems the truss itself is stuck, whatever the gripper does.
    g, out = planner.params.sweep, 0.2
    behind = PICK[:2] + (out + 0.6 * g.tool_length) * body_direction(np.array([0.0]))[0, :2]
    gripper_blocked = Sweeps([stem(*behind, z=0.25)], PICK, g, (0.0,)).exits(np.array([0.0]), np.array([out]))
    assert np.isnan(gripper_blocked.lift[0]) and gripper_blocked.truss_clearance[0] >= gripper_blocked.required
    assert -g.tool_length < gripper_blocked.gripper_margin[0] < 0.0
    gap = [stem(-0.06, -0.50, z=0.25), stem(0.06, -0.50, z=0.25)]
    truss_blocked = Sweeps(gap, PICK, g, (0.0,)).exits(np.array([0.0]), np.array([out]))
    assert truss_blocked.truss_clearance[0] < truss_blocked.required
    assert truss_blocked.gripper_margin[0] == -np.inf


def converging(lean: float) -> list:
    """Two stems in front of the pick point, 220 mm apart at its height, closing in below by `lean` per metre."""
    pick = np.array([0.12, -0.52, 0.25])
    return [
        stem(pick[0] - 0.11, pick[1] + 0.08, z=0.25, lean=(-lean, 0.0)),
        stem(pick[0] + 0.11, pick[1] + 0.08, z=0.25, lean=(lean, 0.0)),
        stem(pick[0] - 0.2, pick[1] + 0.03),
        stem(pick[0] + 0.2, pick[1] + 0.03),
    ]


def test_converging_stems_need_the_lift_parallel_ones_do_not():
    planner = OpsPlanner(CONFIG)
    pick = np.array([0.12, -0.52, 0.25])
    lifted = planner.plan_with_stems(converging(0.4), pick, Q_INIT)
    assert lifted.ok, lifted.reason
    assert lifted.chosen.lift > 0.0
    names = [w.name for w in lifted.waypoints]
    assert names[names.index("pick") + 1] == "lift"
    lift = lifted.waypoints[names.index("lift")]
    assert lift.position == pytest.approx(tuple(pick + np.array([0.0, 0.0, lifted.chosen.lift])))
    exit_ = lifted.waypoints[names.index("exit")]
    assert exit_.position[2] == pytest.approx(pick[2] + lifted.chosen.lift) and exit_.holding_truss
    # Straight through the gap at yaw 0: no lift frees it below 0.15 m, where the stems are apart enough.
    sweeps = Sweeps(converging(0.4), pick, planner.params.sweep, planner.params.lifts)
    check = sweeps.exits(np.array([0.0]), np.array([0.3]))
    assert check.lift[0] == pytest.approx(0.15)
    parallel = planner.plan_with_stems(converging(0.0), pick, Q_INIT)
    assert parallel.ok and parallel.chosen.lift == 0.0
    assert "lift" not in [w.name for w in parallel.waypoints]


def test_an_unreachable_pick_point_is_refused_by_w_u(planner):
    far = np.array([0.0, -1.5, 0.3])
    plan = planner.plan_with_stems([], far, Q_INIT)
    assert not plan.ok
    assert "W_U: no IK solution" in plan.reason
    assert all(s.rejection is not None and s.rejection.reason is Reason.NO_IK_AT_PICK for s in plan.sub_spaces)


def test_eq5_picks_the_best_scoring_configuration(planner):
    plan = planner.plan_with_stems([], PICK, Q_INIT)
    assert plan.ok
    kin = planner.kinematics
    q_star = np.array(plan.chosen.q)
    expected = CONFIG.planner.mu1 / np.linalg.norm(Q_INIT - q_star) + CONFIG.planner.mu2 * kin.manipulability(q_star)
    assert plan.chosen.score == pytest.approx(expected)
    place = np.array(CONFIG.planner.place_point)
    better = []
    for theta, up in itertools.product(plan.sub_spaces[0].yaws, (False, True)):
        for q in kin.ik(approach_pose(PICK, theta, up), Q_INIT):
            score = CONFIG.planner.mu1 / np.linalg.norm(Q_INIT - q) + CONFIG.planner.mu2 * kin.manipulability(q)
            if score > plan.chosen.score + 1e-9:
                better.append((theta, up, q))
    # The chosen pick's moves are straight; every better-scoring pick has none as cheap (a reachable,
    # same-branch path with straight free-space moves).
    assert "transfer" not in [w.name for w in plan.waypoints]
    for theta, up, q in better:
        candidate = dataclasses.replace(plan.chosen, theta=theta, q=tuple(q), lift=0.0, y_up=up, exit_direction=None)
        found = planner.path(PICK, candidate, Q_INIT, place, StemObstacles([]), Search.STRAIGHT)
        assert isinstance(found, Rejection) and found.filter is Filter.PATH


def test_batch_helpers_match_the_kinematics(planner):
    kin = planner.kinematics
    q = np.random.default_rng(0).normal(0.0, 1.0, (6, 6))
    assert np.allclose(manipulability(kin.frame_poses_batch(q), kin.tool_length), [kin.manipulability(x) for x in q])
    task = [math.sqrt(max(np.linalg.det(kin.jacobian(x)[:5] @ kin.jacobian(x)[:5].T), 0.0)) for x in q]
    assert np.allclose(task_manipulability(kin.frame_poses_batch(q), kin.tool_length), task)
    points = np.random.default_rng(1).normal(0.0, 0.3, (5, 3))
    thetas = np.linspace(-1.0, 1.0, 5)
    poses = approach_poses(points, thetas)
    assert all(np.allclose(poses[i], approach_pose(points[i], thetas[i])) for i in range(5))


def test_waypoints_lie_on_the_approach_line_and_at_the_place_point(planner):
    plan = planner.plan_with_stems([at_bearing(PICK, 180.0, 0.09)], PICK, Q_INIT)
    names = [w.name for w in plan.waypoints]
    assert names[-1] == "place" and "entry" in names and "exit" in names
    assert plan.nodes == 1 + len(plan.waypoints)
    entry = plan.waypoints[names.index("entry")]
    back = body_direction(plan.chosen.theta)
    offset = np.array(entry.position) - PICK
    assert np.allclose(np.cross(offset, back), 0.0, atol=1e-6)  # on the line, behind the tip
    assert offset @ back >= CONFIG.planner.entry_distance - 1e-9
    assert entry.joints is not None and np.allclose(planner.kinematics.fk(entry.joints)[:3, 3], entry.position)
    place = plan.waypoints[-1]
    assert place.stop and place.holding_truss
    assert np.allclose(planner.kinematics.fk(place.joints)[:3, 3], CONFIG.planner.place_point, atol=1e-9)
    pick = plan.waypoints[names.index("pick")]
    assert pick.stop and not pick.holding_truss and pick.joints is None
    assert all(w.holding_truss for w in plan.waypoints[names.index("pick") + 1 :])


def test_a_blocked_posture_change_goes_round_through_the_arm_tucked_up():
    q_a = np.radians([60.0, 25.0, 105.0, -100.0, 60.0, 0.0])
    q_b = np.radians([114.0, 29.0, -121.0, 30.0, 149.0, 0.0])

    def free(x: np.ndarray, y: np.ndarray) -> bool:
        # Stand-in for the checks: any move that swings the elbow while the shoulder is down is blocked.
        return not (abs(x[2] - y[2]) > 1e-9 and min(abs(x[1]), abs(y[1])) > 1e-9)

    vias = lattice_route(q_a, q_b, free)
    assert vias is not None and len(vias) >= 2
    route = [q_a, *vias, q_b]
    for x, y in itertools.pairwise(route):
        assert free(x, y)
        assert np.count_nonzero(np.abs(x - y) > 1e-12) <= 3  # one joint group at a time
    assert any(abs(v[1]) < 1e-12 for v in vias)  # the shoulder raised straight up on the way
    assert lattice_route(q_a, q_b, lambda x, y: False) is None


def _blocked_unless_shoulder_back(x: np.ndarray, y: np.ndarray) -> bool:
    """Stand-in for the checks: the base may pass between -0.5 and 0.5 rad only with the shoulder below -0.3 rad
    (the arm pulled in as it turns past the row), checked every 0.01 rad of the move."""
    count = max(2, math.ceil(float(np.max(np.abs(y - x))) / 0.01) + 1)
    q = x + np.linspace(0.0, 1.0, count)[:, None] * (y - x)
    return not np.any((np.abs(q[:, 0]) < 0.5) & (q[:, 1] > -0.3))


def test_a_turn_that_needs_the_arm_pulled_in_is_found_by_the_sampled_route():
    q_a = np.array([-1.2, 0.2, 1.0, -0.5, 1.0, 0.0])
    q_b = np.array([1.2, 0.3, 1.2, -0.6, 0.8, 0.0])
    free = _blocked_unless_shoulder_back
    assert not free(q_a, q_b)
    assert lattice_route(q_a, q_b, free) is None  # no start, goal or tucked shoulder value lets the base pass
    lower, upper = np.full(6, -3.0), np.full(6, 3.0)
    vias = sampled_route(q_a, q_b, free, lower, upper)
    assert vias is not None and len(vias) >= 1
    route = [q_a, *vias, q_b]
    assert all(free(x, y) for x, y in itertools.pairwise(route))
    assert all(np.all((v >= lower) & (v <= upper)) for v in vias)
    assert any(v[1] < -0.3 for v in vias)  # the shoulder went back on the way
    again = sampled_route(q_a, q_b, free, lower, upper)
    assert again is not None and all(np.array_equal(u, v) for u, v in zip(vias, again, strict=True))  # seeded
    assert sampled_route(q_a, q_b, lambda x, y: False, lower, upper) is None


@pytest.mark.parametrize(
    "seed",
    [
        79,  # the entry's branch ends (q5 at its limit) between two line samples: its last point has a direct way in
        92,  # the carry turns past the row with the arm pulled in (a sampled route)
        48,  # the held truss starts over the crop box, which ends 12 mm in front of the row (less than its radius)
    ],
)
def test_the_free_space_moves_of_hard_bench_scenes_are_found_and_clear_of_the_true_stems(planner, seed):
    scene = pick_scene(seed, CONFIG)
    plan = planner.plan(scene.cloud, scene.pick_point, scene.q_init, scene.place_point)
    assert plan.ok, plan.reason
    names = [w.name for w in plan.waypoints]
    theta, q_pick, up = plan.chosen.theta, np.array(plan.chosen.q), plan.chosen.y_up
    lift = np.array(scene.pick_point) + np.array([0.0, 0.0, plan.chosen.lift])
    q_lift = planner.poses.on_branch(lift, theta, up, q_pick)
    q_exit = planner.poses.on_branch(np.array(plan.waypoints[names.index("exit")].position), theta, up, q_lift)
    approach = [scene.q_init] + [np.array(w.joints) for w in plan.waypoints[: names.index("entry") + 1]]
    carry = [q_exit] + [np.array(w.joints) for w in plan.waypoints[names.index("exit") + 1 :]]
    true_stems = StemObstacles(scene.greenhouse.stems)
    capsules = planner.capsules
    for moves, held in ((approach, False), (carry, True)):
        for x, y in itertools.pairwise(moves):
            q = x + np.linspace(0.0, 1.0, 200)[:, None] * (y - x)
            assert clearance(planner.kinematics, q, true_stems, capsules, held, exact_below=0.001).min() > 0.0


def test_batched_ik_is_ik_pose_by_pose(planner):
    kin = planner.kinematics
    thetas = np.radians(np.arange(-60.0, 61.0, 5.0))
    poses = approach_poses(np.broadcast_to(PICK, (len(thetas), 3)), thetas)
    poses[3, :3, 3] = (0.0, -1.5, 0.3)  # out of reach
    for q_ref in (None, Q_INIT):
        batch = kin.ik_batch(poses, q_ref)
        assert len(batch) == len(poses) and len(batch[3]) == 0
        for pose, solutions in zip(poses, batch, strict=True):
            np.testing.assert_array_equal(solutions, kin.ik(pose, q_ref))
    assert kin.ik_batch(np.zeros((0, 4, 4))) == []


def test_free_space_moves_keep_to_where_the_stems_are_known(planner):
    q = np.radians([-141.0, -7.0, 89.0, -84.0, -166.0, 0.0])  # holding the truss, the TCP about (-0.16, -0.39)
    frames = planner.kinematics.frame_poses(q)
    tcp = frames[6, :3, 3] + CONFIG.tool.length * frames[6, :3, 2]
    half = np.array([0.25, 0.25, 0.3])
    wall = tcp[1] - 0.02  # the truss (60 mm radius) reaches 40 mm behind the row's front

    def free(centre_x: float, box_top: float) -> bool:
        centre = np.array([centre_x, box_top - half[1], tcp[2]])
        box = CropBox(centre - half, centre + half)
        scene = Surroundings(StemObstacles([]), wall, box, CONFIG.planner.arm_clearance, CONFIG.planner.floor_z)
        return planner.free_space.is_free(q, q, True, scene)

    assert free(tcp[0], tcp[1] + 0.3)  # over the box
    # The box ends 10 mm short of the TCP, less than the truss's radius behind it: the part of the truss
    # behind the row's front is over the box, so it is known (it used to be refused: a capsule end just
    # beyond the box had to be a whole radius in front of the row, and a held truss could not leave the box).
    assert free(tcp[0], tcp[1] - 0.01)
    assert not free(tcp[0] + half[0] - 0.03, tcp[1] + 0.3)  # the truss reaches past the box's side, behind the row
    assert not free(tcp[0], tcp[1] - 0.05)  # the box ends before the row's front does: unknown between the two


def test_a_capsule_cutting_the_corner_between_the_box_and_the_row_front_is_not_over_known_ground():
    centre, half = np.array([0.0, -0.6, 0.2]), np.array([0.25, 0.25, 0.3])
    box = Surroundings(StemObstacles([]), -0.4, CropBox(centre - half, centre + half), 0.005, -0.8)
    r = np.array([0.03])

    def over_known_ground(a: tuple[float, float], b: tuple[float, float]) -> bool:
        ends = np.array([[[*a, 0.2]]]), np.array([[[*b, 0.2]]])
        return bool(behind_the_row_known(*ends, r, box)[0, 0])

    assert over_known_ground((0.0, -0.6), (0.1, -0.5))  # over the box
    assert over_known_ground((0.5, -0.3), (-0.5, -0.3))  # in front of the row, past both sides of the box
    # From over the box to in front of the row past its side: its surface passes the side 30 mm behind the front.
    assert not over_known_ground((0.15, -0.5), (0.35, -0.3))
    assert over_known_ground((0.15, -0.5), (0.15, -0.2))  # straight out towards the base: its ends were both fine
    assert not over_known_ground((0.23, -0.5), (0.23, -0.2))  # as near the side as that, it reaches past it


def test_the_volume_the_arm_fills_at_the_start_is_known_behind_the_row():
    centre, half = np.array([0.5, -0.6, 0.2]), np.array([0.1, 0.1, 0.3])
    start = (np.array([[0.0, -0.5, 0.2]]), np.array([[0.0, -0.3, 0.2]]), np.array([0.045]))
    scene = Surroundings(StemObstacles([]), -0.4, CropBox(centre - half, centre + half), 0.005, -0.8, start)
    r = np.array([0.03])

    def known(a: tuple[float, float], b: tuple[float, float], around_start: bool = True) -> bool:
        ends = np.array([[[*a, 0.2]]]), np.array([[[*b, 0.2]]])
        here = scene if around_start else dataclasses.replace(scene, start=None)
        return bool(behind_the_row_known(*ends, r, here)[0, 0])

    assert known((0.0, -0.49), (0.0, -0.35))  # inside the start's wider capsule, 90 mm behind the row
    assert not known((0.0, -0.49), (0.0, -0.35), around_start=False)
    assert not known((0.02, -0.49), (0.0, -0.35))  # 20 mm off its axis: its surface leaves the start's
    assert not known((0.0, -0.55), (0.0, -0.35))  # beyond its end


def test_a_truss_fenced_in_by_stems_is_refused_before_the_sampling_fallback(planner):
    fenced = [at_bearing(PICK, a, 0.09) for a in range(0, 360, 60)]  # six stems 90 mm round: gaps of 60 mm
    plan = planner.plan_with_stems(fenced, PICK, Q_INIT)
    assert not plan.ok and "fenced in by stems" in plan.reason
    assert plan.search is PlanSearch.STRUCTURED


def test_free_space_moves_keep_above_the_floor(planner):
    q = np.radians([-141.0, -7.0, 89.0, -84.0, -166.0, 0.0])  # holding the truss, the TCP about 0.34 m up
    frames = planner.kinematics.frame_poses(q)
    lowest = float(planner.capsules.floor_clearances(frames, True, 0.0).min())  # the truss's bottom's height
    centre, half = frames[6, :3, 3], np.array([1.0, 1.0, 1.0])
    clear = CONFIG.planner.arm_clearance

    def free(floor_z: float) -> bool:
        scene = Surroundings(StemObstacles([]), -10.0, CropBox(centre - half, centre + half), clear, floor_z)
        return planner.free_space.is_free(q, q, True, scene)

    assert free(lowest - clear - 0.001)
    assert not free(lowest - clear + 0.001)


def test_where_the_sub_spaces_give_no_plan_the_sampling_fallback_finds_one_clear_of_the_true_stems():
    from harvestd.benchmarking.truth.judge import TruthJudge
    from harvestd.control.pick_plan import plan_pick_ops
    from sim_drivers.scene_families import bench_scene

    # No move checks for the sub-spaces' paths at all, all the fallback needs: a converging scene's pick by
    # the fallback alone.
    config = dataclasses.replace(
        CONFIG, planner=dataclasses.replace(CONFIG.planner, search_moves=0, fallback_moves=5000)
    )
    scene = bench_scene(20, config)
    pick, plan, _ = plan_pick_ops(scene.cloud, scene.pick_point, scene.q_init, scene.place_point, config)
    assert pick.ok, pick.reason
    assert plan.search is PlanSearch.SAMPLED
    names = [w.name for w in plan.waypoints]
    after = plan.waypoints[names.index("pick") + 1 :]
    assert names[-1] == "place" and all(w.holding_truss for w in after)
    straight = [w.name for w in after if w.joints is None]  # straight up, then out, as the sweeps checked
    assert straight in ([], ["lift"], ["lift", "exit"]) and all(w.joints is None for w in after[: len(straight)])
    assert after[len(straight)].name == "exit"  # the joint-space route starts at its checked configuration
    check = TruthJudge(config).check(
        pick.trajectory.q, pick.trajectory.phase, scene.stems, scene.ground_z, scene.pick_point, scene.place_point
    )
    assert check.success, check.reason


def test_where_the_arm_cannot_go_back_exit_distance_the_fallback_leaves_by_a_shorter_straight_exit():
    from harvestd.benchmarking.truth.judge import TruthJudge
    from harvestd.control.pick_plan import plan_pick_ops
    from sim_drivers.scene_families import bench_scene

    # Converging stems, the pick 0.55 m from the base's axis: W_C's lift of 0.3 m frees the truss, but the
    # arm's branch ends 0.10-0.15 m back along the approach axis, short of exit_distance.
    scene = bench_scene(245, CONFIG)
    pick, plan, _ = plan_pick_ops(scene.cloud, scene.pick_point, scene.q_init, scene.place_point, CONFIG)
    assert pick.ok, pick.reason
    names = [w.name for w in plan.waypoints]
    lift, exit_ = plan.waypoints[names.index("lift")], plan.waypoints[names.index("exit")]
    back = math.dist(lift.position, exit_.position)
    assert 0.05 - 1e-9 <= back < CONFIG.planner.exit_distance and exit_.stop
    check = TruthJudge(CONFIG).check(
        pick.trajectory.q, pick.trajectory.phase, scene.stems, scene.ground_z, scene.pick_point, scene.place_point
    )
    assert check.success, check.reason


def test_a_refusal_is_classed_by_its_typed_rejections_not_its_words(planner):
    from harvestd.outcomes import Outcome
    from harvestd.worker import refusal_outcome, refusal_reason

    far = planner.plan_with_stems([], np.array([0.0, -1.5, 0.3]), Q_INIT)
    assert refusal_outcome(far) is Outcome.UNREACHABLE
    assert refusal_reason(far) == "W_U: no IK solution within the joint limits at the pick pose for any yaw"
    gap = planner.plan_with_stems([stem(-0.06, -0.50, z=0.25), stem(0.06, -0.50, z=0.25)], PICK, Q_INIT)
    assert refusal_outcome(gap) is Outcome.NO_FEASIBLE_SUBSPACE
    # The place pose out of reach: refused before any sub-space is looked at, as the arm's reach.
    nowhere = planner.plan_with_stems([], PICK, Q_INIT, np.array([0.0, -2.0, 0.3]))
    assert not nowhere.ok and nowhere.sub_spaces == () and "place point" in nowhere.reason
    assert [(r.filter, r.reason) for r in nowhere.rejections] == [(Filter.PLACE, Reason.PLACE_UNREACHABLE)]
    assert refusal_outcome(nowhere) is Outcome.UNREACHABLE
