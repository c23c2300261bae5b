"""The scene file (input of `harvestd plan`) and the plan file (its output), as `docs/formats.md` has them.

Scene: `{"version": 1, "robot": "aubo_i3", "q_init": [6], "pick_point": [3], "place_point": [3],
"cloud": [[x, y, z], ...]}`; `robot` and `place_point` may be left out (the configuration's), other
keys are ignored. Anything else wrong (not JSON, nested too deeply, a file over 64 MiB, a missing key,
a wrong shape, a non-finite number or one out of range: a position beyond 100 m, a joint beyond 2 pi,
an unknown robot model, an unsupported version) is a `SceneError` whose one-line message names the
problem; so is a `q_init` outside the configuration's joint limits (`check_start_pose`), a pose the arm
cannot be in.

Plan: `{"ok", "reason", "planner", "plan_time_s", "stems", "subspace", "q_pick", "nodes",
"trajectory", "cycle_time_s"}` plus `rollout_time_s` (the controller's closed-loop rollout, reported
apart from the plan time). A refusal has `ok` false, its `reason`, and null `subspace`, `q_pick`,
`trajectory` and `cycle_time_s`.
"""

from __future__ import annotations

import json
import math
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, TypeGuard

import numpy as np
from numpy.typing import NDArray

from harvestd.config import ArmConfig, Config
from harvestd.control.pick_plan import PickPlan
from harvestd.control.robot_body import RobotBody
from harvestd.errors import HarvestdError, SceneError

FloatArray = NDArray[np.float64]

SCENE_VERSION = 1
MAX_SCENE_BYTES = 64 << 20  # far above any camera crop (20k points are about 0.6 MB); bounds what is read
MAX_POSITION_M = 100.0  # a coordinate farther from the base than this is a unit mistake, not a greenhouse
MAX_JOINT_RAD = 2 * math.pi  # the widest joint range the configuration allows is +-360 deg
ROUNDING_RAD = 1e-6  # a joint written at its limit to the micro-radian may round past it: not a margin
# `ArmConfig.model`'s choices under a name, so that a scene's model can replace the configuration's.
ArmModel = Literal["aubo_i3", "aubo_i5", "aubo_i10", "aubo_i12", "aubo_i16"]
ROBOT_MODELS: tuple[ArmModel, ...] = typing.get_args(ArmModel)


@dataclass(frozen=True)
class Scene:
    robot: ArmModel | None  # None: the configuration's arm.model
    q_init: FloatArray  # (6,)
    pick_point: FloatArray  # (3,)
    place_point: FloatArray | None  # (3,), None: the configuration's planner.place_point
    cloud: FloatArray  # (n, 3)


def read_scene(path: str | Path) -> Scene:
    """Parse a scene file; every problem is a one-line `SceneError` naming the file."""
    path = Path(path)
    try:
        size = path.stat().st_size
        if size > MAX_SCENE_BYTES:
            raise SceneError(f"{path}: {size} bytes is over the {MAX_SCENE_BYTES} byte limit of a scene file")
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise SceneError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise SceneError(f"{path}: not a JSON scene file (not UTF-8 text)") from None
    return parse_scene(text, source=str(path))


def parse_scene(text: str, source: str = "scene") -> Scene:
    try:
        data = json.loads(text, parse_constant=_reject_constant)
    except json.JSONDecodeError as exc:
        raise SceneError(f"{source}: not valid JSON: {exc.msg} (line {exc.lineno}, column {exc.colno})") from None
    except ValueError as exc:
        raise SceneError(f"{source}: {exc}") from None
    except RecursionError:
        raise SceneError(f"{source}: not a scene: JSON nested too deeply") from None
    if not isinstance(data, dict):
        raise SceneError(f"{source}: expected a JSON object, got {type(data).__name__}")
    version = data.get("version", SCENE_VERSION)
    if version != SCENE_VERSION or isinstance(version, bool):
        raise SceneError(f"{source}: version: expected {SCENE_VERSION}, got {json.dumps(version)}")
    for key in ("q_init", "pick_point", "cloud"):
        if key not in data:
            raise SceneError(f"{source}: missing key {key!r}")
    robot = data.get("robot")
    if robot is not None and not _is_model(robot):
        raise SceneError(
            f"{source}: robot: unknown model {json.dumps(robot)}; expected one of {', '.join(ROBOT_MODELS)}"
        )
    place = data.get("place_point")
    return Scene(
        robot=robot,
        q_init=_array(data["q_init"], 6, MAX_JOINT_RAD, "q_init", source),
        pick_point=_array(data["pick_point"], 3, MAX_POSITION_M, "pick_point", source),
        place_point=None if place is None else _array(place, 3, MAX_POSITION_M, "place_point", source),
        cloud=_cloud(data["cloud"], source),
    )


