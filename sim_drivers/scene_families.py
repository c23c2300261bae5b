"""Bench scenes in families that stress the planner where the greenhouse rarely does.

Each seed makes one scene of the family `FAMILIES[seed % len(FAMILIES)]`: true stems (full length,
ground to wire), a pick point with the truss hanging clear under it, the cloud a camera sees around
it, and the arm's start. The families:

- `open`: the truss's own stem behind it, the neighbours well to the sides, nothing in front;
- `stem_in_front`: a stem 8-12 cm in front of the pick point and one close on one side, so the way in
  and out leads through the gap on the other side, 30-60 degrees off the straight line;
- `converging`: two stems in front of the truss that converge below it, and the sides closed: the
  truss gets out only lifted by `lift` (0.2-0.3 m) first, as in the paper's Fig. 8;
- `edge_of_reach`: an open truss where only one of the tool's two ways up reaches it;
- `other_start`: a greenhouse truss, the arm starting where another job left it (the place pose in
  any posture, an observation pose in front of the row, another truss's pick pose);
- `gripper_not_truss`, `blocked`, `out_of_reach`: built to admit no pick: a cage of parallel stems
  with gaps the gripper fits but the truss does not, a cage the gripper does not fit either, a pick
  point beyond the arm's reach;
- `greenhouse`: today's `greenhouse.pick_scene`.

The families only arrange the stems; whether a pick exists is for the bench's truth to find. Stems
take other shapes than the greenhouse's: S-bends, strong leans, thicker stems. Clouds carry 1.5-3 %
outliers and up to 40 % more depth noise than the greenhouse's.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

import numpy as np
from numpy.typing import NDArray

from harvestd.benchmarking.truth.arm import LENGTHS, TruthArm, horizontal_rotation
from harvestd.benchmarking.truth.world import ToolShape, TruthWorld
from harvestd.config import Config
from harvestd.vision.point_cloud import CropBox
from harvestd.vision.stems import StemCurve, quartic
from sim_drivers.greenhouse import GROUND_Z, WIRE_Z, Greenhouse, pick_scene
from sim_drivers.stem_cloud import OUTLIER_FRACTION, RANGE_NOISE, sample_stem_cloud

FloatArray = NDArray[np.float64]


class SceneFamily(StrEnum):
    OPEN = "open"
    STEM_IN_FRONT = "stem_in_front"
    CONVERGING = "converging"
    EDGE_OF_REACH = "edge_of_reach"
    OTHER_START = "other_start"
    GRIPPER_NOT_TRUSS = "gripper_not_truss"
    BLOCKED = "blocked"
    OUT_OF_REACH = "out_of_reach"
    GREENHOUSE = "greenhouse"

    @property
    def built_infeasible(self) -> bool:
        """Built to admit no pick (the truth must still prove it)."""
        return self in (SceneFamily.GRIPPER_NOT_TRUSS, SceneFamily.BLOCKED, SceneFamily.OUT_OF_REACH)


FAMILIES = tuple(SceneFamily)

_ATTEMPTS = 200
_TRUSS_CLEARANCE = 0.012  # m: the hanging truss keeps at least this from every stem
_PEDUNCLE = (0.075, 0.105)  # m: pick point to its own stem's axis
_ROW_Y = (-0.68, -0.55)


@dataclass(frozen=True, eq=False)
class BenchScene:
    """One bench problem: true stems, the pick, the cloud around it, the start and the place point."""

    seed: int
    family: SceneFamily
    stems: tuple[StemCurve, ...]
    ground_z: float
    pick_point: FloatArray
    cloud: FloatArray
    q_init: FloatArray
    place_point: FloatArray
    robot: str

    def to_scene_json(self) -> dict[str, Any]:
        """The scene file of `harvestd plan` (docs/formats.md), with the family beside it."""
        return {
            "version": 1,
            "robot": self.robot,
            "family": self.family.value,
            "q_init": [float(v) for v in self.q_init],
            "pick_point": [float(v) for v in self.pick_point],
            "place_point": [float(v) for v in self.place_point],
            "cloud": np.round(self.cloud, 5).tolist(),
        }


def bench_scene(seed: int, config: Config | None = None) -> BenchScene:
    """The scene of `seed`, of the family `FAMILIES[seed % len(FAMILIES)]`."""
    config = config or Config()
    family = FAMILIES[seed % len(FAMILIES)]
    if family in (SceneFamily.GREENHOUSE, SceneFamily.OTHER_START):
        return _from_greenhouse(seed, family, config)
    rng = np.random.default_rng([seed, 12])
    build = _BUILDERS[family]
    for _ in range(_ATTEMPTS):
        built = build(rng, config)
        if built is None:
            continue
        stems, pick = built
        stems = stems + _background(rng, pick, stems)
        if _truss_clearance(stems, pick, config) >= _TRUSS_CLEARANCE:
            return _scene(seed, family, stems, pick, np.radians(config.arm.home_deg), config, rng)
    raise RuntimeError(f"seed {seed}: no {family.value} scene in {_ATTEMPTS} attempts")


# Stems


def _stem(
    rng: np.random.Generator,
    at: FloatArray,
    lean: tuple[float, float],
    radius: float,
    wire: float,
    bow: float = 0.0,
) -> StemCurve:
    """A stem from the ground to the wire through `at` (x, y, z), leaning `lean` (dx/dz, dy/dz), bowed by
    up to `bow` metres in an arc or an S, fitted by quartics and shifted to pass exactly through `at`."""
    z = np.linspace(GROUND_Z, wire, 60)
    s = z - at[2]
    phase = (z - GROUND_Z) / (wire - GROUND_Z)
    shape = np.sin(np.pi * phase) if rng.random() < 0.6 else np.sin(2.0 * np.pi * phase)
    x = at[0] + lean[0] * s + rng.uniform(-bow, bow) * shape
    y = at[1] + lean[1] * s + rng.uniform(-bow, bow) * shape
    coef_x = np.polynomial.polynomial.polyfit(z, x, 4)
    coef_y = np.polynomial.polynomial.polyfit(z, y, 4)
    coef_x[0] += at[0] - np.polynomial.polynomial.polyval(at[2], coef_x)
    coef_y[0] += at[1] - np.polynomial.polynomial.polyval(at[2], coef_y)
    return StemCurve(
        coef_x=quartic(coef_x),
        coef_y=quartic(coef_y),
        z_range=(GROUND_Z, float(wire)),
        radius=float(radius),
    )


def _radius(rng: np.random.Generator) -> float:
    return float(rng.uniform(0.004, 0.012) if rng.random() < 0.3 else rng.uniform(0.004, 0.008))


def _lean(rng: np.random.Generator, strong: bool = False) -> tuple[float, float]:
    spread = 0.35 if strong else 0.08
    return float(rng.uniform(-spread, spread)), float(rng.normal(0.0, 0.03))


def _pick_point(rng: np.random.Generator, distance: tuple[float, float], height: tuple[float, float]) -> FloatArray:
    d, bearing = rng.uniform(*distance), rng.uniform(-math.radians(35.0), math.radians(35.0))
    return np.array([d * math.sin(bearing), -d * math.cos(bearing), rng.uniform(*height)])


def _frame(pick: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Horizontal unit vectors at the pick point: towards the base, and to its left seen from the base."""
    towards = -pick[:2] / np.linalg.norm(pick[:2])
    return np.array([towards[0], towards[1], 0.0]), np.array([-towards[1], towards[0], 0.0])


