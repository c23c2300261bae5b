"""AUBO i-series kinematics: FK against a plain DH product, Jacobians against finite differences, and the
closed-form IK round trip (all solutions, limits, singular and unreachable poses, calibrated tables)."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from harvestd.config import Config
from harvestd.control.dh_params import DHParams
from harvestd.control.kinematics import ArmKinematics
from harvestd.control.transforms import (
    approach_axis,
    approach_pose,
    invert,
    matrix_to_pose,
    orientation_error,
    pose_to_matrix,
)

# docs/formats.md, typed again here so the test does not read the module's own table: d1, d2, a2, a3, d5, d6.
DOC_LENGTHS = {
    "aubo_i3": (0.157, 0.119, 0.266, 0.2565, 0.1025, 0.094),
    "aubo_i5": (0.122, 0.1215, 0.408, 0.376, 0.1025, 0.094),
    "aubo_i10": (0.1632, 0.2013, 0.647, 0.6005, 0.1025, 0.094),
    "aubo_i12": (0.163, 0.191, 0.580, 0.5525, 0.1175, 0.1035),
    "aubo_i16": (0.163, 0.191, 0.480, 0.370, 0.1175, 0.1035),
}
MODELS = list(DOC_LENGTHS)
LIMIT = math.radians(175.0)
POSE_TOLERANCE = 1e-9


def arm(model: str = "aubo_i3", limit: float = LIMIT, dh: DHParams | None = None) -> ArmKinematics:
    return ArmKinematics(dh or DHParams.for_model(model), [-limit] * 6, [limit] * 6, tool_length=0.24)


def plain_dh_frames(alpha, a, d, offset, q, beta=(0.0,) * 6):
    """DH frames 0-6 by the textbook product RotX(alpha) TransX(a) RotY(beta) RotZ(q + offset) TransZ(d)."""

    def rx(t):
        c, s = math.cos(t), math.sin(t)
        return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])

    def ry(t):
        c, s = math.cos(t), math.sin(t)
        return np.array([[c, 0, s, 0], [0, 1, 0, 0], [-s, 0, c, 0], [0, 0, 0, 1.0]])

    def rz(t):
        c, s = math.cos(t), math.sin(t)
        return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])

    def trans(x, y, z):
        T = np.eye(4)
        T[:3, 3] = (x, y, z)
        return T

    frames = [np.eye(4)]
    for i in range(6):
        link = rx(alpha[i]) @ trans(a[i], 0, 0) @ ry(beta[i]) @ rz(q[i] + offset[i]) @ trans(0, 0, d[i])
        frames.append(frames[-1] @ link)
    return np.stack(frames)


def doc_table(model):
    d1, d2, a2, a3, d5, d6 = DOC_LENGTHS[model]
    alpha = (0, -math.pi / 2, math.pi, math.pi, -math.pi / 2, math.pi / 2)
    offset = (math.pi, -math.pi / 2, 0, -math.pi / 2, 0, 0)
    return alpha, (0, 0, a2, a3, 0, 0), (d1, d2, 0, 0, d5, d6), offset


def pose_error(A, B):
    """(position error m, rotation error rad) between two poses."""
    return float(np.linalg.norm(A[:3, 3] - B[:3, 3])), float(np.linalg.norm(orientation_error(A[:3, :3], B[:3, :3])))


def singularity_margins(kin: ArmKinematics, q: np.ndarray) -> tuple[float, float, float]:
    """|sin q5| (wrist), |sin q3| (elbow), and the wrist point's distance (m) to the plane of axes 1 and 2."""
    p5 = kin.frame_poses(q)[5][:3, 3]
    z2 = np.array([math.sin(q[0]), -math.cos(q[0]), 0.0])
    return abs(math.sin(q[4])), abs(math.sin(q[2])), abs(np.cross(z2, p5)[2])


def is_near_singular(kin: ArmKinematics, q: np.ndarray, margin: float = 1e-3) -> bool:
    return min(singularity_margins(kin, q)) < margin


# Forward kinematics


