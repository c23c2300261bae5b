"""Ray casting of the simulated greenhouse into a noise-free colour image, depth image and object labels.

The scene is a few thousand analytic primitives: spheres (fruits), short cylinders (stems, peduncles
and rachises, each polyline cut into segments), flat ellipses (leaflets), the ground foil and the
next row as a backdrop plane. Every pixel's ray comes from the colour intrinsics (distortion included,
the same `undistort` that deprojection uses), so depth, colour and labels are aligned by construction.
Each primitive is intersected only with the pixels of its projected bounding box; all (pixel,
primitive) candidates of a kind are solved at once in numpy and the nearest hit per pixel wins.

Labels: `LABEL_GROUND`, `LABEL_BACKDROP`, `STEM_LABEL + i`, `LEAF_LABEL + j`, `FRUIT_LABEL + k` and
`PEDUNCLE_LABEL + k` for truss `k`; 0 where the ray hits nothing (the roof, far away).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from harvestd.config import CameraConfig
from harvestd.drivers.camera import CameraIntrinsics
from harvestd.vision.deproject import base_from_camera, pixel_rays, project_points
from sim_drivers.greenhouse import Greenhouse, stem_axes

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

LABEL_NONE = 0
LABEL_GROUND = 1
LABEL_BACKDROP = 2
STEM_LABEL = 100
LEAF_LABEL = 1000
FRUIT_LABEL = 20000
PEDUNCLE_LABEL = 30000
_LABEL_SPAN = 10000  # each family above holds fewer than this many objects

BACKDROP_DISTANCE = 1.5  # the next row stands this far behind the row's centre line
BACKDROP_TOP = 2.6
STEM_SEGMENT = 0.04  # m of stem per cylinder
NEAR_CLIP = 0.05  # primitives nearer than this to the camera plane are not drawn

_SKY = np.array([0.92, 0.94, 0.97])
_GROUND = np.array([0.80, 0.80, 0.77])  # white ground foil
_BACKDROP = np.array([0.09, 0.17, 0.06])
_STEM = np.array([0.36, 0.50, 0.20])
_PEDUNCLE = np.array([0.40, 0.55, 0.22])
_LEAF = np.array([0.17, 0.36, 0.11])
_GREEN_FRUIT = np.array([0.36, 0.56, 0.16])
_TURNING_FRUIT = np.array([0.86, 0.48, 0.10])
_RED_FRUIT = np.array([0.74, 0.07, 0.04])


def truss_of(label: NDArray[np.integer] | int) -> NDArray[np.int64]:
    """The truss index of fruit or peduncle labels, -1 for anything else."""
    lab = np.asarray(label, dtype=np.int64)
    fruit = (lab >= FRUIT_LABEL) & (lab < FRUIT_LABEL + _LABEL_SPAN)
    peduncle = (lab >= PEDUNCLE_LABEL) & (lab < PEDUNCLE_LABEL + _LABEL_SPAN)
    return np.where(fruit, lab - FRUIT_LABEL, np.where(peduncle, lab - PEDUNCLE_LABEL, -1))


def fruit_colour(ripeness: float | FloatArray) -> FloatArray:
    """Linear RGB of a tomato: green up to 0.15, turning orange at 0.45, red from 0.75 (ripe from 0.7)."""
    r = np.asarray(ripeness, dtype=float)[..., None]
    green_to_turning = np.clip((r - 0.15) / 0.30, 0.0, 1.0)
    turning_to_red = np.clip((r - 0.45) / 0.30, 0.0, 1.0)
    low = _GREEN_FRUIT + (_TURNING_FRUIT - _GREEN_FRUIT) * green_to_turning
    return np.where(r < 0.45, low, _TURNING_FRUIT + (_RED_FRUIT - _TURNING_FRUIT) * turning_to_red)


@dataclass(frozen=True, eq=False)
class CameraView:
    """Where a camera is (its optical frame in the base frame) and how it images."""

    intrinsics: CameraIntrinsics
    base_from_camera: FloatArray

    @classmethod
    def from_config(cls, camera: CameraConfig, intrinsics: CameraIntrinsics) -> CameraView:
        return cls(intrinsics, base_from_camera(camera))

    @classmethod
    def looking_at(cls, intrinsics: CameraIntrinsics, eye: ArrayLike, target: ArrayLike) -> CameraView:
        """A camera at `eye` looking at `target` with its image level (x horizontal): e.g. other viewpoints
        for training images. The default `camera.base_from_camera_*` is such a pose."""
        z = np.asarray(target, dtype=float) - np.asarray(eye, dtype=float)
        z /= np.linalg.norm(z)
        x = np.cross(z, (0.0, 0.0, 1.0))
        x /= np.linalg.norm(x)
        T = np.eye(4)
        T[:3, :3] = np.column_stack((x, np.cross(z, x), z))
        T[:3, 3] = eye
        return cls(intrinsics, T)

    def to_camera(self, points: FloatArray) -> FloatArray:
        """Base-frame points (n, 3) in the optical frame."""
        R, t = self.base_from_camera[:3, :3], self.base_from_camera[:3, 3]
        return (np.asarray(points, dtype=float) - t) @ R


@dataclass(frozen=True)
class Silhouette:
    """Where a truss would show if nothing hid it."""

    pixels: int
    box: tuple[float, float, float, float]  # x0, y0, x1, y1 around whole pixels (centres are integers)

    @classmethod
    def of(cls, flat: IntArray, width: int) -> Silhouette:
        rows, cols = flat // width, flat % width
        box = (float(cols.min()) - 0.5, float(rows.min()) - 0.5, float(cols.max()) + 0.5, float(rows.max()) + 0.5)
        return cls(len(flat), box)


@dataclass(frozen=True, eq=False)
class Render:
    color: NDArray[np.uint8]  # (H, W, 3) RGB, noise-free
    depth: NDArray[np.float32]  # (H, W) metres along the optical axis, 0 where nothing was hit
    label: NDArray[np.int32]  # (H, W)
    silhouette: dict[int, Silhouette] = field(default_factory=dict)  # per truss in view, unoccluded


@dataclass(frozen=True, eq=False)
class _Primitives:
    """One kind of primitive, in the camera frame, with its colours and labels."""

    params: dict[str, FloatArray]
    colour: FloatArray  # (n, 3) linear RGB
    label: IntArray  # (n,)
    shine: FloatArray  # (n,) specular strength


class Scene:
    """A greenhouse compiled into camera-frame primitives for one view (rebuilt when a truss is picked)."""

    def __init__(self, greenhouse: Greenhouse, view: CameraView) -> None:
        self.greenhouse = greenhouse
        self.view = view
        light = np.asarray(greenhouse.lighting.direction, dtype=float)
        self.light = view.base_from_camera[:3, :3].T @ (light / np.linalg.norm(light))  # towards the sun
        self.spheres = self._spheres()
        self.tubes = self._tubes()
        self.discs = self._discs()

    # Building

    def _spheres(self) -> _Primitives:
        centres, radii, colours, labels = [], [], [], []
        for k, truss in self.greenhouse.present():
            c, r = truss.fruit_array()
            centres.append(c)
            radii.append(r)
            colours.append(fruit_colour(np.array(truss.fruit_ripeness)))
            labels.append(np.full(len(r), FRUIT_LABEL + k))
        if not centres:
            return _empty({"centre": (0, 3), "radius": (0,)})
        return _Primitives(
            {"centre": self.view.to_camera(np.concatenate(centres)), "radius": np.concatenate(radii)},
            np.concatenate(colours),
            np.concatenate(labels),
            np.full(sum(len(r) for r in radii), 0.45),
        )

    def _tubes(self) -> _Primitives:
        starts, ends, radii, colours, labels = [], [], [], [], []
        g = self.greenhouse
        z = np.arange(g.ground_z, g.wire_z + STEM_SEGMENT, STEM_SEGMENT)
        for i, (stem, axis) in enumerate(zip(g.stems, stem_axes(g.stems, z), strict=True)):
            starts.append(axis[:-1])
            ends.append(axis[1:])
            radii.append(np.full(len(z) - 1, stem.radius))
            colours.append(np.tile(_STEM, (len(z) - 1, 1)))
            labels.append(np.full(len(z) - 1, STEM_LABEL + i))
        for k, truss in g.present():
            poly = np.array(truss.peduncle)
            n = len(poly) - 1
            starts.append(poly[:-1])
            ends.append(poly[1:])
            # The rachis down through the fruits is thinner than the peduncle.
            radii.append(np.where(np.arange(n) < 3, truss.peduncle_radius, 0.7 * truss.peduncle_radius))
            colours.append(np.tile(_PEDUNCLE, (n, 1)))
            labels.append(np.full(n, PEDUNCLE_LABEL + k))
        if not starts:
            return _empty({"start": (0, 3), "end": (0, 3), "radius": (0,)})
        return _Primitives(
            {
                "start": self.view.to_camera(np.concatenate(starts)),
                "end": self.view.to_camera(np.concatenate(ends)),
                "radius": np.concatenate(radii),
            },
            np.concatenate(colours),
            np.concatenate(labels),
            np.full(sum(len(r) for r in radii), 0.1),
        )

    def _discs(self) -> _Primitives:
        leaflets = [(j, leaflet) for j, leaf in enumerate(self.greenhouse.leaves) for leaflet in leaf.leaflets]
        if not leaflets:
            return _empty({"centre": (0, 3), "u": (0, 3), "v": (0, 3), "semi_u": (0,), "semi_v": (0,)})
        R = self.view.base_from_camera[:3, :3]
        rng = np.random.default_rng(self.greenhouse.seed)
        return _Primitives(
            {
                "centre": self.view.to_camera(np.array([lf.centre for _, lf in leaflets])),
                "u": np.array([lf.axis_u for _, lf in leaflets]) @ R,
                "v": np.array([lf.axis_v for _, lf in leaflets]) @ R,
                "semi_u": np.array([lf.semi_u for _, lf in leaflets]),
                "semi_v": np.array([lf.semi_v for _, lf in leaflets]),
            },
            _LEAF * rng.uniform(0.8, 1.2, (len(leaflets), 1)),
            np.array([LEAF_LABEL + j for j, _ in leaflets]),
            np.full(len(leaflets), 0.15),
        )

    # Rendering

    def render(self) -> Render:
        intr = self.view.intrinsics
        h, w = intr.height, intr.width
        rays = _rays(intr)
        depth, label, plane_coords = self._planes(rays)
        hits = [
            (self.spheres, self._hit_spheres(rays, w, h)),
            (self.tubes, self._hit_tubes(rays, w, h)),
            (self.discs, self._hit_discs(rays, w, h)),
        ]
        for _, hit in hits:
            np.minimum.at(depth, hit.pix, hit.t)
        lit = np.empty((h * w, 3), dtype=np.float32)
        covered = np.zeros(h * w, dtype=bool)
        trusses = [k for k, _ in self.greenhouse.present()]
        seen = np.zeros((len(trusses), h * w), dtype=bool)  # where each truss would show, unoccluded
        row_of = np.full(len(self.greenhouse.trusses), -1)
        row_of[trusses] = np.arange(len(trusses))
        for prims, hit in hits:
            win = hit.t == depth[hit.pix]
            p, i = hit.pix[win], hit.primitive[win]
            label[p] = prims.label[i]
            covered[p] = True
            lit[p] = self._shade(prims, i, hit.normals(win), rays[p], depth[p])
            owner = truss_of(prims.label[hit.primitive])
            mine = owner >= 0
            seen[row_of[owner[mine]], hit.pix[mine]] = True
        lighting = self.greenhouse.lighting
        R = self.view.base_from_camera[:3, :3]
        for plane_label, colour, normal in (
            (LABEL_GROUND, _GROUND, np.array([0.0, 0.0, 1.0])),
            (LABEL_BACKDROP, _BACKDROP, np.array([0.0, 1.0, 0.0])),
        ):
            p = np.flatnonzero(~covered & (label == plane_label))
            a, b = plane_coords[0][p], plane_coords[1][p]
            texture = 1.0 + 0.15 * _value_noise_2d(a, b, 60.0) + 0.08 * _value_noise_2d(a, b, 9.0)
            shade = lighting.ambient + lighting.diffuse * max(0.0, float((R.T @ normal) @ self.light))
            lit[p] = (texture * np.float32(shade))[:, None] * colour.astype(np.float32)
        sky = label == LABEL_NONE
        lit[sky] = _SKY
        depth[sky] = 0.0
        silhouette = {k: Silhouette.of(np.flatnonzero(seen[r]), w) for r, k in enumerate(trusses) if seen[r].any()}
        return Render(
            color=_to_srgb(lit * np.asarray(lighting.white_balance, dtype=np.float32)).reshape(h, w, 3),
            depth=depth.reshape(h, w).astype(np.float32),
            label=label.reshape(h, w),
            silhouette=silhouette,
        )

    def _planes(self, rays: FloatArray) -> tuple[FloatArray, NDArray[np.int32], tuple[FloatArray, FloatArray]]:
        """Depth, label and in-plane coordinates of the ground foil and the backdrop at every pixel."""
        depth = np.full(len(rays), np.inf)
        label = np.zeros(len(rays), dtype=np.int32)
        R, t = self.view.base_from_camera[:3, :3], self.view.base_from_camera[:3, 3]
        g = self.greenhouse
        dx, dy, dz = _world_rays(self.view.intrinsics, R.tobytes())  # base-frame directions, per unit depth
        with np.errstate(divide="ignore", invalid="ignore"):
            ground = (g.ground_z - t[2]) / dz
            backdrop = (g.row_y - BACKDROP_DISTANCE - t[1]) / dy
        height = t[2] + backdrop * dz
        on_backdrop = (backdrop > NEAR_CLIP) & (height > g.ground_z) & (height < BACKDROP_TOP)
        on_ground = (ground > NEAR_CLIP) & ~(on_backdrop & (backdrop < ground))
        depth[on_backdrop], label[on_backdrop] = backdrop[on_backdrop], LABEL_BACKDROP
        depth[on_ground], label[on_ground] = ground[on_ground], LABEL_GROUND
        s = np.where(np.isfinite(depth), depth, 0.0)
        across = t[0] + s * dx  # both planes run along x; the second coordinate is y or z
        along = np.where(label == LABEL_GROUND, t[1] + s * dy, t[2] + s * dz)
        return depth, label, (across, along)

    def _shade(
        self, prims: _Primitives, index: IntArray, normal: FloatArray, rays: FloatArray, depth: FloatArray
    ) -> FloatArray:
        return self._shade_surface(prims.colour[index], normal, rays, depth, prims.shine[index])

    def _shade_surface(
        self,
        colour: FloatArray,
        normal: FloatArray,
        rays: FloatArray,
        depth: FloatArray,
        shine: FloatArray | float,
    ) -> FloatArray:
        """Linear RGB: ambient plus Lambert plus a Blinn-Phong highlight, times a texture fixed to the object."""
        lighting = self.greenhouse.lighting
        lambert = np.clip(normal @ self.light, 0.0, 1.0)
        R, t = self.view.base_from_camera[:3, :3], self.view.base_from_camera[:3, 3]
        points = (rays * depth[:, None]) @ R.T + t
        texture = 1.0 + 0.12 * _value_noise(points, 180.0) + 0.06 * _value_noise(points, 37.0)
        lit = colour * (texture * (lighting.ambient + lighting.diffuse * lambert))[:, None]
        if np.any(shine):
            half = self.light - rays / np.linalg.norm(rays, axis=1, keepdims=True)
            half /= np.linalg.norm(half, axis=1, keepdims=True)
            lit = lit + (shine * np.clip(np.einsum("ij,ij->i", normal, half), 0.0, 1.0) ** 40)[:, None]
        return lit

    def _hit_spheres(self, rays: FloatArray, w: int, h: int) -> _Hits:
        prims = self.spheres
        c, r = prims.params["centre"], prims.params["radius"]
        pix, index = _candidates(*_boxes(self.view.intrinsics, c - r[:, None], c + r[:, None], w, h), w)
        d, cc, rr = rays[pix], c[index], r[index]
        a = np.einsum("ij,ij->i", d, d)
        b = np.einsum("ij,ij->i", d, cc)
        disc = b * b - a * (np.einsum("ij,ij->i", cc, cc) - rr * rr)
        t = np.where(disc > 0, (b - np.sqrt(np.maximum(disc, 0.0))) / a, np.inf)
        hit = np.isfinite(t) & (t > NEAR_CLIP)
        pix, index, t = pix[hit], index[hit], t[hit]

        def normals(win: BoolArray) -> FloatArray:
            i = index[win]
            return (t[win, None] * rays[pix[win]] - c[i]) / r[i, None]

        return _Hits(pix, t, index, normals)

    def _hit_tubes(self, rays: FloatArray, w: int, h: int) -> _Hits:
        prims = self.tubes
        A, B, r = prims.params["start"], prims.params["end"], prims.params["radius"]
        lo, hi = np.minimum(A, B) - r[:, None], np.maximum(A, B) + r[:, None]
        pix, index = _candidates(*_boxes(self.view.intrinsics, lo, hi, w, h), w)
        axis = B - A
        length = np.linalg.norm(axis, axis=1)
        u = axis / length[:, None]
        d, Ai, ui, ri = rays[pix], A[index], u[index], r[index]
        du = np.einsum("ij,ij->i", d, ui)
        Au = np.einsum("ij,ij->i", Ai, ui)
        d_perp = d - du[:, None] * ui
        A_perp = Ai - Au[:, None] * ui
        a = np.einsum("ij,ij->i", d_perp, d_perp)
        b = np.einsum("ij,ij->i", d_perp, A_perp)
        disc = b * b - a * (np.einsum("ij,ij->i", A_perp, A_perp) - ri * ri)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(disc > 0, (b - np.sqrt(np.maximum(disc, 0.0))) / a, np.inf)
        s = t * du - Au
        overlap = 0.6 * ri  # segments overlap a little so bends leave no cracks
        hit = np.isfinite(t) & (t > NEAR_CLIP) & (s > -overlap) & (s < length[index] + overlap)
        pix, index, t, s = pix[hit], index[hit], t[hit], s[hit]

        def normals(win: BoolArray) -> FloatArray:
            i = index[win]
            q = t[win, None] * rays[pix[win]] - A[i] - s[win, None] * u[i]
            return q / np.linalg.norm(q, axis=1, keepdims=True)

        return _Hits(pix, t, index, normals)

    def _hit_discs(self, rays: FloatArray, w: int, h: int) -> _Hits:
        prims = self.discs
        c, u, v = prims.params["centre"], prims.params["u"], prims.params["v"]
        su, sv = prims.params["semi_u"], prims.params["semi_v"]
        extent = np.abs(u) * su[:, None] + np.abs(v) * sv[:, None]
        pix, index = _candidates(*_boxes(self.view.intrinsics, c - extent, c + extent, w, h), w)
        n = np.cross(u, v)
        d, ci, ni = rays[pix], c[index], n[index]
        dn = np.einsum("ij,ij->i", d, ni)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.einsum("ij,ij->i", ci, ni) / dn
        p = t[:, None] * d - ci
        a = np.einsum("ij,ij->i", p, u[index]) / su[index]
        b = np.einsum("ij,ij->i", p, v[index]) / sv[index]
        hit = np.isfinite(t) & (t > NEAR_CLIP) & (a * a + b * b < 1.0)
        pix, index, t = pix[hit], index[hit], t[hit]
        facing = -np.sign(dn[hit])  # the side of the leaf that faces the camera

        def normals(win: BoolArray) -> FloatArray:
            return n[index[win]] * facing[win, None]

        return _Hits(pix, t, index, normals)


class _Hits(NamedTuple):
    """Ray hits of one kind of primitive: pixel, depth, primitive, and their normals on demand."""

    pix: IntArray
    t: FloatArray
    primitive: IntArray
    normals: Callable[[BoolArray], FloatArray]


@functools.lru_cache(maxsize=8)
def _rays(intr: CameraIntrinsics) -> FloatArray:
    """(H*W, 3) ray of every pixel, scaled so that its z is 1 (so the ray parameter is the depth)."""
    xy = pixel_rays(intr).reshape(-1, 2)
    rays = np.column_stack((xy, np.ones(len(xy))))
    rays.flags.writeable = False
    return rays


@functools.lru_cache(maxsize=8)
def _world_rays(intr: CameraIntrinsics, rotation: bytes) -> FloatArray:
    """(3, H*W) base-frame x, y, z of every pixel's ray (unit depth) for a camera rotation (its bytes)."""
    R = np.frombuffer(rotation, dtype=np.float64).reshape(3, 3)
    out = R @ _rays(intr).T
    out.flags.writeable = False
    return out