def _own_stem(rng: np.random.Generator, pick: FloatArray, wire: float, strong: bool = False) -> StemCurve:
    """The truss's own stem, behind the pick point (away from the base) by the peduncle's reach."""
    front, left = _frame(pick)
    heading = rng.uniform(-math.radians(40.0), math.radians(40.0))
    out = math.cos(heading) * front + math.sin(heading) * left
    return _stem(rng, pick - rng.uniform(*_PEDUNCLE) * out, _lean(rng, strong), _radius(rng), wire, 0.03)


def _background(rng: np.random.Generator, pick: FloatArray, local: tuple[StemCurve, ...]) -> tuple[StemCurve, ...]:
    """The rest of the row: stems along x behind the pick point, none within 0.2 m of it or of a stem placed."""
    wire = local[0].z_range[1]
    row_y = min(float(pick[1]) - 0.08, rng.uniform(*_ROW_Y))
    gap = rng.uniform(0.09, 0.2)
    taken = [np.array(_axis_at(s, pick[2])[:2]) for s in local] + [pick[:2]]
    stems = []
    x = -1.2 + rng.uniform(0.0, gap)
    while x < 1.2:
        at = np.array([x, row_y + rng.uniform(-0.06, 0.06), pick[2]])
        if all(np.linalg.norm(at[:2] - t) >= 0.2 for t in taken):
            stems.append(_stem(rng, at, _lean(rng), _radius(rng), wire, 0.04))
        x += gap * rng.uniform(0.7, 1.3)
    return tuple(stems)