@pytest.mark.parametrize("model", MODELS)
def test_flange_at_zero_is_where_the_docs_say(model):
    d1, d2, a2, a3, d5, d6 = DOC_LENGTHS[model]
    expected = np.array([0.0, -(d2 + d6), d1 + a2 + a3 + d5])
    plain = plain_dh_frames(*doc_table(model), np.zeros(6))[6]
    np.testing.assert_allclose(plain[:3, 3], expected, atol=1e-12)
    np.testing.assert_allclose(arm(model).fk_flange(np.zeros(6)), plain, atol=1e-12)


@pytest.mark.parametrize("model", MODELS)
def test_frames_match_plain_dh_product(model):
    kin = arm(model)
    rng = np.random.default_rng(1)
    for q in rng.uniform(-LIMIT, LIMIT, (50, 6)):
        plain = plain_dh_frames(*doc_table(model), q)
        np.testing.assert_allclose(kin.frame_poses(q), plain, atol=1e-12)
        np.testing.assert_allclose(kin.fk_flange(q), plain[6], atol=1e-12)
        tool = np.eye(4)
        tool[2, 3] = 0.24
        np.testing.assert_allclose(kin.fk(q), plain[6] @ tool, atol=1e-12)


def test_frame_poses_batch_equals_frame_poses():
    kin = arm(dh=DHParams.from_controller(calibrated_reply()))
    qs = np.random.default_rng(12).uniform(-LIMIT, LIMIT, (4, 5, 6))
    batch = kin.frame_poses_batch(qs)
    assert batch.shape == (4, 5, 7, 4, 4)
    for index in np.ndindex(4, 5):
        np.testing.assert_allclose(batch[index], kin.frame_poses(qs[index]), atol=1e-12)
    assert kin.frame_poses_batch(np.zeros((0, 6))).shape == (0, 7, 4, 4)


def test_from_config_takes_model_limits_and_tool():
    config = Config()
    kin = ArmKinematics.from_config(config)
    np.testing.assert_allclose(kin.lower, np.radians(config.arm.joint_lower_limit_deg))
    np.testing.assert_allclose(kin.upper, np.radians(config.arm.joint_upper_limit_deg))
    assert kin.tool_length == config.tool.length
    assert kin.dh == DHParams.for_model(config.arm.model)
    q = np.radians(config.arm.home_deg)
    T, F = kin.fk(q), kin.fk_flange(q)
    np.testing.assert_allclose(T[:3, 3], F[:3, 3] + config.tool.length * F[:3, 2], atol=1e-12)


def test_default_home_is_a_harvesting_posture():
    """Tool horizontal along -y with y down, TCP retracted at mid height, forearm above it, no singularity near."""
    kin = ArmKinematics.from_config(Config())
    q = np.radians(Config().arm.home_deg)
    T = kin.fk(q)
    np.testing.assert_allclose(T[:3, 2], [0, -1, 0], atol=1e-9)
    np.testing.assert_allclose(T[:3, 1], [0, 0, -1], atol=1e-9)
    assert -0.35 < T[1, 3] < -0.25 and 0.25 < T[2, 3] < 0.45
    frames = kin.frame_poses(q)
    assert frames[3][2, 3] > T[2, 3] + 0.03 and frames[4][2, 3] > T[2, 3] + 0.03
    wrist, elbow, shoulder = singularity_margins(kin, q)
    assert wrist > 0.8 and elbow > 0.8 and shoulder > 0.1
    np.testing.assert_allclose(kin.ik(T, q)[0], q, atol=1e-9)


def test_within_limits():
    kin = arm(limit=math.radians(170))
    assert kin.within_limits(np.full(6, math.radians(169.9)))
    assert not kin.within_limits(np.array([0, 0, 0, 0, 0, math.radians(170.1)]))


# Jacobians


def _finite_difference_jacobian(pose_of, q, h=1e-6):
    J = np.zeros((6, 6))
    for i in range(6):
        dq = np.zeros(6)
        dq[i] = h
        plus, minus = pose_of(q + dq), pose_of(q - dq)
        J[:3, i] = (plus[:3, 3] - minus[:3, 3]) / (2 * h)
        J[3:, i] = orientation_error(plus[:3, :3], minus[:3, :3]) / (2 * h)
    return J


@pytest.mark.parametrize("point", ["tcp", "flange"])
def test_jacobian_matches_finite_differences(point):
    kin = arm("aubo_i5")
    pose_of = kin.fk if point == "tcp" else kin.fk_flange
    rng = np.random.default_rng(2)
    for q in rng.uniform(-LIMIT, LIMIT, (20, 6)):
        np.testing.assert_allclose(kin.jacobian(q, point), _finite_difference_jacobian(pose_of, q), atol=1e-7)


