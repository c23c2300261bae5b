"""The simulated greenhouse: seeded high-wire tomato rows in front of the arm, and their ground truth.

Layout (the arm's base frame, metres, z up). One row of stems runs along x about 0.6 m in front of the
base (along -y). Each stem hangs from the crop wire (z 1.6-2.0) to the ground (z = -0.8) with a lean, a
bow and, for some neighbours, a lean that makes them converge lower down; its truth is a `StemCurve`
(quartics x(z), y(z) over the whole length, radius 4-8 mm), the geometry the renderer and the bench's
truth use. A truss hangs from a peduncle that leaves its stem towards the aisle; the cutting point on
the peduncle (the pick point) is 75-105 mm from that stem's axis, so the truss (4-10 fruits of radius
15-30 mm) hangs clear under it. Leaves are pruned below and around the ripe trusses; a few remain
higher up as distractors.

Pick points lie 0.45-0.66 m from the base's z axis horizontally, within 35 degrees of -y, 0.05-0.40 m
high for ripe trusses (0.05-0.50 m for unripe ones, which ripen later higher up): the band the default
i3 with its 0.24 m tool reaches with the approach axis horizontal, as a cart parked beside the row
puts it. Whether a truss can be picked is not decided here: the bench's truth
(`harvestd.benchmarking.truth`) searches the true stems for that, with nothing of the planner's.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from harvestd.config import Config
from harvestd.vision.point_cloud import CropBox
from harvestd.vision.stems import StemCurve
from sim_drivers.stem_cloud import sample_stem_cloud

FloatArray = NDArray[np.float64]
Vec3 = tuple[float, float, float]

GROUND_Z = -0.8
WIRE_Z = (1.6, 2.0)
ROW_Y = (-0.66, -0.56)  # the row's centre line at pick height
STEM_RADIUS = (0.004, 0.008)
PICK_DISTANCE = (0.45, 0.66)  # horizontal distance of a pick point from the base's z axis
PICK_BEARING = math.radians(35.0)  # |bearing| of a pick point from -y
RIPE_HEIGHT = (0.05, 0.40)
UNRIPE_HEIGHT = (0.05, 0.50)
PEDUNCLE_REACH = (0.075, 0.105)  # pick point to its stem's axis, horizontally
NEAR_STEM = 0.12  # the pick point lies within this of 1-4 stems (horizontally, at its height)
MAX_NEAR_STEMS = 4
FRUITS = (4, 10)
FRUIT_RADIUS = (0.015, 0.030)
TRUSS_CLEARANCE = 0.005  # fruits to any stem surface, at least
RIPENESS_RIPE = 0.7  # trusses at or above this are ripe (harvest targets)

_Z_REF = 0.25  # the stems' reference height, in the pick band
_ROW_X = (-1.1, 1.1)
_TRUSS_ATTEMPTS = 40
_MAX_LEAN = 0.45  # dx/dz: no stem leans more than ~24 degrees
_CANDIDATES = 512  # candidate pick points drawn at once per truss
_NEAR_STEM_ODDS = (0.25, 0.35, 0.25, 0.15)  # target count of stems within NEAR_STEM: 1, 2, 3, 4
_SCENE_ATTEMPTS = 50


@dataclass(frozen=True)
class Truss:
    stem_index: int
    pick_point: Vec3
    ripe: bool
    ripeness: float  # 0 green, 1 fully red; per-fruit colour varies around it
    fruit_centres: tuple[Vec3, ...]
    fruit_radii: tuple[float, ...]
    fruit_ripeness: tuple[float, ...]
    peduncle: tuple[Vec3, ...]  # polyline: stem junction, arch, pick point, knuckle, rachis down the truss
    peduncle_radius: float

    def fruit_array(self) -> tuple[FloatArray, FloatArray]:
        """Fruit centres (n, 3) and radii (n,)."""
        return np.array(self.fruit_centres), np.array(self.fruit_radii)

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class Leaflet:
    """A flat ellipse: centre, two in-plane unit axes and their semi-lengths."""

    centre: Vec3
    axis_u: Vec3
    axis_v: Vec3
    semi_u: float
    semi_v: float


@dataclass(frozen=True)
class Leaf:
    stem_index: int
    midrib: tuple[Vec3, ...]
    leaflets: tuple[Leaflet, ...]


@dataclass(frozen=True)
class Lighting:
    """Per-scene light for the renderer: direction towards the sun (base frame), levels, colour cast."""

    direction: Vec3
    ambient: float
    diffuse: float
    white_balance: Vec3


@dataclass(frozen=True)
class Greenhouse:
    seed: int
    stems: tuple[StemCurve, ...]
    trusses: tuple[Truss, ...]
    leaves: tuple[Leaf, ...]
    lighting: Lighting
    ground_z: float = GROUND_Z
    wire_z: float = WIRE_Z[0]
    row_y: float = ROW_Y[0]
    picked: frozenset[int] = field(default_factory=frozenset)

    @property
    def pick_points(self) -> FloatArray:
        """(n, 3) pick points of all trusses, picked or not (indices stay stable)."""
        return np.array([t.pick_point for t in self.trusses]).reshape(-1, 3)

    def present(self) -> Iterator[tuple[int, Truss]]:
        """(index, truss) of the trusses still on the plants."""
        return ((i, t) for i, t in enumerate(self.trusses) if i not in self.picked)

    def without_truss(self, index: int) -> Greenhouse:
        """The same greenhouse after truss `index` was picked."""
        if not 0 <= index < len(self.trusses):
            raise IndexError(f"truss {index} does not exist: the scene has {len(self.trusses)}")
        return dataclasses.replace(self, picked=self.picked | {index})

    def to_json(self) -> dict[str, Any]:
        return {
            "seed": self.seed,
            "stems": [s.to_json() for s in self.stems],
            "trusses": [t.to_json() for t in self.trusses],
            "picked": sorted(self.picked),
        }


@dataclass(frozen=True, eq=False)
class PickScene:
    """One benchmark scene: a ripe truss of a greenhouse and the cloud around it."""

    seed: int
    greenhouse: Greenhouse
    truss_index: int
    pick_point: FloatArray
    cloud: FloatArray
    q_init: FloatArray
    place_point: FloatArray
    robot: str

    @property
    def truss(self) -> Truss:
        return self.greenhouse.trusses[self.truss_index]

    @property
    def near_stems(self) -> int:
        """How many stems lie within NEAR_STEM of the pick point."""
        return len(stems_near(self.greenhouse.stems, self.pick_point))

    def to_scene_json(self) -> dict[str, Any]:
        """The scene file (input of `harvestd plan`, `docs/formats.md`)."""
        return {
            "version": 1,
            "robot": self.robot,
            "q_init": [float(v) for v in self.q_init],
            "pick_point": [float(v) for v in self.pick_point],
            "place_point": [float(v) for v in self.place_point],
            "cloud": np.round(self.cloud, 5).tolist(),
        }


def generate_greenhouse(seed: int, trusses: int = 6, config: Config | None = None) -> Greenhouse:
    """A seeded scene: the same seed gives the same greenhouse, bit for bit."""
    if trusses < 1:
        raise ValueError(f"a greenhouse needs at least one truss, got {trusses}")
    config = config or Config()
    rng = np.random.default_rng(seed)
    for _ in range(_SCENE_ATTEMPTS):
        stems, row_y, wire_z = _stems(rng)
        placed = _trusses(rng, stems, trusses, config)
        if placed is not None:
            return Greenhouse(
                seed=seed,
                stems=stems,
                trusses=placed,
                leaves=_leaves(rng, stems, placed),
                lighting=_lighting(rng),
                wire_z=wire_z,
                row_y=row_y,
            )
    raise RuntimeError(f"seed {seed}: no greenhouse with room for {trusses} trusses in {_SCENE_ATTEMPTS} attempts")


def pick_scene(seed: int, config: Config | None = None) -> PickScene:
    """The benchmark scene of `seed`: one ripe truss of the seed's greenhouse, chosen by the seed."""
    config = config or Config()
    greenhouse = generate_greenhouse(seed, config.scene.trusses, config)
    rng = np.random.default_rng([seed, 1])
    # Seeds spread over the scene's range of difficulty: a drawn quantile of the ripe trusses ranked by how
    # crowded they are.
    candidates = sorted(
        (i for i, t in greenhouse.present() if t.ripe),
        key=lambda i: _difficulty(greenhouse, greenhouse.trusses[i]),
    )
    index = candidates[min(int(rng.uniform() * len(candidates)), len(candidates) - 1)]
    pick = np.array(greenhouse.trusses[index].pick_point)
    cloud = sample_stem_cloud(
        greenhouse.stems, CropBox.around(pick, config.environment), np.array(config.camera.base_from_camera_xyz), rng
    )
    return PickScene(
        seed=seed,
        greenhouse=greenhouse,
        truss_index=index,
        pick_point=pick,
        cloud=cloud,
        q_init=np.radians(config.arm.home_deg),
        place_point=np.array(config.planner.place_point),
        robot=config.arm.model,
    )