def _axis_at(stem: StemCurve, z: float) -> FloatArray:
    return np.array(
        [
            np.polynomial.polynomial.polyval(z, stem.coef_x),
            np.polynomial.polynomial.polyval(z, stem.coef_y),
            z,
        ]
    )


def _truss_clearance(stems: tuple[StemCurve, ...], pick: FloatArray, config: Config) -> float:
    """The hanging truss's clearance to the stems (its capsule against every stem's axis every 5 mm)."""
    tool = config.tool
    z = np.arange(pick[2] - tool.truss_bottom - tool.truss_radius, pick[2] + 0.01, 0.005)
    worst = math.inf
    for stem in stems:
        axis = np.stack([_axis_at(stem, h) for h in z])
        along = np.clip(axis[:, 2], pick[2] - tool.truss_bottom, pick[2] - tool.truss_top)
        gap = np.hypot(np.hypot(axis[:, 0] - pick[0], axis[:, 1] - pick[1]), axis[:, 2] - along)
        worst = min(worst, float(gap.min()) - stem.radius - tool.truss_radius)
    return worst


# Families that arrange their own stems: each returns the local stems (the own stem first) and the pick.

Built = tuple[tuple[StemCurve, ...], FloatArray] | None


def _open(rng: np.random.Generator, config: Config) -> Built:
    pick = _pick_point(rng, (0.45, 0.66), (0.05, 0.40))
    wire = rng.uniform(*WIRE_Z)
    _, left = _frame(pick)
    own = _own_stem(rng, pick, wire, strong=rng.random() < 0.3)
    sides = tuple(
        _stem(
            rng,
            pick + side * rng.uniform(0.17, 0.26) * left - rng.uniform(0.0, 0.1) * _frame(pick)[0],
            _lean(rng),
            _radius(rng),
            wire,
            0.03,
        )
        for side in (-1.0, 1.0)
    )
    return (own, *sides), pick


def _stem_in_front(rng: np.random.Generator, config: Config) -> Built:
    pick = _pick_point(rng, (0.45, 0.64), (0.05, 0.40))
    wire = rng.uniform(*WIRE_Z)
    front, left = _frame(pick)
    side = rng.choice([-1.0, 1.0])
    own = _own_stem(rng, pick, wire)
    ahead = _stem(
        rng,
        pick + rng.uniform(0.08, 0.12) * front + rng.uniform(-0.015, 0.015) * left,
        _lean(rng),
        _radius(rng),
        wire,
        0.01,
    )
    closed = _stem(
        rng,
        pick + side * rng.uniform(0.09, 0.12) * left + rng.uniform(0.0, 0.06) * front,
        _lean(rng),
        _radius(rng),
        wire,
        0.01,
    )
    far = _stem(
        rng,
        pick - side * rng.uniform(0.24, 0.3) * left - rng.uniform(0.0, 0.05) * front,
        _lean(rng),
        _radius(rng),
        wire,
        0.02,
    )
    return (own, ahead, closed, far), pick


def _converging(rng: np.random.Generator, config: Config) -> Built:
    """Two stems in front converging below, sides closed: out only lifted by `lift` or more."""
    tool = config.tool
    pick = _pick_point(rng, (0.5, 0.62), (0.05, 0.22))
    wire = rng.uniform(*WIRE_Z)
    front, left = _frame(pick)
    radius = rng.uniform(0.004, 0.008)
    lift = rng.uniform(0.2, 0.3)
    narrowing = rng.uniform(0.4, 0.8)  # the stems' separation shrinks by this per metre down
    through = 2.0 * tool.truss_radius + 2.0 * radius + 0.024  # the separation the truss passes with room
    at_pick = through - narrowing * (lift - tool.truss_bottom)
    forward = rng.uniform(0.085, 0.1)
    pair = tuple(  # 12 mm apart in depth, so that where they cross they pass each other
        _stem(
            rng,
            pick + (forward + side * 0.012) * front + side * 0.5 * at_pick * left,
            (float(side * 0.5 * narrowing * left[0]), float(side * 0.5 * narrowing * left[1])),
            radius,
            wire,
        )
        for side in (-1.0, 1.0)
    )
    own = _own_stem(rng, pick, wire)
    # The sides: stems close enough to the front pair and the own stem that no gap there passes the truss.
    sides = tuple(
        _stem(
            rng,
            pick + side * rng.uniform(0.1, 0.115) * left - rng.uniform(0.0, 0.03) * front,
            (0.0, 0.0),
            rng.uniform(0.006, 0.01),
            wire,
        )
        for side in (-1.0, 1.0)
    )
    return (own, *pair, *sides), pick


