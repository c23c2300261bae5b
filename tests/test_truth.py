"""The bench's truth: its own arm and geometry against the planner's, its proofs, its search, its cache."""

from __future__ import annotations

import ast
import math
from pathlib import Path

import numpy as np
import pytest

from harvestd.benchmarking.truth import proofs, search
from harvestd.benchmarking.truth.arm import LENGTHS, TruthArm, horizontal_rotation
from harvestd.benchmarking.truth.motion import MotionCheck
from harvestd.benchmarking.truth.verdict import Feasibility, TruthCache, TruthProblem, TruthVerdict, settle
from harvestd.benchmarking.truth.world import ToolShape, TruthWorld
from harvestd.config import Config
from harvestd.control.collision import RobotCapsules, StemObstacles
from harvestd.control.dh_params import MODEL_LENGTHS
from harvestd.control.kinematics import ArmKinematics
from harvestd.control.transforms import approach_pose
from harvestd.vision.stems import StemCurve

CONFIG = Config()
ARM = TruthArm.from_config(CONFIG)
TOOL = ToolShape.from_config(CONFIG.tool)
KINEMATICS = ArmKinematics.from_config(CONFIG)
HOME = np.radians(CONFIG.arm.home_deg)
GROUND = -0.8
ROOT = Path(__file__).resolve().parents[1]


def vertical(x: float, y: float, radius: float = 0.006, lean: tuple[float, float] = (0.0, 0.0)) -> StemCurve:
    return StemCurve((x, lean[0], 0.0, 0.0, 0.0), (y, lean[1], 0.0, 0.0, 0.0), (GROUND, 1.9), radius)


def ring(centre: np.ndarray, radius: float, count: int) -> list[StemCurve]:
    angles = 2.0 * math.pi * np.arange(count) / count
    return [vertical(centre[0] + radius * math.cos(a), centre[1] + radius * math.sin(a)) for a in angles]


def test_the_two_transcriptions_of_the_arm_model_agree():
    assert LENGTHS == MODEL_LENGTHS
    q = np.random.default_rng(0).uniform(-3.0, 3.0, (40, 6))
    frames = ARM.frames(q)
    theirs = KINEMATICS.frame_poses_batch(q)
    np.testing.assert_allclose(frames.origins[:, 1:7], theirs[:, 1:, :3, 3], atol=1e-12)
    np.testing.assert_allclose(frames.tool, theirs[:, 6, :3, :3], atol=1e-12)
    np.testing.assert_allclose(frames.tcp, [KINEMATICS.fk(x)[:3, 3] for x in q], atol=1e-12)


def test_the_numeric_inverse_reaches_the_pose_either_way_up_and_finds_the_closed_forms_solutions():
    rng = np.random.default_rng(1)
    pick = np.array([0.1, -0.55, 0.25])
    thetas = np.radians([-40.0, 0.0, 30.0])
    found = closed = 0
    for up in (False, True):
        R = horizontal_rotation(thetas, up)
        mine = ARM.solve(R, np.broadcast_to(pick, (3, 3)), rng.uniform(ARM.lower, ARM.upper, (32, 6)))
        for theta, solutions in zip(thetas, mine, strict=True):
            for q in solutions:
                f = ARM.frames(q)
                np.testing.assert_allclose(f.tcp[0], pick, atol=1e-7)
                np.testing.assert_allclose(f.tool[0], horizontal_rotation(theta, up), atol=1e-7)
            reference = KINEMATICS.ik(approach_pose(pick, float(theta), up))
            closed += len(reference)
            found += sum(np.abs(solutions - r).max(axis=1).min() < 1e-5 for r in reference) if len(solutions) else 0
    assert closed >= 12 and found >= 0.8 * closed