def _difficulty(greenhouse: Greenhouse, truss: Truss) -> float:
    """More stems near, and nearer, make a pick harder."""
    pick = np.array(truss.pick_point)
    axis = stem_axes(greenhouse.stems, pick[2:3])[:, 0]
    distance = np.hypot(axis[:, 0] - pick[0], axis[:, 1] - pick[1])
    return float(np.sum(np.clip(1.0 - distance / (2.0 * NEAR_STEM), 0.0, 1.0)))


def stems_near(stems: tuple[StemCurve, ...], point: FloatArray, radius: float = NEAR_STEM) -> list[int]:
    """Indices of the stems whose axis passes within `radius` of `point` horizontally, at its height."""
    axis = stem_axes(stems, np.array([point[2]]))[:, 0]
    return np.flatnonzero(np.hypot(axis[:, 0] - point[0], axis[:, 1] - point[1]) < radius).tolist()


def stem_axes(stems: tuple[StemCurve, ...], z: FloatArray) -> FloatArray:
    """(stems, len(z), 3) axis points of every stem at heights `z`: `StemCurve.centre`, all stems at once."""
    if not stems:
        return np.zeros((0, np.size(z), 3))
    coef = np.array([(s.coef_x, s.coef_y) for s in stems])  # (S, 2, 5)
    lo = np.array([s.z_range[0] for s in stems])[:, None]
    hi = np.array([s.z_range[1] for s in stems])[:, None]
    inside = np.clip(np.asarray(z, dtype=float)[None], lo, hi)  # (S, n)
    powers = np.ones((*inside.shape, 5))  # (S, n, 5): 1, z, z^2, z^3, z^4
    for k in range(1, 5):
        powers[..., k] = powers[..., k - 1] * inside
    slopes = powers[..., :4] * np.arange(1, 5)
    value = powers @ coef.transpose(0, 2, 1)  # (S, n, 2)
    slope = slopes @ coef[:, :, 1:].transpose(0, 2, 1)
    xy = value + (np.asarray(z)[None] - inside)[..., None] * slope
    return np.concatenate((xy, np.broadcast_to(np.asarray(z, dtype=float), inside.shape)[..., None]), axis=-1)