_SRGB = np.clip(
    np.where((levels := np.linspace(0.0, 1.0, 4096)) <= 0.0031308, 12.92 * levels, 1.055 * levels ** (1 / 2.4) - 0.055)
    * 255.0
    + 0.5,
    0,
    255,
).astype(np.uint8)


def _to_srgb(linear: NDArray[np.floating[Any]]) -> NDArray[np.uint8]:
    """Linear RGB in [0, 1] to 8-bit sRGB through a lookup table."""
    return _SRGB[(np.clip(linear, 0.0, 1.0) * (len(_SRGB) - 1)).astype(np.int32)]


def _empty(shapes: dict[str, tuple[int, ...]]) -> _Primitives:
    return _Primitives(
        {k: np.zeros(s) for k, s in shapes.items()}, np.zeros((0, 3)), np.zeros(0, dtype=np.int64), np.zeros(0)
    )


def _boxes(
    intr: CameraIntrinsics, lo: FloatArray, hi: FloatArray, w: int, h: int
) -> tuple[IntArray, IntArray, IntArray, IntArray]:
    """Pixel boxes [x0, x1) x [y0, y1) holding the projection of each camera-frame box lo-hi.

    Corners are projected with the pinhole model and the box grown by the most the lens distortion
    moves any pixel: a polynomial distortion model means nothing far outside the field of view.
    Boxes reaching in front of the near clip are left empty.
    """
    corners = np.stack(
        [np.column_stack((xs[:, 0], ys[:, 1], zs[:, 2])) for xs in (lo, hi) for ys in (lo, hi) for zs in (lo, hi)],
        axis=1,
    )
    visible = lo[:, 2] > NEAR_CLIP
    corners[~visible] = (0.0, 0.0, 1.0)
    normalised = corners[..., :2] / corners[..., 2:]
    uv = normalised * (intr.fx, intr.fy) + (intr.ppx, intr.ppy)
    # Near the field of view the distortion model holds: project the corners exactly there.
    inside = np.all(np.sum(normalised**2, axis=2) < 1.5 * _max_radius2(intr), axis=1) & visible
    uv[inside] = project_points(intr, corners[inside].reshape(-1, 3)).reshape(-1, 8, 2)
    margin = np.where(inside, 1.0, 1.0 + _distortion_shift(intr))
    x0 = np.clip(np.floor(uv[..., 0].min(axis=1) - margin), 0, w).astype(np.int64)
    x1 = np.clip(np.ceil(uv[..., 0].max(axis=1) + margin) + 1, 0, w).astype(np.int64)
    y0 = np.clip(np.floor(uv[..., 1].min(axis=1) - margin), 0, h).astype(np.int64)
    y1 = np.clip(np.ceil(uv[..., 1].max(axis=1) + margin) + 1, 0, h).astype(np.int64)
    x1[~visible] = x0[~visible]
    return x0, x1, y0, y1