def test_point_jacobian_matches_finite_differences():
    kin = arm()
    rng = np.random.default_rng(3)
    h = 1e-6
    for q in rng.uniform(-LIMIT, LIMIT, (10, 6)):
        for frame in range(7):
            offset = rng.uniform(-0.3, 0.3, 3)

            def point(qq, frame=frame, offset=offset):
                return (kin.frame_poses(qq)[frame] @ np.append(offset, 1.0))[:3]

            numeric = np.column_stack([(point(q + h * e) - point(q - h * e)) / (2 * h) for e in np.eye(6)])
            np.testing.assert_allclose(kin.point_jacobian(q, frame, offset), numeric, atol=1e-7)


def test_point_jacobian_of_tool_tip_is_tcp_jacobian():
    kin = arm()
    q = np.radians([10, -20, -100, 15, -80, 30])
    np.testing.assert_allclose(kin.point_jacobian(q, 6, [0, 0, 0.24]), kin.jacobian(q)[:3], atol=1e-12)


def test_manipulability_is_eq5_and_vanishes_at_the_wrist_singularity():
    kin = arm()
    q = np.radians([10, -20, -100, 15, -80, 30])
    J = kin.jacobian(q)
    assert kin.manipulability(q) == pytest.approx(math.sqrt(np.linalg.det(J @ J.T)), rel=1e-9)
    assert kin.manipulability(q) > 1e-3
    q[4] = 0.0
    assert kin.manipulability(q) < 1e-12


# Inverse kinematics


def _assert_valid_solutions(kin, T, solutions, tcp=True):
    assert solutions.ndim == 2 and solutions.shape[1] == 6
    assert np.all(np.isfinite(solutions))
    for q in solutions:
        assert kin.within_limits(q)
        position, rotation = pose_error(kin.fk(q) if tcp else kin.fk_flange(q), T)
        assert position < POSE_TOLERANCE and rotation < POSE_TOLERANCE
    gaps = np.abs(solutions[:, None, :] - solutions[None, :, :]).max(axis=-1)
    assert np.all(gaps[np.triu_indices(len(solutions), k=1)] > 1e-6), "two solutions coincide"


@pytest.mark.parametrize("model", MODELS)
def test_ik_returns_every_solution_of_random_reachable_poses(model):
    kin = arm(model)
    rng = np.random.default_rng(4)
    counts = []
    for q in rng.uniform(-LIMIT, LIMIT, (2000, 6)):
        T = kin.fk(q)
        solutions = kin.ik(T, q_ref=q)
        _assert_valid_solutions(kin, T, solutions)
        counts.append(len(solutions))
        if not is_near_singular(kin, q):
            assert np.abs(solutions[0] - q).max() < 1e-7, "the original q must be the nearest solution"
        distances = np.linalg.norm(solutions - q, axis=1)
        assert np.all(np.diff(distances) >= 0)
    assert max(counts) == 8  # with +-175 degree limits some poses keep all 8 branches


def test_ik_without_reference_finds_the_same_set():
    kin = arm()
    rng = np.random.default_rng(5)
    for q in rng.uniform(-LIMIT, LIMIT, (200, 6)):
        T = kin.fk(q)
        with_ref, without = kin.ik(T, q), kin.ik(T)
        assert len(with_ref) == len(without)
        assert np.abs(without[:, None, :] - with_ref[None, :, :]).max(axis=-1).min(axis=1).max() < 1e-9


def test_ik_flange_is_ik_without_the_tool():
    kin = arm()
    q = np.radians([30, -40, -90, 20, -70, 10])
    solutions = kin.ik_flange(kin.fk_flange(q), q)
    _assert_valid_solutions(kin, kin.fk_flange(q), solutions, tcp=False)
    np.testing.assert_allclose(solutions[0], q, atol=1e-9)
    np.testing.assert_allclose(solutions, kin.ik(kin.fk(q), q), atol=1e-9)