def test_clearances_match_the_planners_exact_ones_and_never_overstate_them():
    from sim_drivers.greenhouse import generate_greenhouse

    greenhouse = generate_greenhouse(4, 6, CONFIG)
    world = TruthWorld(ARM, TOOL, greenhouse.stems, greenhouse.ground_z)
    q = np.random.default_rng(2).uniform(-2.5, 2.5, (600, 6))
    mine = world.capsule_clearances(q, True)
    theirs = RobotCapsules.from_tool_config(CONFIG.tool).clearances(
        KINEMATICS.frame_poses_batch(q), StemObstacles(greenhouse.stems), True
    )
    a, b, radii = world.capsules(ARM.frames(q), True)
    ground = np.minimum(a[..., 2], b[..., 2]) - radii - greenhouse.ground_z
    expected = np.minimum(np.minimum(theirs, ground), 0.15)
    assert np.all(mine <= expected + 1e-9)  # the chords' slack never overstates
    assert np.abs(mine - expected).max() < 5e-5
    assert np.any(mine < 0.0) and np.any(mine > 0.1)  # the sample has collisions and free configurations


def test_a_free_motion_is_certified_and_one_through_a_stem_is_not():
    solutions = KINEMATICS.ik(approach_pose([0.05, -0.55, 0.25], 0.2), HOME)
    q_pick = solutions[0]
    world = TruthWorld(ARM, TOOL, [vertical(0.6, -0.9)], GROUND)
    check = MotionCheck(world, False, 0.005)
    assert check.motion_free(HOME, q_pick)
    middle = ARM.frames(0.5 * (HOME + q_pick)).tcp[0]
    blocked = MotionCheck(TruthWorld(ARM, TOOL, [vertical(middle[0], middle[1])], GROUND), False, 0.005)
    assert blocked.state_free(HOME) and blocked.state_free(q_pick)
    assert not blocked.motion_free(HOME, q_pick)


def test_a_point_beyond_the_bound_is_proven_out_of_reach_and_no_reachable_one_is():
    assert proofs.out_of_reach(ARM, [0.0, -1.05, 0.25]) is not None
    rng = np.random.default_rng(3)
    for _ in range(40):
        point = np.array([rng.uniform(-0.8, 0.8), rng.uniform(-0.9, 0.0), rng.uniform(-0.2, 0.7)])
        poses = np.stack([approach_pose(point, t, up) for t in np.radians(np.arange(-180, 180, 15)) for up in (0, 1)])
        if KINEMATICS.reachable(poses).any():
            assert proofs.out_of_reach(ARM, point) is None, point


def test_a_cage_of_stems_is_proven_and_an_open_or_a_low_one_is_not():
    pick = np.array([0.05, -0.55, 0.25])
    heights = (search.CLEAR_RADIUS, search.CLEAR_HEIGHTS)
    caged = proofs.caged(ring(pick, 0.09, 6), pick, TOOL, ARM, GROUND, *heights)
    assert caged is not None and caged.startswith("caged: stems")
    opened = ring(pick, 0.09, 6)
    del opened[2]  # a gap of 156 mm between axes: wide enough for the truss
    assert proofs.caged(opened, pick, TOOL, ARM, GROUND, *heights) is None
    # The same ring bowing apart away from the pick height (90 mm from its axis there, 225 mm 0.3 m up or
    # down): a cage round the hanging truss, but one it can be lifted out of.
    spreading = []
    for a in 2.0 * math.pi * np.arange(6) / 6:
        u = np.array([math.cos(a), math.sin(a)])
        radial = np.polynomial.polynomial.polyfromroots([pick[2], pick[2]]) * 1.5 + [0.09, 0.0, 0.0]
        x, y = pick[0] + u[0] * radial, pick[1] + u[1] * radial
        spreading.append(StemCurve((*x, 0.0, 0.0), (*y, 0.0, 0.0), (GROUND, 1.9), 0.006))
    assert proofs.caged(spreading, pick, TOOL, ARM, GROUND, *heights) is None


@pytest.fixture(scope="module")
def open_verdict() -> tuple[TruthProblem, TruthVerdict]:
    pick = (0.05, -0.55, 0.25)
    stems = (vertical(0.05, -0.64), vertical(0.25, -0.6), vertical(-0.15, -0.61))
    problem = TruthProblem(stems, GROUND, pick, tuple(HOME), CONFIG, seed=5)
    return problem, settle(problem)


def test_an_open_pick_is_feasible_with_a_witness(open_verdict):
    _, verdict = open_verdict
    assert verdict.feasibility is Feasibility.FEASIBLE, verdict.reason
    assert verdict.witness_theta is not None and verdict.witness_y_up is not None


