"""Typed, frozen configuration loaded from TOML and validated at start-up.

Every key has a default here; `config.toml` in the repository lists them all with a comment each and
a test keeps the two equal. A file need only name what it changes. Validation is driven by the
dataclass annotations (bool, int, float, str, Literal, fixed-length tuples) plus per-field bounds,
so a wrong key fails with a message naming it, e.g.
``config.toml: arm.port: expected an integer 1-65535, got "abc"``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from harvestd.control.robot_body import RobotBody
from harvestd.errors import ConfigError


def _opt(
    default: Any, lo: float | None = None, hi: float | None = None, *, length: int | None = None, min_length: int = 0
) -> Any:
    """A field with bounds (inclusive) on the value, or on every element of a tuple."""
    return field(default=default, metadata={"lo": lo, "hi": hi, "length": length, "min_length": min_length})


POSITIVE = 1e-12  # lower bound for values that must be strictly positive
BYTE_ORDER_MARK = "\ufeff"
ENDPOINT_FORM = "<protocol>/<address>[?<metadata>][#<config>]"
SOCKET_PROTOCOLS = frozenset({"tcp", "udp", "tls", "quic", "ws"})  # their address is host:port
KEY_RESERVED = "/*$?#"  # zenoh's separator, wildcards and reserved characters: never in a key chunk


@dataclass(frozen=True)
class ArmConfig:
    driver: Literal["aubo", "sim"] = "aubo"
    host: str = "192.168.1.10"
    port: int = _opt(30004, 1, 65535)
    model: Literal["aubo_i3", "aubo_i5", "aubo_i10", "aubo_i12", "aubo_i16"] = "aubo_i3"
    robot_name: str = "rob1"
    use_controller_kinematics: bool = False
    connect_timeout_s: float = _opt(2.0, POSITIVE, 60.0)
    connect_retries: int = _opt(5, 0, 1000)
    call_timeout_s: float = _opt(0.5, POSITIVE, 60.0)
    reconnect_backoff_min_s: float = _opt(0.1, POSITIVE, 60.0)
    reconnect_backoff_max_s: float = _opt(5.0, POSITIVE, 600.0)
    joint_max_speed: tuple[float, ...] = _opt((2.596, 2.596, 2.596, 3.110, 3.110, 3.110), POSITIVE, 10.0, length=6)
    joint_max_acceleration: tuple[float, ...] = _opt((8.0,) * 6, POSITIVE, 100.0, length=6)
    joint_max_jerk: tuple[float, ...] = _opt((80.0,) * 6, POSITIVE, 10000.0, length=6)
    joint_lower_limit_deg: tuple[float, ...] = _opt((-175.0,) * 6, -360.0, 360.0, length=6)
    joint_upper_limit_deg: tuple[float, ...] = _opt((175.0,) * 6, -360.0, 360.0, length=6)
    home_deg: tuple[float, ...] = _opt((60.0, 25.0, 105.0, -100.0, 60.0, 0.0), -360.0, 360.0, length=6)
    home_speed: float = _opt(1.0, POSITIVE, 10.0)
    home_acceleration: float = _opt(2.0, POSITIVE, 100.0)
    servo_lookahead_s: float = _opt(0.05, 0.03, 0.2)
    servo_gain: float = _opt(150.0, 100.0, 200.0)
    stop_acceleration: float = _opt(10.0, POSITIVE, 100.0)


@dataclass(frozen=True)
class ToolConfig:
    length: float = _opt(0.24, POSITIVE, 1.0)
    radius: float = _opt(0.03, POSITIVE, 0.2)
    link_radius: float = _opt(0.045, POSITIVE, 0.2)
    truss_radius: float = _opt(0.06, POSITIVE, 0.3)
    truss_top: float = _opt(0.02, 0.0, 1.0)
    truss_bottom: float = _opt(0.20, POSITIVE, 1.0)
    either_way_up: bool = True
    gripper_output: int = _opt(0, 0, 15)
    cutter_output: int = _opt(1, 0, 15)
    cut_dwell_s: float = _opt(0.5, 0.0, 10.0)
    release_dwell_s: float = _opt(0.3, 0.0, 10.0)


@dataclass(frozen=True)
class CameraConfig:
    driver: Literal["realsense", "sim"] = "realsense"
    serial: str = ""
    width: int = _opt(640, 16, 4096)
    height: int = _opt(480, 16, 4096)
    fps: int = _opt(30, 1, 300)
    frame_timeout_s: float = _opt(1.0, POSITIVE, 60.0)
    max_frame_age_s: float = _opt(0.25, POSITIVE, 60.0)
    reset_after_failures: int = _opt(3, 1, 1000)
    base_from_camera_xyz: tuple[float, ...] = _opt((0.30, 0.15, 0.35), -10.0, 10.0, length=3)
    base_from_camera_quat_xyzw: tuple[float, ...] = _opt((0.1511, 0.7364, -0.646, -0.1326), -1.0, 1.0, length=4)
    flange_from_camera_xyz: tuple[float, ...] = _opt((0.0, -0.07, 0.05), -2.0, 2.0, length=3)
    flange_from_camera_quat_xyzw: tuple[float, ...] = _opt((0.0, 0.0, 0.0, 1.0), -1.0, 1.0, length=4)


ArucoDictionary = Literal[
    "DICT_4X4_50",
    "DICT_4X4_100",
    "DICT_4X4_250",
    "DICT_5X5_100",
    "DICT_5X5_250",
    "DICT_6X6_250",
    "DICT_7X7_250",
    "DICT_ARUCO_ORIGINAL",
]
ARUCO_ORIGINAL_MARKERS = 1024


@dataclass(frozen=True)
class CalibrationConfig:
    """`harvestd calibrate`: which hand-eye set-up, the ChArUco board, and the poses the arm is driven through."""

    setup: Literal["eye_to_hand", "eye_in_hand"] = "eye_to_hand"
    board_dictionary: ArucoDictionary = "DICT_4X4_50"
    board_squares: tuple[int, ...] = _opt((7, 5), 3, 100, length=2)
    board_square: float = _opt(0.03, POSITIVE, 1.0)
    board_marker: float = _opt(0.022, POSITIVE, 1.0)
    board_in_flange_xyz: tuple[float, ...] = _opt((-0.105, -0.195, 0.26), -2.0, 2.0, length=3)
    board_in_flange_quat_xyzw: tuple[float, ...] = _opt((0.0, 0.0, 0.0, 1.0), -1.0, 1.0, length=4)
    board_in_base_xyz: tuple[float, ...] = _opt((0.245, 0.175, 0.0), -10.0, 10.0, length=3)
    board_in_base_quat_xyzw: tuple[float, ...] = _opt((1.0, 0.0, 0.0, 0.0), -1.0, 1.0, length=4)
    poses: int = _opt(15, 3, 200)
    min_poses: int = _opt(12, 3, 200)
    distance: tuple[float, ...] = _opt((0.3, 0.45), 0.1, 5.0, length=2)
    tilt_deg: float = _opt(25.0, 0.0, 60.0)
    spread: float = _opt(0.5, 0.0, 1.0)
    clearance: float = _opt(0.05, 0.0, 1.0)
    min_corners: int = _opt(8, 4, 10000)
    min_rotation_deg: float = _opt(10.0, 0.0, 180.0)
    max_residual_px: float = _opt(3.0, POSITIVE, 100.0)


@dataclass(frozen=True)
class DetectorConfig:
    weights: str = ""
    format: Literal["auto", "harvestd", "torchscript", "onnx"] = "auto"
    class_names: tuple[str, ...] = _opt(("ripe_truss", "unripe_truss", "pick_point"), min_length=1)
    pick_point_class: str = "pick_point"
    ripe_class: str = "ripe_truss"
    input_size: int = _opt(320, 32, 2048)
    score_threshold: float = _opt(0.35, 0.0, 1.0)
    nms_iou: float = _opt(0.5, 0.0, 1.0)
    threads: int = _opt(1, 1, 64)


@dataclass(frozen=True)
class EnvironmentConfig:
    crop_half_extent: tuple[float, ...] = _opt((0.50, 0.25, 0.30), POSITIVE, 5.0, length=3)
    crop_front_y: float = _opt(-0.40, -10.0, 10.0)
    outlier_radius: float = _opt(0.012, POSITIVE, 1.0)
    outlier_min_neighbours: int = _opt(4, 1, 1000)
    voxel_size: float = _opt(0.008, POSITIVE, 0.5)
    dbscan_eps: float = _opt(0.03, POSITIVE, 1.0)
    dbscan_min_samples: int = _opt(6, 1, 10000)
    beta: float = _opt(2.0, 0.0, 100.0)
    min_stem_points: int = _opt(25, 5, 100000)
    min_stem_length: float = _opt(0.06, 0.0, 5.0)
    max_stem_tilt_deg: float = _opt(45.0, 0.0, 90.0)
    max_fit_residual: float = _opt(0.004, POSITIVE, 1.0)
    max_stem_radius: float = _opt(0.1, POSITIVE, 1.0)
    stem_radius: float = _opt(0.008, POSITIVE, 0.2)
    depth_window_px: int = _opt(9, 1, 51)
    cloud_stride_px: int = _opt(2, 1, 16)


@dataclass(frozen=True)
class PlannerConfig:
    yaw_step_deg: float = _opt(5.0, 0.1, 90.0)
    yaw_range_deg: tuple[float, ...] = _opt((-180.0, 180.0), -180.0, 180.0, length=2)
    mu1: float = _opt(1.0, 0.0, 1000.0)
    mu2: float = _opt(5.0, 0.0, 1000.0)
    d1: float = _opt(0.03, 0.0, 1.0)
    d2: float = _opt(0.006, 0.0, 1.0)
    entry_distance: float = _opt(0.12, 0.0, 1.0)
    exit_distance: float = _opt(0.18, 0.0, 1.0)
    max_lift: float = _opt(0.4, 0.0, 1.0)
    lift_step: float = _opt(0.05, 0.0, 1.0)
    arm_clearance: float = _opt(0.005, 0.0, 1.0)
    joint_margin_deg: float = _opt(5.0, 0.0, 45.0)
    transfer_radius: float = _opt(0.30, 0.0, 5.0)
    row_front_y: float = _opt(-0.40, -10.0, 10.0)
    floor_z: float = _opt(-0.80, -10.0, 10.0)
    max_transfer_distance: float = _opt(0.45, 0.0, 5.0)
    place_point: tuple[float, ...] = _opt((0.35, 0.15, 0.25), -10.0, 10.0, length=3)
    base_radius: float = _opt(0.1, 0.0, 2.0)
    cart_min: tuple[float, ...] = _opt((-0.35, -0.3, -0.8), -10.0, 10.0, length=3)
    cart_max: tuple[float, ...] = _opt((0.35, 0.45, 0.0), -10.0, 10.0, length=3)
    timeout_s: float = _opt(5.0, POSITIVE, 600.0)
    search_moves: int = _opt(400, 0, 100000)
    fallback_moves: int = _opt(150, 0, 100000)
    baseline_timeout_s: float = _opt(2.0, POSITIVE, 600.0)
    baseline_optimize_s: float = _opt(0.0, 0.0, 600.0)
    baseline_simplify_s: float = _opt(0.2, 0.0, 60.0)
    baseline_check_step: float = _opt(0.005, 1e-4, 0.1)
    baseline_clearance: float = _opt(0.005, 0.0, 0.5)
    baseline_blend_radius: float = _opt(0.2, 0.0, 3.0)
    limit_shares: tuple[float, ...] = _opt((0.99, 0.9, 0.7), 0.1, 1.0, length=3)


@dataclass(frozen=True)
class ControllerConfig:
    """Task-priority controller of eq. 7-15; names follow the paper."""

    alpha: float = _opt(0.15, 0.0, 10.0)
    gamma: float = _opt(6.0, POSITIVE, 1000.0)
    sigma: float = _opt(0.06, POSITIVE, 10.0)
    alpha2: float = _opt(0.7, 0.0, 10.0)
    gamma2: float = _opt(6.0, POSITIVE, 1000.0)
    sigma2: float = _opt(0.05, POSITIVE, 10.0)
    h: float = _opt(0.3, -1.0, 1.0)
    d3: float = _opt(0.06, 0.0, 1.0)
    position_gain: float = _opt(6.0, POSITIVE, 1000.0)
    orientation_gain: float = _opt(5.0, POSITIVE, 1000.0)
    yaw_gain: float = _opt(3.0, 0.0, 1000.0)
    max_tcp_speed: float = _opt(0.5, POSITIVE, 10.0)
    max_tcp_acceleration: float = _opt(2.0, POSITIVE, 100.0)
    max_tcp_jerk: float = _opt(20.0, POSITIVE, 10000.0)
    line_limit_share: float = _opt(0.6, POSITIVE, 1.0)
    max_angular_speed: float = _opt(2.0, POSITIVE, 100.0)
    damping: float = _opt(0.05, 0.0, 10.0)
    singular_threshold: float = _opt(0.01, 0.0, 10.0)
    position_tolerance: float = _opt(0.002, POSITIVE, 1.0)
    pick_position_tolerance: float = _opt(0.0005, POSITIVE, 1.0)
    angle_tolerance_deg: float = _opt(1.0, POSITIVE, 90.0)
    limit_margin_deg: float = _opt(1.0, 0.0, 45.0)
    settle_speed: float = _opt(0.05, POSITIVE, 10.0)
    via_tolerance: float = _opt(0.005, POSITIVE, 1.0)
    via_angle_tolerance_deg: float = _opt(2.0, POSITIVE, 90.0)
    via_speed: float = _opt(0.15, 0.0, 10.0)
    segment_timeout_s: float = _opt(6.0, POSITIVE, 600.0)
    retime: bool = True
    retime_path_tolerance: float = _opt(0.05, POSITIVE, 0.5)
    retime_blend_radius: float = _opt(0.8, 0.0, 3.0)
    retime_joint_blend_radius: float = _opt(1.6, 0.0, 3.0)
    retime_clearance: float = _opt(0.01, 0.0, 0.5)
    retime_final_approach: float = _opt(0.05, 0.0, 0.2)


@dataclass(frozen=True)
class ServoConfig:
    rate_hz: float = _opt(125.0, 1.0, 1000.0)
    reply_timeout_s: float = _opt(0.024, POSITIVE, 5.0)
    max_missed_replies: int = _opt(2, 0, 1000)
    realtime_priority: int = _opt(80, 0, 99)
    switch_interval_s: float = _opt(0.0005, 1e-5, 0.1)
    state_poll_hz: float = _opt(10.0, 0.1, 1000.0)


@dataclass(frozen=True)
class HarvestConfig:
    autostart: bool = False
    max_retries: int = _opt(1, 0, 100)
    bunches: int = _opt(0, 0, 100000)


@dataclass(frozen=True)
class SceneConfig:
    seed: int = _opt(1, 0, 2**31 - 1)
    trusses: int = _opt(6, 1, 100)


@dataclass(frozen=True)
class ZenohConfig:
    mode: Literal["peer", "client"] = "peer"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    allow_commands: bool = False
    multicast_scouting: bool = False
    max_command_bytes: int = _opt(4096, 16, 1 << 20)
    config_file: str = ""  # a zenoh JSON5 configuration (TLS, access control); its keys win over the ones above


@dataclass(frozen=True)
class RecordConfig:
    path: str = ""
    chunk_size: int = _opt(262144, 1024, 1 << 30)
    max_chunk_age_s: float = _opt(2.0, 0.05, 3600.0)
    image_every: int = _opt(1, 1, 10000)


@dataclass(frozen=True)
class SimConfig:
    """The simulated controller when `arm.driver = "sim"` (it listens on loopback only), and the simulated cell's
    truth where it departs from the configuration (the camera's and the calibration board's true poses)."""

    port: int = _opt(0, 0, 65535)
    cycle_s: float = _opt(0.005, 1e-4, 0.1)
    board: bool = False
    camera_xyz: tuple[float, ...] = _opt((), -10.0, 10.0)
    camera_quat_xyzw: tuple[float, ...] = _opt((), -1.0, 1.0)
    board_xyz: tuple[float, ...] = _opt((), -10.0, 10.0)
    board_quat_xyzw: tuple[float, ...] = _opt((), -1.0, 1.0)


@dataclass(frozen=True)
class Config:
    robot_id: str = "harvester-1"
    arm: ArmConfig = field(default_factory=ArmConfig)
    tool: ToolConfig = field(default_factory=ToolConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    environment: EnvironmentConfig = field(default_factory=EnvironmentConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    servo: ServoConfig = field(default_factory=ServoConfig)
    harvest: HarvestConfig = field(default_factory=HarvestConfig)
    scene: SceneConfig = field(default_factory=SceneConfig)
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    record: RecordConfig = field(default_factory=RecordConfig)
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)
    sim: SimConfig = field(default_factory=SimConfig)

    def with_sim(self) -> Config:
        """`--sim`: the simulated controller and camera."""
        return dataclasses.replace(
            self, arm=dataclasses.replace(self.arm, driver="sim"), camera=dataclasses.replace(self.camera, driver="sim")
        )


def load_config(path: str | Path | None = None) -> Config:
    """The defaults, updated by the TOML file at `path` when one is given."""
    if path is None:
        return Config()
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not valid TOML (not UTF-8 text)") from None
    return parse_config(text, source=str(path))


def parse_config(text: str, source: str = "config.toml") -> Config:
    """The configuration in TOML `text`; a byte-order mark before it (some editors write one) is ignored."""
    try:
        raw = tomllib.loads(text.removeprefix(BYTE_ORDER_MARK))
    except ValueError as exc:  # TOMLDecodeError, or an integer too long for Python to convert
        raise ConfigError(f"{source}: not valid TOML: {exc}") from None
    except RecursionError:
        raise ConfigError(f"{source}: not valid TOML: nested too deeply") from None
    config = _build(Config, raw, source, prefix="")
    _check_cross_field(config, source)
    return config


def _build(cls: type, raw: dict[str, Any], source: str, prefix: str) -> Any:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(raw) - set(fields))
    if unknown:
        raise ConfigError(f"{source}: {prefix}{_key(unknown[0])}: unknown key")
    values: dict[str, Any] = {}
    for name, value in raw.items():
        key = f"{prefix}{name}"
        hint = hints[name]
        if isinstance(hint, type) and dataclasses.is_dataclass(hint):
            if not isinstance(value, dict):
                raise ConfigError(f"{source}: {key}: expected a table, got {_show(value)}")
            values[name] = _build(hint, value, source, prefix=f"{key}.")
        else:
            values[name] = _convert(value, hint, fields[name].metadata, source, key)
    return cls(**values)


def _convert(value: Any, hint: Any, meta: typing.Mapping[str, Any], source: str, key: str) -> Any:
    lo, hi = meta.get("lo"), meta.get("hi")
    origin = typing.get_origin(hint)
    if origin is Literal:
        choices = typing.get_args(hint)
        if value not in choices:
            raise ConfigError(
                f"{source}: {key}: expected one of {', '.join(json.dumps(c) for c in choices)}, got {_show(value)}"
            )
        return value
    if origin is tuple:
        element = typing.get_args(hint)[0]
        length, min_length = meta.get("length"), meta.get("min_length", 0)
        count = f"{length} " if length else ""
        what = f"a list of {count}{_noun(element, lo, hi, plural=True)}"
        if not isinstance(value, list) or (length is not None and len(value) != length) or len(value) < min_length:
            raise ConfigError(f"{source}: {key}: expected {what}, got {_show(value)}")
        try:
            return tuple(_scalar(v, element, lo, hi) for v in value)
        except ValueError:
            raise ConfigError(f"{source}: {key}: expected {what}, got {_show(value)}") from None
    if isinstance(hint, type):
        try:
            return _scalar(value, hint, lo, hi)
        except ValueError:
            raise ConfigError(
                f"{source}: {key}: expected {_article(_noun(hint, lo, hi))}, got {_show(value)}"
            ) from None
    raise TypeError(f"unsupported config annotation {hint!r} for {key}")  # a bug in this module


def _scalar(value: Any, kind: type, lo: float | None, hi: float | None) -> Any:
    if kind is bool:
        if not isinstance(value, bool):
            raise ValueError
        return value
    if kind is str:
        if not isinstance(value, str):
            raise ValueError
        return value
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError
    elif kind is float:
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise ValueError
        value = float(value)
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        raise ValueError
    return value


def _noun(kind: type, lo: float | None, hi: float | None, plural: bool = False) -> str:
    name = {bool: "boolean", int: "integer", float: "number", str: "string"}[kind] + ("s" if plural else "")
    if kind in (int, float) and lo is not None and hi is not None:
        low = "> 0" if lo == POSITIVE else None
        if low:
            return f"{name} {low} and <= {_num(hi)}"
        return f"{name} {_num(lo)}-{_num(hi)}"
    return name


def _key(name: str) -> str:
    """A key as written in TOML: bare when it can be, quoted otherwise (so a newline in it stays on one line)."""
    return name if name and all(c.isascii() and (c.isalnum() or c in "_-") for c in name) else json.dumps(name)


def _num(x: float) -> str:
    return str(int(x)) if float(x).is_integer() else repr(x)


def _article(noun: str) -> str:
    return ("an " if noun[0] in "aeiou" else "a ") + noun


def _show(value: Any) -> str:
    try:
        text = json.dumps(value)
    except (TypeError, ValueError):  # dates and times: TOML has them, JSON does not
        text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def _check_cross_field(config: Config, source: str) -> None:
    arm = config.arm
    for i, (lo, hi) in enumerate(zip(arm.joint_lower_limit_deg, arm.joint_upper_limit_deg, strict=True)):
        if lo >= hi:
            raise ConfigError(
                f"{source}: arm.joint_lower_limit_deg: joint {i + 1} lower limit {_num(lo)} is not "
                f"below the upper limit {_num(hi)}"
            )
    for i, (q, lo, hi) in enumerate(
        zip(arm.home_deg, arm.joint_lower_limit_deg, arm.joint_upper_limit_deg, strict=True)
    ):
        if not lo <= q <= hi:
            raise ConfigError(
                f"{source}: arm.home_deg: joint {i + 1} at {_num(q)} is outside its limits [{_num(lo)}, {_num(hi)}]"
            )
    if arm.reconnect_backoff_min_s > arm.reconnect_backoff_max_s:
        raise ConfigError(f"{source}: arm.reconnect_backoff_min_s: above arm.reconnect_backoff_max_s")
    if config.tool.truss_top >= config.tool.truss_bottom:
        raise ConfigError(f"{source}: tool.truss_top: must be above (less than) tool.truss_bottom")
    lo_yaw, hi_yaw = config.planner.yaw_range_deg
    if lo_yaw >= hi_yaw:
        raise ConfigError(f"{source}: planner.yaw_range_deg: the first value must be below the second")
    if any(a >= b for a, b in zip(config.planner.cart_min, config.planner.cart_max, strict=True)):
        raise ConfigError(f"{source}: planner.cart_min: must be below planner.cart_max in x, y and z")
    body = RobotBody.from_config(config)
    inside = body.part_at(config.planner.place_point, config.planner.arm_clearance)
    if inside is not None:
        raise ConfigError(
            f"{source}: planner.place_point: {_show(list(config.planner.place_point))} lies in {inside} "
            f"(planner.base_radius, planner.cart_min/cart_max, planner.floor_z, less planner.arm_clearance)"
        )
    names = config.detector.class_names
    for key in ("pick_point_class", "ripe_class"):
        if getattr(config.detector, key) not in names:
            raise ConfigError(
                f"{source}: detector.{key}: {json.dumps(getattr(config.detector, key))} is not in detector.class_names"
            )
    for key in (
        "camera.base_from_camera_quat_xyzw",
        "camera.flange_from_camera_quat_xyzw",
        "calibration.board_in_flange_quat_xyzw",
        "calibration.board_in_base_quat_xyzw",
    ):
        section, name = key.split(".")
        if not _is_unit(getattr(getattr(config, section), name)):
            raise ConfigError(f"{source}: {key}: not a unit quaternion")
    _check_calibration(config, source)
    zenoh_file = config.zenoh.config_file
    if zenoh_file and not Path(zenoh_file).is_file():
        raise ConfigError(f"{source}: zenoh.config_file: no such file: {_show(zenoh_file)}")
    for key in ("listen", "connect"):
        for endpoint in getattr(config.zenoh, key):
            problem = endpoint_problem(endpoint)
            if problem:
                raise ConfigError(f"{source}: zenoh.{key}: {_show(endpoint)} is not a zenoh endpoint: {problem}")
    if not is_key_chunk(config.robot_id):
        raise ConfigError(
            f"{source}: robot_id: expected a non-empty name of printable characters without spaces, "
            f"'/', '*', '$', '?' or '#', got {_show(config.robot_id)}"
        )


def _check_calibration(config: Config, source: str) -> None:
    calibration, sim = config.calibration, config.sim
    if calibration.min_poses > calibration.poses:
        raise ConfigError(f"{source}: calibration.min_poses: above calibration.poses")
    if calibration.board_marker >= calibration.board_square:
        raise ConfigError(f"{source}: calibration.board_marker: must be smaller than calibration.board_square")
    if calibration.distance[0] > calibration.distance[1]:
        raise ConfigError(f"{source}: calibration.distance: the first value must not be above the second")
    name = calibration.board_dictionary
    available = ARUCO_ORIGINAL_MARKERS if name == "DICT_ARUCO_ORIGINAL" else int(name.rsplit("_", 1)[1])
    squares_x, squares_y = calibration.board_squares
    needed = squares_x * squares_y // 2
    if needed > available:
        raise ConfigError(
            f"{source}: calibration.board_squares: a {squares_x}x{squares_y} board has {needed} markers, "
            f"{name} only {available}"
        )
    for key, length in (("camera_xyz", 3), ("camera_quat_xyzw", 4), ("board_xyz", 3), ("board_quat_xyzw", 4)):
        value = getattr(sim, key)
        if len(value) not in (0, length):
            raise ConfigError(
                f"{source}: sim.{key}: expected [] or a list of {length} numbers, got {_show(list(value))}"
            )
        if length == 4 and value and not _is_unit(value):
            raise ConfigError(f"{source}: sim.{key}: not a unit quaternion")
    for a, b in (("camera_xyz", "camera_quat_xyzw"), ("board_xyz", "board_quat_xyzw")):
        if bool(getattr(sim, a)) != bool(getattr(sim, b)):
            raise ConfigError(f"{source}: sim.{a}: give it and sim.{b} together, or neither")


def _is_unit(quat: tuple[float, ...]) -> bool:
    return abs(math.sqrt(sum(c * c for c in quat)) - 1.0) <= 1e-3


def is_key_chunk(name: str) -> bool:
    """`name` can stand as one chunk of a zenoh key (`harvestd/<name>/state`), and reads as what it is."""
    return bool(name) and all(c.isprintable() and not c.isspace() and c not in KEY_RESERVED for c in name)


def endpoint_problem(endpoint: str) -> str | None:
    """Why `endpoint` is not a zenoh endpoint, or None; whether zenoh can use it is seen when the session opens."""
    protocol, slash, rest = endpoint.partition("/")
    address = re.split(r"[?#]", rest, maxsplit=1)[0]
    if not (slash and protocol and address):
        return f'expected {ENDPOINT_FORM}, e.g. "tcp/127.0.0.1:7447"'
    host, colon, port = address.rpartition(":")
    if protocol in SOCKET_PROTOCOLS and not (colon and host and port.isascii() and port.isdigit()):
        return f"expected host:port after {protocol}/"
    if protocol in SOCKET_PROTOCOLS and int(port) > 65535:
        return f"port {port} is above 65535"
    return None