def test_every_representation_within_wide_limits_is_a_solution():
    narrow, wide = arm(limit=math.pi - 1e-9), arm(limit=2 * math.pi)
    q = np.radians([30, -40, -90, 20, -70, 10])
    T = narrow.fk(q)
    base = narrow.ik(T)
    expanded = wide.ik(T, q)
    _assert_valid_solutions(wide, T, expanded)
    # every angle in (-pi, pi) has exactly two representations within +-2 pi
    assert len(expanded) == len(base) * 2**6
    for solution in base:
        for signs in np.ndindex(*(2,) * 6):
            shifted = solution + 2 * np.pi * np.where(np.array(signs) == 1, -np.sign(solution), 0)
            assert np.abs(expanded - shifted).max(axis=1).min() < 1e-9
    np.testing.assert_allclose(expanded[0], q, atol=1e-9)


def test_limits_exclude_solutions_and_allow_the_other_side():
    kin = arm(limit=math.radians(175))
    q = np.radians([0, -30, -90, 0, -60, 178])  # q6 = 178 degrees is out; -182 is out too
    T = arm(limit=2 * math.pi).fk(q)
    assert all(np.abs(s - q).max() > 1e-6 for s in kin.ik(T))
    wide = arm(limit=math.radians(190))
    solutions = wide.ik(T, q)
    np.testing.assert_allclose(solutions[0], q, atol=1e-9)
    assert any(np.abs(s - (q - [0, 0, 0, 0, 0, 2 * np.pi])).max() < 1e-9 for s in solutions)  # -182 degrees


@pytest.mark.parametrize(
    "q_deg",
    [
        [20, -30, -100, 40, 0, 70],  # wrist: q5 = 0
        [20, -30, 0, 40, -60, 70],  # elbow stretched: q3 = 0
        [20, -30, 0, 40, 0, 70],  # both
        [-60, 10, 0, -20, 0, -150],  # both, another way
        [0, 0, 0, 0, 0, 0],  # the zero pose is stretched and wrist-singular
    ],
)
def test_singular_configurations_give_finite_valid_solutions(q_deg):
    kin = arm()
    q = np.radians(q_deg)
    T = kin.fk(q)
    for q_ref in (None, q, np.zeros(6), np.full(6, 2.5)):
        solutions = kin.ik(T, q_ref)
        assert len(solutions) >= 1
        _assert_valid_solutions(kin, T, solutions)
    np.testing.assert_allclose(kin.ik(T, q)[0], q, atol=1e-6)


def test_wrist_flipped_singularity_with_wide_limits():
    kin = arm(limit=2 * math.pi)
    q = np.radians([20, -30, -100, 40, 180, 70])
    T = kin.fk(q)
    solutions = kin.ik(T, q)
    _assert_valid_solutions(kin, T, solutions)
    np.testing.assert_allclose(solutions[0], q, atol=1e-6)


@pytest.mark.parametrize("height", [0.1, 0.35, 0.6])
def test_shoulder_singularity_with_the_wrist_point_in_the_plane_of_axes_1_and_2(height):
    kin = arm()
    d2, d6 = DOC_LENGTHS["aubo_i3"][1], DOC_LENGTHS["aubo_i3"][5]
    R = Rotation.from_euler("ZYX", [0.3, 1.0, 0.4]).as_matrix()
    wrist = np.array([0.0, -d2, height])  # at distance d2 from the J1 axis: the two q1 branches merge
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, wrist + d6 * R[:, 2]
    solutions = kin.ik_flange(T)
    assert len(solutions) >= 1
    _assert_valid_solutions(kin, T, solutions, tcp=False)
    np.testing.assert_allclose(solutions[:, 0], 0.0, atol=1e-6)  # both q1 branches merge: bearing + asin(1) = 0


def test_unreachable_poses_give_no_solution():
    kin = arm()
    far = approach_pose([0.0, -1.5, 0.3], 0.0)
    assert kin.ik(far).shape == (0, 6)
    d6 = DOC_LENGTHS["aubo_i3"][5]
    on_axis = np.eye(4)
    on_axis[:3, 3] = [0.0, 0.0, 0.4 - d6]  # wrist point on the J1 axis: out of reach with the d2 offset
    assert kin.ik_flange(on_axis).shape == (0, 6)
    tight = arm(limit=math.radians(30))
    only_outside_limits = kin.fk(np.radians([90, -30, -90, 0, -60, 0]))
    assert len(kin.ik(only_outside_limits)) > 0
    assert tight.ik(only_outside_limits).shape == (0, 6)