def stem_points(stems: tuple[StemCurve, ...], z_lo: float, z_hi: float, step: float = 0.005) -> FloatArray:
    """Axis samples of every stem between two heights, with the stem radius as a 4th column."""
    z = np.arange(z_lo, z_hi + step, step)
    axes = stem_axes(stems, z)
    radii = np.broadcast_to(np.array([s.radius for s in stems])[:, None, None], (*axes.shape[:2], 1))
    return np.concatenate((axes, radii), axis=-1).reshape(-1, 4)


# Stems


def _stems(rng: np.random.Generator) -> tuple[tuple[StemCurve, ...], float, float]:
    """A row of stems along x; in most houses a staggered double row (stems alternately in front and behind)."""
    row_y = rng.uniform(*ROW_Y)
    wire_z = rng.uniform(*WIRE_Z)
    mean_gap = rng.uniform(0.08, 0.18)  # along x between consecutive stems: planting density varies
    stagger = rng.uniform(0.05, 0.10) if rng.random() < 0.7 else 0.0
    row_lean = rng.uniform(-0.10, 0.10)  # lowered stems lean along the row together
    xs = [_ROW_X[0] + rng.uniform(0.0, 0.2)]
    while xs[-1] < _ROW_X[1]:
        xs.append(xs[-1] + mean_gap * rng.uniform(0.6, 1.4))
    z = np.linspace(GROUND_Z, wire_z, 60)
    s = z - _Z_REF
    bow_shape = np.sin(np.pi * (z - GROUND_Z) / (wire_z - GROUND_Z))
    stems = []
    leans: list[FloatArray] = []
    for k, x0 in enumerate(xs):
        if k >= 2 and rng.random() < 0.35:  # converges below the pick band with its neighbour in the same line
            lean = leans[k - 2] + (rng.uniform(0.15, 0.40), rng.normal(0.0, 0.03))
        else:
            lean = np.array([row_lean + rng.normal(0.0, 0.05), rng.normal(0.0, 0.03)])
        lean[0] = np.clip(lean[0], -_MAX_LEAN, _MAX_LEAN)
        leans.append(lean)
        y0 = row_y + (stagger if k % 2 else -stagger) + rng.uniform(-0.025, 0.025)
        x = x0 + lean[0] * s + rng.normal(0.0, 0.04) * bow_shape
        y = y0 + lean[1] * s + rng.normal(0.0, 0.02) * bow_shape
        stems.append(
            StemCurve(
                coef_x=_quartic(z, x),
                coef_y=_quartic(z, y),
                z_range=(GROUND_Z, float(wire_z)),
                radius=float(rng.uniform(*STEM_RADIUS)),
            )
        )
    return tuple(stems), float(row_y), float(wire_z)