def test_the_witness_search_returns_free_legs_and_the_straight_final_approach():
    pick = np.array([0.05, -0.55, 0.25])
    stems = (vertical(0.05, -0.64), vertical(0.25, -0.6), vertical(-0.15, -0.61))
    world = TruthWorld(ARM, TOOL, stems, GROUND)
    search.seed_ompl(5)
    witness, why = search.find_witness(world, pick, HOME, np.random.default_rng(0), budget_s=30.0)
    assert witness is not None, why
    assert np.allclose(witness.approach[0], HOME) and np.allclose(witness.approach[-1], witness.pick.line[0])
    tcp = ARM.frames(witness.pick.line).tcp
    axis = horizontal_rotation(witness.pick.theta, witness.pick.y_up)[:, 2]
    off = (tcp - pick) - np.outer((tcp - pick) @ axis, axis)
    assert np.abs(off).max() < 1e-6 and np.linalg.norm(tcp[0] - pick) == pytest.approx(search.FINAL_APPROACH)
    fine = MotionCheck(world, False, 0.0, resolution=0.0005)
    assert fine.path_free(witness.approach) and fine.path_free(witness.pick.line)
    held = MotionCheck(world, True, 0.0, resolution=0.0005)
    assert held.path_free(witness.retract)
    end = ARM.frames(witness.retract[-1]).tcp[0]
    assert math.hypot(end[0], end[1]) <= search.CLEAR_RADIUS
    assert world.clearance(witness.retract[-1], True)[0] >= search.CLEAR_DISTANCE


def test_a_caged_or_far_pick_is_infeasible_without_a_search_and_verdicts_are_cached(open_verdict, tmp_path):
    pick = (0.05, -0.55, 0.25)
    cage = TruthProblem(tuple(ring(np.array(pick), 0.09, 8)), GROUND, pick, tuple(HOME), CONFIG, seed=1)
    verdict = settle(cage)
    assert verdict.feasibility is Feasibility.INFEASIBLE and verdict.reason.startswith("caged")
    far = TruthProblem((), GROUND, (0.0, -1.1, 0.3), tuple(HOME), CONFIG, seed=1)
    assert settle(far).feasibility is Feasibility.INFEASIBLE
    cache = TruthCache(tmp_path / "truth")
    problem, open_ = open_verdict
    assert cache.get(problem) is None
    cache.put(problem, open_)
    cache.put(cage, verdict)
    assert cache.get(problem) == open_ and cache.get(cage) == verdict
    moved = TruthProblem(problem.stems, GROUND, (0.06, -0.55, 0.25), problem.q_init, CONFIG, seed=5)
    assert cache.get(moved) is None  # another problem, another key


def test_a_start_in_a_stem_is_a_broken_scene():
    inside = ARM.frames(HOME).origins[0, 6]
    problem = TruthProblem((vertical(inside[0], inside[1]),), GROUND, (0.05, -0.55, 0.25), tuple(HOME), CONFIG, 1)
    with pytest.raises(ValueError, match="start configuration already touches"):
        settle(problem)


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    names = {alias.name for node in ast.walk(tree) if isinstance(node, ast.Import) for alias in node.names}
    names |= {node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom) and node.module}
    return names


def test_the_truth_and_the_worlds_it_judges_share_no_code_with_the_planners():
    truth = sorted((ROOT / "harvestd/benchmarking/truth").glob("*.py"))
    world = [
        ROOT / "sim_drivers" / name for name in ("greenhouse.py", "scene_families.py", "stem_cloud.py", "world.py")
    ]
    assert len(truth) >= 7
    for path in [*truth, *world]:
        planner = {n for n in _imports(path) if n.startswith(("harvestd.control", "harvestd.hanging_trusses"))}
        assert not planner, f"{path.name} imports {planner}"
    for path in truth:  # of the perception, the truth takes only the stems' data type
        vision = {n for n in _imports(path) if n.startswith("harvestd.vision")}
        assert vision <= {"harvestd.vision.stems"}, f"{path.name} imports {vision}"