def _edge_of_reach(rng: np.random.Generator, config: Config) -> Built:
    """An open truss between the two ways up's reach: only the longer one gets there."""
    d1, d2, a2, a3, d5, d6 = LENGTHS[config.arm.model]
    z = rng.uniform(0.05, 0.45)
    c = config.tool.length + d6

    def reach(offset: float) -> float:  # the radial approach's reach with the wrist offset up or down
        rho2 = (a2 + a3) ** 2 - (z - d1 + offset) ** 2
        return c + math.sqrt(max(0.0, rho2) + d2 * d2)

    short, long = sorted((reach(d5), reach(-d5)))
    if long - short < 0.02:
        return None
    distance = rng.uniform(short + 0.005, min(long - 0.01, short + 0.06))
    bearing = rng.uniform(-math.radians(30.0), math.radians(30.0))
    pick = np.array([distance * math.sin(bearing), -distance * math.cos(bearing), z])
    wire = rng.uniform(*WIRE_Z)
    own = _own_stem(rng, pick, wire)
    _, left = _frame(pick)
    sides = tuple(
        _stem(rng, pick + side * rng.uniform(0.18, 0.26) * left, _lean(rng), _radius(rng), wire, 0.02)
        for side in (-1.0, 1.0)
    )
    return (own, *sides), pick


def _cage(rng: np.random.Generator, config: Config, gap: tuple[float, float]) -> Built:
    """Parallel stems round the pick point whose neighbours' surfaces lie `gap` apart (the own stem one of them)."""
    pick = _pick_point(rng, (0.5, 0.64), (0.05, 0.40))
    wire = rng.uniform(*WIRE_Z)
    radius = rng.uniform(0.005, 0.007)
    ring = rng.uniform(0.085, 0.1)
    wanted = rng.uniform(*gap)
    count = max(3, math.ceil(math.pi / math.asin(min(0.99, (wanted + 2 * radius) / (2 * ring)))))
    front, _ = _frame(pick)
    start = math.atan2(-front[1], -front[0]) + rng.uniform(-0.2, 0.2)  # one stem behind: the own stem
    lean = _lean(rng)
    stems = []
    for k in range(count):
        angle = start + 2.0 * math.pi * k / count + rng.uniform(-0.04, 0.04)
        at = pick + ring * np.array([math.cos(angle), math.sin(angle), 0.0])
        stems.append(_stem(rng, at, lean, radius, wire))
    return tuple(stems), pick


def _out_of_reach(rng: np.random.Generator, config: Config) -> Built:
    """An open truss a little beyond the reach bound of `truth.proofs.out_of_reach`."""
    d1, d2, a2, a3, d5, d6 = LENGTHS[config.arm.model]
    z = rng.uniform(0.05, 0.40)
    bound = config.tool.length + d6 + math.sqrt((a2 + a3 + d5) ** 2 + d2 * d2 - (z - d1) ** 2)
    distance = bound + rng.uniform(0.02, 0.12)
    bearing = rng.uniform(-math.radians(35.0), math.radians(35.0))
    pick = np.array([distance * math.sin(bearing), -distance * math.cos(bearing), z])
    wire = rng.uniform(*WIRE_Z)
    own = _own_stem(rng, pick, wire)
    _, left = _frame(pick)
    sides = tuple(_stem(rng, pick + side * 0.2 * left, _lean(rng), _radius(rng), wire, 0.02) for side in (-1.0, 1.0))
    return (own, *sides), pick