def _quartic(z: FloatArray, values: FloatArray) -> tuple[float, float, float, float, float]:
    c = np.polynomial.polynomial.polyfit(z, values, 4)
    return (float(c[0]), float(c[1]), float(c[2]), float(c[3]), float(c[4]))


# Trusses


def _trusses(
    rng: np.random.Generator, stems: tuple[StemCurve, ...], count: int, config: Config
) -> tuple[Truss, ...] | None:
    n_ripe = 1 if count == 1 else int(np.clip(round(count * rng.uniform(0.45, 0.7)), 1, count - 1))
    ripe_flags = [True] * n_ripe + [False] * (count - n_ripe)
    rng.shuffle(ripe_flags)
    placed: list[Truss] = []
    for ripe in ripe_flags:
        truss = None
        for _ in range(_TRUSS_ATTEMPTS):
            truss = _try_truss(rng, stems, ripe, placed, config)
            if truss is not None:
                break
        if truss is None:
            return None
        placed.append(truss)
    return tuple(placed)


def _try_truss(
    rng: np.random.Generator,
    stems: tuple[StemCurve, ...],
    ripe: bool,
    placed: list[Truss],
    config: Config,
) -> Truss | None:
    """One truss from a batch of candidate pick points, drawn for a target number of near stems."""
    tool = config.tool
    n = _CANDIDATES
    z = rng.uniform(*(RIPE_HEIGHT if ripe else UNRIPE_HEIGHT), n)
    stem_index = rng.integers(len(stems), size=n)
    # Peduncles mostly face the aisle (+y); some run along the row or reach behind the stem.
    heading = np.clip(rng.normal(0.0, math.radians(50.0), n), -math.radians(110.0), math.radians(110.0))
    out = np.column_stack((np.sin(heading), np.cos(heading), np.zeros(n)))
    axes = stem_axes(stems, z)  # (S, n, 3)
    pick = axes[stem_index, np.arange(n)] + rng.uniform(*PEDUNCLE_REACH, (n, 1)) * out
    distance = np.hypot(pick[:, 0], pick[:, 1])
    bearing = np.abs(np.arctan2(pick[:, 0], -pick[:, 1]))
    near = (np.hypot(axes[..., 0] - pick[:, 0], axes[..., 1] - pick[:, 1]) < NEAR_STEM).sum(axis=0)
    ok = (
        (distance >= PICK_DISTANCE[0])
        & (distance <= PICK_DISTANCE[1])
        & (bearing <= PICK_BEARING)
        & (near <= MAX_NEAR_STEMS)
    )
    # The truss under the pick point clears every stem (checked on the candidates left, at 10 heights).
    rest = np.flatnonzero(ok)
    heights = np.linspace(tool.truss_top, tool.truss_bottom, 10)
    below = stem_axes(stems, (z[rest, None] - heights).ravel()).reshape(len(stems), len(rest), len(heights), 3)
    radii = np.array([st.radius for st in stems])[:, None, None]
    gap = np.hypot(below[..., 0] - pick[rest, None, 0], below[..., 1] - pick[rest, None, 1]) - radii
    ok[rest] = gap.min(axis=(0, 2)) >= tool.truss_radius + TRUSS_CLEARANCE + 0.002
    for other in placed:
        other_pick = np.array(other.pick_point)
        apart = np.hypot(pick[:, 0] - other_pick[0], pick[:, 1] - other_pick[1])
        ok &= (apart >= 2 * tool.truss_radius + 0.005) | (np.abs(z - other_pick[2]) >= tool.truss_bottom + 0.05)
    if not ok.any():
        return None
    target = rng.choice(np.arange(1, MAX_NEAR_STEMS + 1), p=_NEAR_STEM_ODDS)
    ok_near = near[ok]
    best = ok_near[np.argmin(np.abs(ok_near - target))]
    chosen = int(rng.choice(np.flatnonzero(ok)[ok_near == best]))
    point, direction, stem = pick[chosen], out[chosen], stems[int(stem_index[chosen])]
    if _clearance_below(stems, point, tool.truss_top, tool.truss_bottom) < tool.truss_radius + TRUSS_CLEARANCE:
        return None
    fruits = _fruits(rng, point, tool.truss_radius, tool.truss_top, tool.truss_bottom)
    if fruits is None:
        return None
    centres, fruit_radii = fruits
    if ripe:
        ripeness = rng.uniform(RIPENESS_RIPE + 0.05, 1.0)
    else:  # green, or turning
        ripeness = rng.uniform(0.0, 0.25) if rng.random() < 0.6 else rng.uniform(0.3, 0.6)
    # The fruits nearest the stem ripen first: ripeness falls off down the truss.
    drop = (point[2] - centres[:, 2]) / tool.truss_bottom
    fruit_ripeness = np.clip(ripeness + 0.12 - 0.25 * drop + rng.normal(0.0, 0.05, len(fruit_radii)), 0.0, 1.0)
    return Truss(
        stem_index=int(stem_index[chosen]),
        pick_point=_vec(point),
        ripe=ripe,
        ripeness=float(ripeness),
        fruit_centres=tuple(_vec(c) for c in centres),
        fruit_radii=tuple(float(r) for r in fruit_radii),
        fruit_ripeness=tuple(float(r) for r in fruit_ripeness),
        peduncle=_peduncle(rng, stem, point, direction, centres),
        peduncle_radius=float(rng.uniform(0.0025, 0.0035)),
    )


