"""The environment model of the paper's section 1.1: the obstacle cloud around `P_d` to stem curves.

Pipeline (each stage a small function, reusable and tested alone):

1. `crop_box`: the pass-through `CropBox` around the pick point (`environment.crop_half_extent`, and
   towards the arm to `environment.crop_front_y`).
2. `voxel_filter`: one centroid per `voxel_size` cube, with the number of raw points behind it. It
   comes before the radius filter and DBSCAN because the later stages scale with the point count and
   a stem cloud after it is a few thousand points.
3. `radius_outlier_filter`: drops centroids with fewer than `outlier_min_neighbours` raw points
   (weights of the voxel step) within `outlier_radius`, i.e. the raw cloud's radius filter evaluated
   at voxel resolution.
4. `dbscan_anisotropic`: DBSCAN with the distance of eq. 2,
   `dis(p, q) = ||p - q||_2 + beta (|p_x - q_x| + |p_y - q_y|)`. Exact and fast: candidate pairs come
   from a k-d tree on coordinates with x, y scaled by (1 + beta) and radius eps (the scaled norm is
   never above eq. 2, so no neighbour is missed), pairs whose exact eq. 2 distance exceeds eps are
   dropped, and DBSCAN runs on the sparse neighbour graph (core points, their connected components,
   border points joined to their nearest core).
5. `fit_cluster`: per cluster, the quartic curves of eq. 3. The camera sees a stem's near
   half-surface, so a least-squares fit through the points runs ~0.7 r in front of the axis; the fit
   instead finds the tube (quartic axis and radius; stems are 4-8 mm thick) whose surface passes
   through the points: robust Gauss-Newton, started from the points' curve moved the nominal radius
   away from the camera. It runs on the raw points behind the cluster's voxels (an evenly strided
   subset), in centred and scaled z for conditioning; coefficients are returned in absolute z.
   Stems that cross or converge fall in one cluster, which one thin tube does not fit: it is split
   by sequential RANSAC of near-vertical lines, each refined into a tube; what still does not split
   becomes the thicker tube holding all its points (around a vertical axis where it can). Clusters
   that are not stem-like (too few points, too short, too tilted or too thick, e.g. a leaf or a
   truss) are rejected with the reason.

The whole model has a budget of a few milliseconds on a 20,000-point cloud, where a numpy call costs
about as much as the arithmetic on a few thousand numbers. So the stages work on whole columns (a
comparison or a broadcast against a row of three runs an inner loop of length three, several times
slower), group points by one sort of integer keys, and fit all clusters of a cloud in one batch:
their subsets padded into one array, each fitting step one numpy call for all of them.

`build_environment_model` runs the pipeline and never raises on degenerate input: an empty or
unusable cloud gives a model with zero stems and a `reason`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from harvestd.config import EnvironmentConfig
from harvestd.vision.point_cloud import (
    NOISE,
    CropBox,
    crop_box,
    dbscan_anisotropic,
    radius_outlier_filter,
    stable_groups,
    voxel_filter,
)
from harvestd.vision.stems import StemCurve
from harvestd.vision.tube_fit import PointSet, StemLimits, fit_clusters, join_fragments

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass(frozen=True)
class ClusterReport:
    """One DBSCAN cluster and what became of it."""

    label: int
    points: int  # raw points behind the cluster's voxels
    z_span: float
    stems: int  # stems fitted to it: 0 (rejected), 1, or more where stems touch
    reason: str | None  # why it is not a stem, None when accepted
    fit_residual: float | None  # RMS of (horizontal distance to the axis - radius), m

    @property
    def accepted(self) -> bool:
        return self.stems > 0


@dataclass(frozen=True)
class EnvironmentDiagnostics:
    raw_points: int
    cropped_points: int
    voxels: int
    inlier_voxels: int
    noise_voxels: int
    clusters: tuple[ClusterReport, ...]


@dataclass(frozen=True)
class EnvironmentModel:
    """The stems around a pick point, the filtered cloud they come from and how the pipeline went."""

    pick_point: FloatArray
    stems: tuple[StemCurve, ...]
    points: FloatArray  # inlier voxel centroids (m, 3)
    labels: IntArray  # their DBSCAN labels (m,)
    diagnostics: EnvironmentDiagnostics
    reason: str | None  # why there are no stems, None when there are some


def _cluster_point_sets(
    cropped: FloatArray, voxel_of_point: IntArray, inlier: NDArray[np.bool_], labels: IntArray
) -> list[PointSet]:
    """The raw points behind each cluster's voxels, in cloud order, cluster by cluster."""
    if labels.max(initial=NOISE) == NOISE:
        return []
    voxel_label = np.full(len(inlier), NOISE, dtype=np.int64)
    voxel_label[np.flatnonzero(inlier)] = labels
    point_label = voxel_label[voxel_of_point]
    order, starts = stable_groups(point_label + 1)
    ends = np.append(starts[1:], len(order))
    run_label = point_label[order[starts]]
    return [
        PointSet.of(cropped.take(order[start:end], axis=0))
        for start, end, label in zip(starts.tolist(), ends.tolist(), run_label.tolist(), strict=True)
        if label != NOISE
    ]