def test_reachable_agrees_with_ik():
    kin = arm()
    rng = np.random.default_rng(6)
    poses = np.stack(
        [
            approach_pose(rng.uniform([-0.9, -0.9, -0.4], [0.9, 0.9, 1.0]), rng.uniform(-np.pi, np.pi))
            for _ in range(400)
        ]
    )
    expected = np.array([len(kin.ik(T)) > 0 for T in poses])
    assert 50 < expected.sum() < 350  # both kinds are represented
    np.testing.assert_array_equal(kin.reachable(poses), expected)
    assert kin.reachable(poses.reshape(20, 20, 4, 4)).shape == (20, 20)


# Calibrated tables (getKinematicsParam)

DOC_I5_REPLY = {
    "a": [0, -0.000126, 0.40863, 0.37576, -0.00019, 0.000037],
    "alpha": [0, -math.pi / 2, math.pi, math.pi, -math.pi / 2, math.pi / 2],
    "d": [0.122, 0.12155, -0.0000477, 0.0000477, 0.10288, 0.116],
    "theta": [math.pi, -math.pi / 2, 0, -math.pi / 2, 0, 0],
    "beta": [0, 0, 0, 0, 0, 0],
}


def calibrated_reply():
    """The i5 example of docs/interfaces.md with real=true-like offsets on every angle, beta included."""
    rng = np.random.default_rng(7)
    reply = dict(DOC_I5_REPLY)
    for key in ("alpha", "theta", "beta"):
        reply[key] = list(np.array(reply[key]) + rng.normal(0.0, 1e-3, 6))
    return reply


def test_from_controller_reads_the_columns_and_models_beta():
    reply = calibrated_reply()
    dh = DHParams.from_controller(reply)
    assert dh.a == tuple(reply["a"]) and dh.theta_offset == tuple(reply["theta"]) and dh.beta == tuple(reply["beta"])
    kin = arm(dh=dh)
    assert not kin.closed_form_exact
    rng = np.random.default_rng(8)
    for q in rng.uniform(-LIMIT, LIMIT, (20, 6)):
        plain = plain_dh_frames(reply["alpha"], reply["a"], reply["d"], reply["theta"], q, reply["beta"])
        np.testing.assert_allclose(kin.frame_poses(q), plain, atol=1e-12)
    without_beta = arm(dh=DHParams.from_controller({**reply, "beta": [0.0] * 6}))
    assert np.abs(without_beta.fk(np.zeros(6)) - kin.fk(np.zeros(6))).max() > 1e-4


def test_closed_form_seed_and_refine_reach_calibrated_poses():
    calibrated = arm(dh=DHParams.from_controller(calibrated_reply()))
    # seeds may fall just outside the limits that the calibrated solution respects
    nominal = arm(dh=DHParams.from_controller(DOC_I5_REPLY | {"a": [0, 0, 0.40863, 0.37576, 0, 0]}), limit=2 * np.pi)
    assert nominal.closed_form_exact
    rng = np.random.default_rng(9)
    tried = 0
    for q in rng.uniform(-LIMIT, LIMIT, (100, 6)):
        if is_near_singular(calibrated, q, margin=0.1):  # near the reach boundaries the nominal branch may be missing
            continue
        tried += 1
        T = calibrated.fk(q)
        seeds = nominal.ik(T, q)
        assert len(seeds) and np.abs(seeds[0] - q).max() < 0.05  # the nominal solution is close
        refined = calibrated.refine(seeds[0], T)
        assert refined is not None
        position, rotation = pose_error(calibrated.fk(refined), T)
        assert position < POSE_TOLERANCE and rotation < POSE_TOLERANCE
        np.testing.assert_allclose(refined, q, atol=1e-7)
    assert tried > 50


def test_ik_on_a_calibrated_table_is_exact_and_complete():
    kin = arm(dh=DHParams.from_controller(calibrated_reply()))
    rng = np.random.default_rng(10)
    for q in rng.uniform(-LIMIT, LIMIT, (150, 6)):
        T = kin.fk(q)
        solutions = kin.ik(T, q)
        _assert_valid_solutions(kin, T, solutions)
        if not is_near_singular(kin, q, margin=0.05):
            np.testing.assert_allclose(solutions[0], q, atol=1e-7)