def _clearance_below(stems: tuple[StemCurve, ...], pick: FloatArray, top: float, bottom: float) -> float:
    """Horizontal distance from the vertical line under `pick` to the nearest stem surface over the truss."""
    axis = stem_points(stems, pick[2] - bottom, pick[2] - top)
    return float(np.min(np.hypot(axis[:, 0] - pick[0], axis[:, 1] - pick[1]) - axis[:, 3]))


def _fruits(
    rng: np.random.Generator, pick: FloatArray, envelope: float, top: float, bottom: float
) -> tuple[FloatArray, FloatArray] | None:
    """Fruits packed under the pick point inside the truss envelope (a vertical cylinder), top first."""
    count = int(rng.integers(FRUITS[0], FRUITS[1] + 1))
    mean = rng.uniform(FRUIT_RADIUS[0], min(FRUIT_RADIUS[1], 0.030 * (5.0 / count) ** (1.0 / 3.0)))
    radii = np.clip(mean * rng.uniform(0.85, 1.12, count), *FRUIT_RADIUS)
    centres: list[FloatArray] = []
    for k, r in enumerate(radii):
        z = pick[2] - rng.uniform(top + r, bottom - r, 64)
        angle = k * math.radians(137.5) + rng.normal(0.0, 0.4, 64)
        rho = rng.uniform(0.0, envelope - TRUSS_CLEARANCE - r, 64)
        candidates = np.column_stack((pick[0] + rho * np.cos(angle), pick[1] + rho * np.sin(angle), z))
        if centres:
            placed = np.array(centres)
            gap = np.linalg.norm(candidates[:, None] - placed[None], axis=2) - radii[: len(centres)] - r
            candidates = candidates[(gap > -0.1 * r).all(axis=1)]
        if not len(candidates):
            if k < FRUITS[0]:
                return None
            radii = radii[:k]
            break
        centres.append(candidates[np.argmax(candidates[:, 2])])  # the highest: fruits pack up under the stalk
    return np.array(centres), np.asarray(radii)