_BUILDERS: dict[SceneFamily, Callable[[np.random.Generator, Config], Built]] = {
    SceneFamily.OPEN: _open,
    SceneFamily.STEM_IN_FRONT: _stem_in_front,
    SceneFamily.CONVERGING: _converging,
    SceneFamily.EDGE_OF_REACH: _edge_of_reach,
    SceneFamily.GRIPPER_NOT_TRUSS: lambda rng, config: _cage(rng, config, (0.075, 0.105)),
    SceneFamily.BLOCKED: lambda rng, config: _cage(rng, config, (0.025, 0.05)),
    SceneFamily.OUT_OF_REACH: _out_of_reach,
}


# Scenes


def _scene(
    seed: int,
    family: SceneFamily,
    stems: tuple[StemCurve, ...],
    pick: FloatArray,
    q_init: FloatArray,
    config: Config,
    rng: np.random.Generator,
) -> BenchScene:
    cloud = sample_stem_cloud(
        stems,
        CropBox.around(pick, config.environment),
        np.array(config.camera.base_from_camera_xyz),
        rng,
        range_noise=RANGE_NOISE * rng.uniform(1.0, 1.4),
        outlier_fraction=OUTLIER_FRACTION * rng.uniform(1.0, 2.0),
    )
    return BenchScene(
        seed=seed,
        family=family,
        stems=stems,
        ground_z=GROUND_Z,
        pick_point=pick,
        cloud=cloud,
        q_init=q_init,
        place_point=np.array(config.planner.place_point),
        robot=config.arm.model,
    )


def _from_greenhouse(seed: int, family: SceneFamily, config: Config) -> BenchScene:
    """Today's greenhouse scene of `seed`; for `other_start`, with the arm starting elsewhere."""
    scene = pick_scene(seed, config)
    q_init = scene.q_init
    if family is SceneFamily.OTHER_START:
        q_init = _other_start(np.random.default_rng([seed, 13]), scene.greenhouse, scene.truss_index, config)
    return BenchScene(
        seed=seed,
        family=family,
        stems=scene.greenhouse.stems,
        ground_z=scene.greenhouse.ground_z,
        pick_point=scene.pick_point,
        cloud=scene.cloud,
        q_init=q_init,
        place_point=scene.place_point,
        robot=scene.robot,
    )


def _other_start(rng: np.random.Generator, greenhouse: Greenhouse, target: int, config: Config) -> FloatArray:
    """A start where another job left the arm, clear of the stems by 2 cm: the place pose in some posture,
    an observation pose in front of the row, or the pick pose of another truss. Only where a camera
    looking at the target sees the space the arm fills: in front of the row's front
    (`planner.row_front_y`) or in the crop box around the target."""
    arm = TruthArm.from_config(config)
    tool = ToolShape.from_config(config.tool)
    world = TruthWorld(arm, tool, greenhouse.stems, greenhouse.ground_z)
    box = CropBox.around(greenhouse.trusses[target].pick_point, config.environment)
    others = [np.array(t.pick_point) for i, t in greenhouse.present() if i != target]

    def seen(q: FloatArray) -> NDArray[np.bool_]:
        a, b, radii = world.capsules(arm.frames(q), False)
        front = np.minimum(a[..., 1], b[..., 1]) - radii >= config.planner.row_front_y
        inside = box.contains(a - radii[:, None]) & box.contains(a + radii[:, None])
        inside &= box.contains(b - radii[:, None]) & box.contains(b + radii[:, None])
        return np.all(front | inside, axis=1)

    for _ in range(_ATTEMPTS):
        kind = rng.integers(3)
        if kind == 0:
            point = np.array(config.planner.place_point)
        elif kind == 1 or not others:
            point = np.array([rng.uniform(-0.35, 0.35), rng.uniform(-0.42, -0.25), rng.uniform(0.05, 0.6)])
        else:
            point = others[int(rng.integers(len(others)))]
        theta = rng.uniform(-math.pi, math.pi) if kind != 2 else rng.uniform(-1.0, 1.0)
        R = horizontal_rotation(theta, bool(rng.random() < 0.5))
        seeds = rng.uniform(arm.lower, arm.upper, (12, 6))
        found = arm.solve(R, point, seeds)[0]
        if len(found):
            found = found[(world.clearance(found, False) >= 0.02) & seen(found)]
        if len(found):
            return found[int(rng.integers(len(found)))]
    raise RuntimeError("no start configuration clear of the stems")
