"""Environment model (section 1.1): filters, DBSCAN under eq. 2, the quartic stem fits of eq. 3."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from stem_scenes import CAMERA, sample_cloud, stem

from harvestd.config import Config
from harvestd.vision.environment import build_environment_model
from harvestd.vision.point_cloud import (
    NOISE,
    CropBox,
    anisotropic_distance,
    crop_box,
    dbscan_anisotropic,
    radius_outlier_filter,
    voxel_filter,
)
from harvestd.vision.tube_fit import StemLimits, fit_cluster, join_fragments

CONFIG = Config().environment
PICK = np.array([0.03, -0.45, 0.5])


def brute_force_dbscan(points: np.ndarray, eps: float, min_samples: int, beta: float):
    """Textbook DBSCAN on the full eq. 2 distance matrix, written from the definition."""
    d = points[:, None, :] - points[None, :, :]
    dist = np.linalg.norm(d, axis=-1) + beta * (np.abs(d[..., 0]) + np.abs(d[..., 1]))
    neighbours = [np.flatnonzero(row <= eps) for row in dist]
    core = np.array([len(n) >= min_samples for n in neighbours])
    labels = np.full(len(points), NOISE)
    cluster = 0
    for seed in np.flatnonzero(core):
        if labels[seed] != NOISE:
            continue
        labels[seed] = cluster
        frontier = [seed]
        while frontier:
            p = frontier.pop()
            for q in neighbours[p]:
                if labels[q] == NOISE:
                    labels[q] = cluster
                    if core[q]:
                        frontier.append(q)
        cluster += 1
    return labels, core, dist


def same_partition(a: np.ndarray, b: np.ndarray) -> bool:
    pairs = set(zip(a.tolist(), b.tolist(), strict=True))
    return len(pairs) == len({x for x, _ in pairs}) == len({y for _, y in pairs})


@pytest.mark.parametrize("seed", range(6))
def test_dbscan_equals_brute_force_eq2(seed):
    rng = np.random.default_rng(seed)
    stems = [stem(x, -0.45 + 0.03 * rng.standard_normal(), lean=tuple(rng.normal(0, 0.1, 2))) for x in (-0.1, 0, 0.04)]
    points = sample_cloud(stems, (0.4, 0.6), per_metre=1200, noise=0.002, outliers=30, seed=seed)
    eps, min_samples, beta = 0.02, 5, 2.0
    labels = dbscan_anisotropic(points, eps, min_samples, beta)
    expected, core, dist = brute_force_dbscan(points, eps, min_samples, beta)
    assert np.array_equal(labels == NOISE, expected == NOISE)
    assert same_partition(labels[core], expected[core])
    for i in np.flatnonzero(~core & (labels != NOISE)):  # a border point joins its nearest core's cluster
        cores = np.flatnonzero(core & (dist[i] <= eps))
        assert labels[i] == labels[cores[np.argmin(dist[i, cores])]]
    assert len(set(labels.tolist()) - {NOISE}) >= 2


def test_anisotropic_distance_amplifies_horizontal_separation():
    p = np.array([0.0, 0.0, 0.0])
    assert anisotropic_distance(p, [0.0, 0.0, 0.01], 2.0) == pytest.approx(0.01)
    assert anisotropic_distance(p, [0.01, 0.0, 0.0], 2.0) == pytest.approx(0.03)
    assert anisotropic_distance(p, [0.003, 0.004, 0.0], 2.0) == pytest.approx(0.005 + 2.0 * 0.007)


def test_two_stems_closer_horizontally_than_eps_stay_apart():
    # 16 mm between the surfaces: Euclidean DBSCAN with eps 30 mm merges them, eq. 2 does not.
    stems = [stem(0.0, -0.45), stem(0.032, -0.45)]
    points = sample_cloud(stems, (0.3, 0.7), per_metre=4000, noise=0.001, outliers=0)
    voxels = voxel_filter(points, CONFIG.voxel_size).centroids
    labels = dbscan_anisotropic(voxels, CONFIG.dbscan_eps, CONFIG.dbscan_min_samples, CONFIG.beta)
    assert len(set(labels.tolist()) - {NOISE}) == 2
    euclidean = dbscan_anisotropic(voxels, CONFIG.dbscan_eps, CONFIG.dbscan_min_samples, 0.0)
    assert len(set(euclidean.tolist()) - {NOISE}) == 1


def test_crossing_stems_in_one_cluster_are_split():
    stems = [stem(0.0, -0.45), stem(0.0, -0.452, lean=(0.3, 0.0), radius=0.005)]  # they cross at z = 0.5
    cloud = sample_cloud(stems, (0.25, 0.75), per_metre=5000, noise=0.001, outliers=0)
    model = build_environment_model(cloud, PICK, CONFIG, CAMERA)
    assert [c.stems for c in model.diagnostics.clusters] == [2]
    for z in (0.3, 0.5, 0.7):
        assert _errors_at(model.stems, stems, z).max() < 0.003
    assert np.allclose(sorted(s.radius for s in model.stems), [0.005, 0.008], atol=0.0015)


def test_stems_too_close_to_split_become_one_tube_holding_both():
    stems = [stem(0.0, -0.45), stem(0.017, -0.45, radius=0.006)]  # 3 mm between the surfaces
    cloud = sample_cloud(stems, (0.25, 0.75), per_metre=5000, noise=0.001, outliers=0)
    model = build_environment_model(cloud, PICK, CONFIG, CAMERA)
    assert len(model.stems) in (1, 2)
    for truth in stems:  # each true stem lies inside a modelled tube
        for z in (0.3, 0.5, 0.7):
            inside = [
                np.linalg.norm(t.centre(z)[:2] - truth.centre(z)[:2]) + truth.radius <= t.radius + 0.003
                for t in model.stems
            ]
            assert any(inside)


def test_crop_voxel_and_radius_filters():
    rng = np.random.default_rng(1)
    points = rng.uniform(-1, 1, (5000, 3))
    cropped = crop_box(points, CropBox(-np.array([0.5, 0.2, 0.1]), np.array([0.5, 0.2, 0.1])))
    assert np.all(np.abs(cropped) <= [0.5, 0.2, 0.1]) and len(cropped) > 0
    assert len(cropped) == np.count_nonzero(np.all(np.abs(points) <= [0.5, 0.2, 0.1], axis=1))

    grid = voxel_filter(points, 0.25)
    assert grid.counts.sum() == len(points)
    for v in range(0, len(grid.centroids), 17):
        assert np.allclose(grid.centroids[v], points[grid.voxel_of_point == v].mean(axis=0))

    dense = rng.normal(0.0, 0.005, (200, 3))
    lonely = np.array([[0.5, 0.5, 0.5], [0.53, 0.5, 0.5]])
    keep = radius_outlier_filter(np.concatenate((dense, lonely)), 0.02, 3)
    assert keep[:200].mean() > 0.95 and not keep[200:].any()
    # Weighted: a centroid standing for five raw points has four neighbours by itself.
    assert radius_outlier_filter(lonely, 0.01, 4, weights=np.array([5, 1])).tolist() == [True, False]


def _errors_at(model_stems, true_stems, z):
    errors = []
    for truth in true_stems:
        errors.append(min(np.linalg.norm(s.centre(z)[:2] - truth.centre(z)[:2]) for s in model_stems))
    return np.array(errors)


@pytest.mark.parametrize("seed", range(4))
def test_fitted_stem_centres_at_the_pick_height_within_5_mm(seed):
    rng = np.random.default_rng(10 + seed)
    xs = [float(rng.uniform(-0.2, 0.25)), -0.15, 0.0, 0.12]
    truths = [
        stem(x, -0.45 + rng.uniform(-0.04, 0.04), lean=tuple(rng.normal(0, 0.12, 2)), bend=tuple(rng.normal(0, 0.1, 2)))
        for x in sorted(xs)
    ]
    truths = [t for i, t in enumerate(truths) if all(abs(t.coef_x[0] - u.coef_x[0]) > 0.05 for u in truths[:i])]
    cloud = sample_cloud(truths, (0.15, 0.85), per_metre=6000, noise=0.0015, outliers=60, seed=seed)
    model = build_environment_model(cloud, PICK, CONFIG, CAMERA)
    assert len(model.stems) == len(truths), model.diagnostics
    errors = _errors_at(model.stems, truths, PICK[2])
    assert np.median(errors) < 0.005
    assert errors.max() < 0.005
    for s in model.stems:  # coefficients in absolute z, valid over the fitted range
        assert s.z_range[0] >= PICK[2] - 0.3 - 1e-9 and s.z_range[1] <= PICK[2] + 0.3 + 1e-9
        assert abs(s.radius - 0.008) < 0.002


def test_fit_corrects_for_the_visible_half_surface():
    truth = stem(0.05, -0.5)
    cloud = sample_cloud([truth], (0.3, 0.7), per_metre=5000, noise=0.0005, outliers=0)
    fit = fit_cluster(cloud, CAMERA, StemLimits.from_config(CONFIG))
    assert len(fit.stems) == 1
    fit = fit.stems[0]
    naive = np.polynomial.polynomial.polyfit(cloud[:, 2], cloud[:, :2], 4)
    naive_centre = np.polynomial.polynomial.polyval(0.5, naive)
    assert np.linalg.norm(naive_centre - truth.centre(0.5)[:2]) > 0.004  # the surface is ~5 mm in front of the axis
    assert np.linalg.norm(fit.centre(0.5)[:2] - truth.centre(0.5)[:2]) < 0.001


def test_degenerate_inputs_give_zero_stems_with_a_reason():
    empty = build_environment_model(np.empty((0, 3)), PICK, CONFIG, CAMERA)
    assert empty.stems == () and empty.reason == "the cloud has no points"
    far = build_environment_model(np.full((100, 3), 5.0), PICK, CONFIG, CAMERA)
    assert far.stems == () and "crop box" in far.reason
    sparse = build_environment_model(PICK + np.random.default_rng(0).uniform(-0.2, 0.2, (30, 3)), PICK, CONFIG, CAMERA)
    assert sparse.stems == () and sparse.reason
    with_nan = np.array([[np.nan, 0.0, 0.0], [0.0, np.inf, 0.0]])
    assert build_environment_model(with_nan, PICK, CONFIG, CAMERA).stems == ()


def test_small_cluster_and_non_stem_clusters_are_rejected():
    truth = stem(0.0, -0.45)
    cloud = [sample_cloud([truth], (0.25, 0.75), per_metre=5000, outliers=0)]
    rng = np.random.default_rng(3)
    cloud.append(np.array([0.15, -0.42, 0.55]) + rng.normal(0, 0.002, (12, 3)))  # a few points: too small
    leaf = np.stack((rng.uniform(-0.2, -0.08, 800), rng.uniform(-0.5, -0.4, 800), 0.45 + rng.normal(0, 0.001, 800)), 1)
    cloud.append(leaf)  # flat and horizontal: a leaf
    model = build_environment_model(np.concatenate(cloud), PICK, CONFIG, CAMERA)
    assert len(model.stems) == 1
    assert np.linalg.norm(model.stems[0].centre(0.5)[:2] - truth.centre(0.5)[:2]) < 0.002
    rejected = [c for c in model.diagnostics.clusters if not c.accepted]
    assert rejected and all(c.reason for c in rejected)
    assert any("tilted" in c.reason or "thick" in c.reason or "tall" in c.reason for c in rejected)


def test_one_stem_and_a_cluster_too_small_to_fit():
    config = dataclasses.replace(CONFIG, min_stem_points=10000)
    cloud = sample_cloud([stem(0.0, -0.45)], (0.3, 0.7), per_metre=5000, outliers=0)
    model = build_environment_model(cloud, PICK, config, CAMERA)
    assert model.stems == ()
    assert "fewer than 10000" in model.reason
    assert len(build_environment_model(cloud, PICK, CONFIG, CAMERA).stems) == 1


def _ball_surfaces(centres: list[tuple[float, float, float]], radius: float, per_ball: int, seed: int) -> np.ndarray:
    """Points on the camera-facing halves of spheres: what the D415 sees of a truss's fruit."""
    rng = np.random.default_rng(seed)
    balls = []
    for centre in centres:
        d = rng.normal(size=(per_ball, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        d = d[(d @ (CAMERA - np.asarray(centre)) > 0.0)]  # the half facing the camera
        balls.append(np.asarray(centre) + radius * d)
    return np.concatenate(balls)


def test_a_cluster_of_fruit_becomes_a_vertical_tube_that_does_not_sweep_sideways_beyond_it():
    """The fruit of a truss the detector missed: no thin stem, so one tube holding it all. Beyond its points
    that tube must go on vertically; a curve fitted to the lopsided blob went on along a slanting end
    tangent, through the neighbouring picks' way out (seed 10 of the simulated greenhouse)."""
    fruit = [(0.10, -0.50, 0.40), (0.13, -0.50, 0.43), (0.155, -0.49, 0.46), (0.12, -0.52, 0.47)]
    points = _ball_surfaces(fruit, 0.03, 400, seed=5)
    fit = fit_cluster(points, CAMERA, StemLimits.from_config(CONFIG))
    assert fit.reason is None and len(fit.stems) == 1
    (tube,) = fit.stems
    axis = tube.centre(points[:, 2])
    assert np.all(np.hypot(*(points[:, :2] - axis[:, :2]).T) <= tube.radius + 1e-9)  # it holds every point
    z0, z1 = tube.z_range
    below, above = tube.centre(z0 - 0.3), tube.centre(z1 + 0.3)
    assert np.linalg.norm(above[:2] - below[:2]) < 1e-9  # a column: no sideways sweep
    assert tube.radius <= CONFIG.max_stem_radius


def test_a_thick_leaning_cluster_too_wide_for_a_vertical_tube_keeps_a_tube_along_its_lean():
    """Where a vertical tube would be too thick to be a stem, the obstacle is not dropped: its tube leans."""
    rng = np.random.default_rng(2)
    z = rng.uniform(0.3, 0.6, 6000)
    angle = rng.uniform(0.0, 2.0 * np.pi, 6000)
    x = 0.05 + 0.6 * (z - 0.3) + 0.025 * np.cos(angle)  # leaning ~31 deg: 18 cm across its height
    points = np.stack((x, -0.5 + 0.025 * np.sin(angle), z), axis=1)
    fit = fit_cluster(points, CAMERA, StemLimits.from_config(CONFIG))
    assert fit.reason is None and len(fit.stems) == 1
    (tube,) = fit.stems
    assert tube.radius < CONFIG.max_stem_radius
    axis = tube.centre(points[:, 2])
    assert np.all(np.hypot(*(points[:, :2] - axis[:, :2]).T) <= tube.radius + 1e-9)


def test_a_stem_cut_in_two_is_joined_though_stray_points_bend_one_piece_away_across_the_gap():
    """Simulated greenhouse seed 16: a stem seen in two pieces (the truss hiding 2 cm of it), the upper
    piece's bottom bent by where a peduncle leaves the stem; carried on downwards, that piece ran 5 cm
    from the stem at the pick height, through the hanging truss (W_C refused the pick). The lower piece,
    carried on upwards, meets the other's axis: one stem."""
    limits = StemLimits.from_config(CONFIG)
    truth = stem(0.06, -0.535, z=0.37, lean=(0.3, 0.1))
    rng = np.random.default_rng(3)
    peduncle = truth.centre(0.392) + rng.uniform(0.0, 1.0, (120, 1)) * np.array([0.04, -0.003, -0.004])
    lower = sample_cloud([truth], (0.07, 0.37), per_metre=5000, outliers=0, seed=1)
    upper = np.concatenate([sample_cloud([truth], (0.39, 0.52), per_metre=5000, outliers=0, seed=2), peduncle])
    fits = [fit_cluster(points, CAMERA, limits) for points in (lower, upper)]
    bent = fits[1].stems[0]
    assert np.linalg.norm(bent.centre(0.368)[:2] - truth.centre(0.368)[:2]) > 0.04  # the piece alone runs off
    stems, members = join_fragments([f.stems[0] for f in fits], [f.members[0] for f in fits], CAMERA, limits)
    assert len(stems) == 1 and len(members) == 1
    for z in (0.1, 0.3, 0.368, 0.38, 0.45, 0.5):
        assert np.linalg.norm(stems[0].centre(z)[:2] - truth.centre(z)[:2]) < 0.003


def test_pieces_of_two_stems_one_above_the_other_stay_apart():
    """One stem seen only below, a neighbour 4 cm beside it seen only above, 6 cm higher: no axis, carried
    on, meets the other's (one quartic would bend across the gap through both, thin enough to pass)."""
    limits = StemLimits.from_config(CONFIG)
    lower = sample_cloud([stem(0.0, -0.5, z=0.3)], (0.07, 0.27), per_metre=5000, outliers=0, seed=1)
    upper = sample_cloud([stem(0.04, -0.5, z=0.3)], (0.33, 0.55), per_metre=5000, outliers=0, seed=2)
    fits = [fit_cluster(points, CAMERA, limits) for points in (lower, upper)]
    stems, _ = join_fragments([f.stems[0] for f in fits], [f.members[0] for f in fits], CAMERA, limits)
    assert len(stems) == 2