def _peduncle(
    rng: np.random.Generator, stem: StemCurve, pick: FloatArray, out: FloatArray, centres: FloatArray
) -> tuple[Vec3, ...]:
    """From the stem junction, arching out through the pick point, to a rachis down through the fruits."""
    z_junction = pick[2] + rng.uniform(0.01, 0.04)
    junction = stem.centre(z_junction) + stem.radius * out
    arch = 0.5 * (junction + pick) + np.array([0.0, 0.0, rng.uniform(0.005, 0.02)])
    knuckle = pick + 0.012 * out - np.array([0.0, 0.0, 0.008])
    lowest = centres[np.argmin(centres[:, 2])]
    rachis = [knuckle + t * (lowest - knuckle) for t in (0.35, 0.7, 0.9)]
    return tuple(_vec(p) for p in (junction, arch, pick, knuckle, *rachis))


# Leaves and light


def _leaves(rng: np.random.Generator, stems: tuple[StemCurve, ...], trusses: tuple[Truss, ...]) -> tuple[Leaf, ...]:
    """Leaves above the harvest zone; lower ones only where no ripe truss is near (pruned there)."""
    ripe_points = np.array([t.pick_point for t in trusses if t.ripe]).reshape(-1, 3)
    leaves = []
    for index, stem in enumerate(stems):
        for _ in range(int(rng.integers(1, 3))):
            z = rng.uniform(0.75, 1.5)
            leaves.append(leaf(rng, index, stem, z))
        if rng.random() < 0.35:
            z = rng.uniform(0.45, 0.7)
            base = stem.centre(z)
            near = np.hypot(ripe_points[:, 0] - base[0], ripe_points[:, 1] - base[1]) < 0.45
            if not np.any(near & (ripe_points[:, 2] > z - 0.6)):
                leaves.append(leaf(rng, index, stem, z))
    return tuple(leaves)


def leaf(rng: np.random.Generator, stem_index: int, stem: StemCurve, z: float) -> Leaf:
    """A compound leaf leaving `stem` at height `z` in a random direction, drooping."""
    heading = rng.uniform(-math.pi, math.pi)
    out = np.array([math.cos(heading), math.sin(heading), 0.0])
    side = np.array([-out[1], out[0], 0.0])
    length = rng.uniform(0.28, 0.45)
    base = stem.centre(z)
    t = np.linspace(0.0, 1.0, 6)
    midrib = base + np.outer(t * length, out) + np.outer(length * (0.35 * t - 0.65 * t * t), [0.0, 0.0, 1.0])
    leaflets = []
    for k in range(1, 6):
        along = midrib[min(k + 1, 5)] - midrib[k - 1]
        along /= np.linalg.norm(along)
        semi_u, semi_v = rng.uniform(0.035, 0.06), rng.uniform(0.018, 0.03)
        if k == 5:  # the terminal leaflet continues the midrib
            leaflets.append(
                Leaflet(_vec(midrib[k] + 0.6 * semi_u * along), _vec(along), _vec(side), float(semi_u), float(semi_v))
            )
            continue
        for sign in (1.0, -1.0):
            u = sign * side + rng.uniform(0.2, 0.6) * along + np.array([0.0, 0.0, rng.uniform(-0.4, 0.1)])
            u /= np.linalg.norm(u)
            v = along - (along @ u) * u
            v /= np.linalg.norm(v)
            centre = midrib[k] + 0.85 * semi_u * u
            leaflets.append(Leaflet(_vec(centre), _vec(u), _vec(v), float(semi_u), float(semi_v)))
    return Leaf(stem_index=stem_index, midrib=tuple(_vec(p) for p in midrib), leaflets=tuple(leaflets))


def _lighting(rng: np.random.Generator) -> Lighting:
    elevation = rng.uniform(math.radians(35.0), math.radians(80.0))
    azimuth = rng.uniform(-math.pi, math.pi)
    direction = (
        math.cos(elevation) * math.cos(azimuth),
        math.cos(elevation) * math.sin(azimuth),
        math.sin(elevation),
    )
    balance = 1.0 + rng.normal(0.0, 0.04, 3)
    return Lighting(
        direction=direction,
        ambient=float(rng.uniform(0.35, 0.55)),
        diffuse=float(rng.uniform(0.45, 0.7)),
        white_balance=_vec(balance / balance.mean()),
    )


def _vec(v: Any) -> Vec3:
    return (float(v[0]), float(v[1]), float(v[2]))