def build_environment_model(
    cloud: ArrayLike, pick_point: ArrayLike, config: EnvironmentConfig, viewpoint: ArrayLike
) -> EnvironmentModel:
    """Stems around `pick_point` from a raw obstacle cloud (n, 3), base frame; `viewpoint` is the camera position."""
    points = np.asarray(cloud, dtype=float).reshape(-1, 3)
    if not np.isfinite(points).all():
        points = points[np.isfinite(points).all(axis=1)]
    centre = np.asarray(pick_point, dtype=float)
    eye = np.asarray(viewpoint, dtype=float)
    cropped = crop_box(points, CropBox.around(centre, config))
    grid = voxel_filter(cropped, config.voxel_size)
    inlier = radius_outlier_filter(grid.centroids, config.outlier_radius, config.outlier_min_neighbours, grid.counts)
    voxels = grid.centroids[inlier]
    labels = dbscan_anisotropic(voxels, config.dbscan_eps, config.dbscan_min_samples, config.beta)

    clusters = _cluster_point_sets(cropped, grid.voxel_of_point, inlier, labels)
    limits = StemLimits.from_config(config)
    thin: list[StemCurve] = []
    thin_members: list[FloatArray] = []
    thick: list[StemCurve] = []
    reports: list[ClusterReport] = []
    for label, (cluster, fit) in enumerate(zip(clusters, fit_clusters(clusters, eye[:2], limits), strict=True)):
        report = ClusterReport(label, len(cluster.points), cluster.span, len(fit.stems), fit.reason, fit.residual)
        reports.append(report)
        if fit.members:
            thin.extend(fit.stems)
            thin_members.extend(fit.members)
        else:
            thick.extend(fit.stems)
    thin, _ = join_fragments(thin, thin_members, eye, limits)
    stems = thin + thick

    diagnostics = EnvironmentDiagnostics(
        raw_points=len(points),
        cropped_points=len(cropped),
        voxels=len(grid.centroids),
        inlier_voxels=len(voxels),
        noise_voxels=int(np.count_nonzero(labels == NOISE)),
        clusters=tuple(reports),
    )
    return EnvironmentModel(
        pick_point=centre,
        stems=tuple(sorted(stems, key=lambda s: float(s.centre(centre[2])[0]))),
        points=voxels,
        labels=labels,
        diagnostics=diagnostics,
        reason=None if stems else _no_stem_reason(diagnostics),
    )


def _no_stem_reason(d: EnvironmentDiagnostics) -> str:
    if d.raw_points == 0:
        return "the cloud has no points"
    if d.cropped_points == 0:
        return "no points in the crop box around the pick point"
    if d.inlier_voxels == 0:
        return "every point is an outlier of the radius filter"
    if not d.clusters:
        return "DBSCAN found no cluster (all points are noise)"
    rejected = "; ".join(f"cluster {c.label}: {c.reason}" for c in d.clusters)
    return f"no cluster is stem-like ({rejected})"