def test_refine_reports_an_unreachable_target():
    kin = arm()
    assert kin.refine(np.zeros(6), approach_pose([0, -2.0, 0.3], 0.0)) is None


@pytest.mark.parametrize(
    ("reply", "message"),
    [
        ({k: v for k, v in DOC_I5_REPLY.items() if k != "d"}, "missing 'd'"),
        (DOC_I5_REPLY | {"a": [0, 0, 0.4]}, "a: expected 6 finite numbers"),
        (DOC_I5_REPLY | {"alpha": [0, "x", 0, 0, 0, 0]}, "alpha: expected 6 finite numbers"),
        (DOC_I5_REPLY | {"theta": [math.nan, 0, 0, 0, 0, 0]}, "theta: expected 6 finite numbers"),
        ([1, 2, 3], "expected an object"),
    ],
)
def test_from_controller_names_what_is_wrong(reply, message):
    with pytest.raises(ValueError, match=message):
        DHParams.from_controller(reply)


def test_missing_beta_means_zero():
    reply = {k: v for k, v in DOC_I5_REPLY.items() if k != "beta"}
    assert DHParams.from_controller(reply).beta == (0.0,) * 6


def test_a_table_of_another_arm_is_refused():
    ur5_like = DHParams(
        alpha=(0, math.pi / 2, 0, 0, math.pi / 2, -math.pi / 2),
        a=(0, 0, -0.425, -0.392, 0, 0),
        d=(0.089, 0, 0, 0.109, 0.095, 0.082),
        theta_offset=(0,) * 6,
    )
    with pytest.raises(ValueError, match="not an AUBO i-series DH table"):
        arm(dh=ur5_like)
    with pytest.raises(ValueError, match="unknown arm model 'aubo_i13'"):
        DHParams.for_model("aubo_i13")


# Pose helpers


def test_pose_vector_is_zyx_euler():
    rng = np.random.default_rng(11)
    for _ in range(200):
        pose = np.concatenate((rng.uniform(-1, 1, 3), rng.uniform(-np.pi, np.pi, 3) * [1, 0.5, 1]))
        T = pose_to_matrix(pose)
        expected = Rotation.from_euler("ZYX", pose[[5, 4, 3]]).as_matrix()  # intrinsic: Rz(rz) Ry(ry) Rx(rx)
        np.testing.assert_allclose(T[:3, :3], expected, atol=1e-12)
        np.testing.assert_allclose(T[:3, 3], pose[:3])
        np.testing.assert_allclose(matrix_to_pose(T), pose, atol=1e-9)


def test_pose_vector_at_gimbal_lock_still_gives_the_rotation():
    for ry in (math.pi / 2, -math.pi / 2):
        T = pose_to_matrix([0.1, 0.2, 0.3, 0.4, ry, -0.7])
        pose = matrix_to_pose(T)
        assert pose[3] == 0.0
        np.testing.assert_allclose(pose_to_matrix(pose), T, atol=1e-12)


def test_pose_to_matrix_rejects_bad_input():
    with pytest.raises(ValueError, match="pose must be 6 finite numbers"):
        pose_to_matrix([0, 0, 0, 0, 0])


@pytest.mark.parametrize("theta", [-1.0, 0.0, 0.4])
def test_approach_pose_has_horizontal_tool_z_and_tool_y_down(theta):
    T = approach_pose([0.1, -0.5, 0.3], theta)
    R = T[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R[:, 2], approach_axis(theta))
    np.testing.assert_allclose(R[:, 1], [0, 0, -1])
    np.testing.assert_allclose(approach_axis(0.0), [0, -1, 0], atol=1e-15)


def test_invert_and_orientation_error():
    T = pose_to_matrix([0.1, -0.2, 0.3, 0.4, -0.5, 0.6])
    np.testing.assert_allclose(invert(T) @ T, np.eye(4), atol=1e-12)
    turn = Rotation.from_rotvec([0.0, 0.0, 0.3]).as_matrix()
    np.testing.assert_allclose(orientation_error(turn @ T[:3, :3], T[:3, :3]), [0.0, 0.0, 0.3], atol=1e-12)