@functools.lru_cache(maxsize=8)
def _max_radius2(intr: CameraIntrinsics) -> float:
    """The largest squared normalised radius of any pixel of the image."""
    rays = pixel_rays(intr)
    return float(np.max(rays[..., 0] ** 2 + rays[..., 1] ** 2))


@functools.lru_cache(maxsize=8)
def _distortion_shift(intr: CameraIntrinsics) -> float:
    """Pixels: how far the distortion moves any pixel of the image from its pinhole position."""
    rays = pixel_rays(intr)
    v, u = np.mgrid[0 : intr.height, 0 : intr.width]
    du = rays[..., 0] * intr.fx + intr.ppx - u
    dv = rays[..., 1] * intr.fy + intr.ppy - v
    return float(np.sqrt(du * du + dv * dv).max())


def _candidates(x0: IntArray, x1: IntArray, y0: IntArray, y1: IntArray, w: int) -> tuple[IntArray, IntArray]:
    """Every (flat pixel index, primitive index) pair inside the primitives' boxes."""
    bw, bh = np.maximum(x1 - x0, 0), np.maximum(y1 - y0, 0)
    area = bw * bh
    index = np.repeat(np.arange(len(area)), area)
    offset = np.arange(int(area.sum())) - np.repeat(np.cumsum(area) - area, area)
    col = x0[index] + offset % np.maximum(bw[index], 1)
    row = y0[index] + offset // np.maximum(bw[index], 1)
    return row * w + col, index


def _value_noise_2d(a: FloatArray, b: FloatArray, frequency: float) -> NDArray[np.float32]:
    """`_value_noise` on a plane's two coordinates."""
    ia, ib = np.floor(a * frequency).astype(np.int64), np.floor(b * frequency).astype(np.int64)
    hashed = (ia * 73856093) ^ (ib * 19349663)
    return ((hashed & 0xFFFF) / 32767.5 - 1.0).astype(np.float32)


def _value_noise(points: FloatArray, frequency: float) -> FloatArray:
    """A cheap, deterministic texture in [-1, 1] from 3-D positions (a hash of the point's lattice cell)."""
    cell = np.floor(points * frequency).astype(np.int64)
    hashed = (cell[:, 0] * 73856093) ^ (cell[:, 1] * 19349663) ^ (cell[:, 2] * 83492791)
    return ((hashed & 0xFFFF) / 32767.5 - 1.0).astype(np.float32)