def check_start_pose(scene: Scene, arm: ArmConfig, source: str) -> None:
    """`q_init` within the joint limits of `arm`, or a SceneError naming the joint: no plan starts off limits."""
    limits = zip(scene.q_init, arm.joint_lower_limit_deg, arm.joint_upper_limit_deg, strict=True)
    for joint, (q, lo, hi) in enumerate(limits, start=1):
        if not math.radians(lo) - ROUNDING_RAD <= q <= math.radians(hi) + ROUNDING_RAD:
            raise SceneError(
                f"{source}: q_init: joint {joint} at {math.degrees(q):.1f} deg is outside its limits "
                f"[{lo:g}, {hi:g}] deg (arm.joint_lower_limit_deg, arm.joint_upper_limit_deg)"
            )


def check_points(scene: Scene, config: Config, source: str) -> None:
    """The pick and place points clear of the robot's own body, or a SceneError naming the part."""
    body = RobotBody.from_config(config)
    place = config.planner.place_point if scene.place_point is None else scene.place_point
    for key, point in (("pick_point", scene.pick_point), ("place_point", place)):
        inside = body.part_at(point, config.planner.arm_clearance)
        if inside is not None:
            where = [round(float(v), 4) for v in point]
            raise SceneError(f"{source}: {key}: {where} lies in {inside}: no pick or place can be there")


def _is_model(name: object) -> TypeGuard[ArmModel]:
    return name in ROBOT_MODELS


def _reject_constant(name: str) -> float:
    raise ValueError(f"{name} is not a number a scene may hold")


def _array(value: Any, length: int, bound: float, key: str, source: str) -> FloatArray:
    if not isinstance(value, list) or len(value) != length or not all(_is_bounded(v, bound) for v in value):
        what = f"a list of {length} finite numbers within +-{bound:g}"
        raise SceneError(f"{source}: {key}: expected {what}, got {_show(value)}")
    return np.asarray(value, dtype=float)


def _cloud(value: Any, source: str) -> FloatArray:
    if not isinstance(value, list):
        raise SceneError(f"{source}: cloud: expected a list of [x, y, z] points, got {_show(value)}")
    for i, point in enumerate(value):
        if not isinstance(point, list) or len(point) != 3 or not all(_is_number(v) for v in point):
            raise SceneError(f"{source}: cloud[{i}]: expected [x, y, z] (3 numbers), got {_show(point)}")
        if not all(_is_bounded(v, MAX_POSITION_M) for v in point):
            raise SceneError(f"{source}: cloud[{i}]: not finite or farther than {MAX_POSITION_M:g} m: {_show(point)}")
    return np.asarray(value, dtype=float).reshape(-1, 3)


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _is_bounded(value: Any, bound: float) -> bool:
    """A finite number within +-bound (compared exactly, so a 400-digit integer is refused, not overflowed)."""
    return _is_number(value) and abs(value) <= bound


def _show(value: Any) -> str:
    try:
        text = json.dumps(value)
    except RecursionError:
        return f"a {type(value).__name__} nested too deeply"
    return text if len(text) <= 60 else text[:57] + "..."


def plan_to_json(plan: PickPlan) -> dict[str, Any]:
    """The plan file's object."""
    trajectory = None
    if plan.trajectory is not None:
        trajectory = {
            "dt": plan.trajectory.dt,
            "q": np.asarray(plan.trajectory.q, dtype=float).tolist(),
            "phase": list(plan.trajectory.phase),
        }
    subspace = None
    if plan.subspace is not None:
        subspace = {
            "index": plan.subspace.index,
            "theta_range": list(plan.subspace.theta_range),
            "theta": plan.subspace.theta,
        }
    return {
        "ok": plan.ok,
        "reason": plan.reason,
        "planner": plan.planner,
        "plan_time_s": plan.plan_time_s,
        "stems": [s.to_json() for s in plan.stems],
        "subspace": subspace,
        "q_pick": None if plan.q_pick is None else list(plan.q_pick),
        "nodes": plan.nodes,
        "trajectory": trajectory,
        "cycle_time_s": plan.cycle_time_s,
        "rollout_time_s": plan.rollout_time_s,
    }


def write_plan(plan: PickPlan, path: str | Path | None) -> str:
    """The plan file's text, written to `path` (a HarvestdError if it cannot be) and returned."""
    text = json.dumps(plan_to_json(plan), allow_nan=False, separators=(",", ":")) + "\n"
    if path is not None:
        try:
            Path(path).write_text(text, encoding="utf-8")
        except OSError as exc:
            raise HarvestdError(f"{path}: cannot write the plan: {exc.strerror or exc}") from None
    return text
