"""Foxglove message schemas (JSON Schema, as the `foxglove/schemas` repository publishes them) and builders.

Foxglove recognises a channel by its schema name (`foxglove.FrameTransforms`, ...) and reads JSON
messages with the fields below; timestamps are `{"sec", "nsec"}` and binary fields base64 strings. The
schemas are assembled here from the same building blocks as the official ones (time, Vector3,
Quaternion, Pose, Color, Point3); `SceneUpdate` lists the primitives harvestd draws (arrows, cubes,
spheres, cylinders, lines, texts). `harvestd.JointState` is this project's own schema.

Builders are pure: plain dicts in, plain dicts out, times as integer nanoseconds since the epoch.
"""

from __future__ import annotations

import base64
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from harvestd.vision.stems import StemCurve

FloatArray = NDArray[np.float64]
Json = dict[str, Any]

# --- schema building blocks ----------------------------------------------------------------------------------


def _number(description: str) -> Json:
    return {"type": "number", "description": description}


def _object(title: str, description: str, properties: Json) -> Json:
    return {"title": title, "description": description, "type": "object", "properties": properties}


def _time(description: str) -> Json:
    return {
        "type": "object",
        "title": "time",
        "properties": {
            "sec": {"type": "integer", "minimum": 0},
            "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
        },
        "description": description,
    }


def _vector3(description: str) -> Json:
    axes = {axis: _number(f"{axis} coordinate length") for axis in "xyz"}
    return _object("foxglove.Vector3", description, axes)


def _point3(description: str) -> Json:
    axes = {axis: _number(f"{axis} coordinate position") for axis in "xyz"}
    return _object("foxglove.Point3", description, axes)


def _quaternion(description: str) -> Json:
    return _object("foxglove.Quaternion", description, {c: _number(f"{c} value") for c in "xyzw"})


def _pose(description: str) -> Json:
    return _object(
        "foxglove.Pose",
        description,
        {
            "position": _vector3("Point denoting position in 3D space"),
            "orientation": _quaternion("Quaternion denoting orientation in 3D space"),
        },
    )


def _color(description: str) -> Json:
    channels = {"r": "Red", "g": "Green", "b": "Blue", "a": "Alpha"}
    return _object(
        "foxglove.Color", description, {c: _number(f"{name} value between 0 and 1") for c, name in channels.items()}
    )


def _enum(title: str, description: str, values: Sequence[str]) -> Json:
    return {
        "title": title,
        "description": description,
        "oneOf": [{"title": v, "const": i} for i, v in enumerate(values)],
    }


def _array(items: Json, description: str) -> Json:
    return {"type": "array", "items": items, "description": description}


def _base64(description: str) -> Json:
    return {"type": "string", "contentEncoding": "base64", "description": description}


def _string(description: str) -> Json:
    return {"type": "string", "description": description}


def _schema(title: str, description: str, properties: Json) -> Json:
    return {"title": title, "description": description, "type": "object", "properties": properties}


_FRAME_TRANSFORM = _object(
    "foxglove.FrameTransform",
    "A transform between two reference frames in 3D space",
    {
        "timestamp": _time("Timestamp of transform"),
        "parent_frame_id": _string("Name of the parent frame"),
        "child_frame_id": _string("Name of the child frame"),
        "translation": _vector3("Translation component of the transform"),
        "rotation": _quaternion("Rotation component of the transform"),
    },
)

_NUMERIC_TYPES = ("UNKNOWN", "UINT8", "INT8", "UINT16", "INT16", "UINT32", "INT32", "FLOAT32", "FLOAT64")
FLOAT32 = _NUMERIC_TYPES.index("FLOAT32")

_PRIMITIVES = {
    "arrows": _object(
        "foxglove.ArrowPrimitive",
        "A primitive representing an arrow",
        {
            "pose": _pose("Position of the arrow's tail and orientation of the arrow"),
            "shaft_length": _number("Length of the arrow shaft"),
            "shaft_diameter": _number("Diameter of the arrow shaft"),
            "head_length": _number("Length of the arrow head"),
            "head_diameter": _number("Diameter of the arrow head"),
            "color": _color("Color of the arrow"),
        },
    ),
    "cubes": _object(
        "foxglove.CubePrimitive",
        "A primitive representing a cube or rectangular prism",
        {
            "pose": _pose("Position of the center of the cube and orientation of the cube"),
            "size": _vector3("Size of the cube along each axis"),
            "color": _color("Color of the cube"),
        },
    ),
    "spheres": _object(
        "foxglove.SpherePrimitive",
        "A primitive representing a sphere or ellipsoid",
        {
            "pose": _pose("Position of the center of the sphere and orientation of the sphere"),
            "size": _vector3("Size (diameter) of the sphere along each axis"),
            "color": _color("Color of the sphere"),
        },
    ),
    "cylinders": _object(
        "foxglove.CylinderPrimitive",
        "A primitive representing a cylinder, elliptic cylinder, or truncated cone",
        {
            "pose": _pose("Position of the center of the cylinder and orientation of the cylinder"),
            "size": _vector3("Size of the cylinder's bounding box"),
            "bottom_scale": _number("0-1, ratio of the diameter of the cylinder's bottom face (min z)"),
            "top_scale": _number("0-1, ratio of the diameter of the cylinder's top face (max z)"),
            "color": _color("Color of the cylinder"),
        },
    ),
    "lines": _object(
        "foxglove.LinePrimitive",
        "A primitive representing a series of points connected by lines",
        {
            "type": _enum(
                "foxglove.LineType", "Drawing primitive to use for lines", ("LINE_STRIP", "LINE_LOOP", "LINE_LIST")
            ),
            "pose": _pose("Origin of lines relative to reference frame"),
            "thickness": _number("Line thickness"),
            "scale_invariant": {"type": "boolean", "description": "Whether `thickness` is in screen pixels"},
            "points": _array(_point3("A point representing a position in 3D space"), "Points along the line"),
            "color": _color("Solid color to use for the whole line"),
            "colors": _array(_color("A color in RGBA format"), "Per-point colors"),
            "indices": _array({"type": "integer", "minimum": 0}, "Indices into the `points` and `colors` arrays"),
        },
    ),
    "texts": _object(
        "foxglove.TextPrimitive",
        "A primitive representing a text label",
        {
            "pose": _pose("Position of the center of the text box and orientation of the text"),
            "billboard": {"type": "boolean", "description": "Whether the text should respect `pose.orientation`"},
            "font_size": _number("Font size (height of one line of text)"),
            "scale_invariant": {"type": "boolean", "description": "Whether `font_size` is in screen pixels"},
            "color": _color("Color of the text"),
            "text": _string("Text"),
        },
    ),
}

SCHEMAS: dict[str, Json] = {
    "foxglove.FrameTransforms": _schema(
        "foxglove.FrameTransforms",
        "An array of FrameTransform messages",
        {"transforms": _array(_FRAME_TRANSFORM, "Array of transforms")},
    ),
    "foxglove.PointCloud": _schema(
        "foxglove.PointCloud",
        "A collection of N-dimensional points",
        {
            "timestamp": _time("Timestamp of point cloud"),
            "frame_id": _string("Frame of reference"),
            "pose": _pose("The origin of the point cloud relative to the frame of reference"),
            "point_stride": {"type": "integer", "minimum": 0, "description": "Number of bytes between points"},
            "fields": _array(
                _object(
                    "foxglove.PackedElementField",
                    "A field present within each element in a byte array of packed elements.",
                    {
                        "name": _string("Name of the field"),
                        "offset": {"type": "integer", "minimum": 0, "description": "Byte offset from start of data"},
                        "type": _enum("foxglove.NumericType", "Type of data in the field", _NUMERIC_TYPES),
                    },
                ),
                "Fields in `data`",
            ),
            "data": _base64("Point data, interpreted using `fields`"),
        },
    ),
    "foxglove.SceneUpdate": _schema(
        "foxglove.SceneUpdate",
        "An update to the entities displayed in a 3D scene",
        {
            "deletions": _array(
                _object(
                    "foxglove.SceneEntityDeletion",
                    "Command to remove previously published entities",
                    {
                        "timestamp": _time("Timestamp of the deletion"),
                        "type": _enum("foxglove.SceneEntityDeletionType", "Type of deletion", ("MATCHING_ID", "ALL")),
                        "id": _string("Identifier which must match if `type` is `MATCHING_ID`."),
                    },
                ),
                "Scene entities to delete",
            ),
            "entities": _array(
                _object(
                    "foxglove.SceneEntity",
                    "A visual element in a 3D scene",
                    {
                        "timestamp": _time("Timestamp of the entity"),
                        "frame_id": _string("Frame of reference"),
                        "id": _string("Identifier for the entity"),
                        "lifetime": {
                            "type": "object",
                            "title": "duration",
                            "properties": {
                                "sec": {"type": "integer"},
                                "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
                            },
                            "description": "Length of time after which the entity is removed; zero: never",
                        },
                        "frame_locked": {"type": "boolean", "description": "Whether the entity follows its frame"},
                        "metadata": _array(
                            _object(
                                "foxglove.KeyValuePair",
                                "A key with its associated value",
                                {"key": _string("Key"), "value": _string("Value")},
                            ),
                            "Additional user-provided metadata associated with the entity",
                        ),
                        **{name: _array(schema, f"{schema['title']}s") for name, schema in _PRIMITIVES.items()},
                    },
                ),
                "Scene entities to add or replace",
            ),
        },
    ),
    "foxglove.CompressedImage": _schema(
        "foxglove.CompressedImage",
        "A compressed image",
        {
            "timestamp": _time("Timestamp of image"),
            "frame_id": _string("Frame of reference for the image"),
            "data": _base64("Compressed image data"),
            "format": _string("Image format, e.g. jpeg"),
        },
    ),
    "foxglove.Log": _schema(
        "foxglove.Log",
        "A log message",
        {
            "timestamp": _time("Timestamp of log message"),
            "level": _enum("foxglove.LogLevel", "Log level", ("UNKNOWN", "DEBUG", "INFO", "WARNING", "ERROR", "FATAL")),
            "message": _string("Log message"),
            "name": _string("Process or node name"),
            "file": _string("Filename"),
            "line": {"type": "integer", "minimum": 0, "description": "Line number in the file"},
        },
    ),
    "harvestd.JointState": _schema(
        "harvestd.JointState",
        "One servo tick: measured and commanded joints of the arm (radians, rad/s)",
        {
            "timestamp": _time("When the servo target was sent"),
            "name": _array({"type": "string"}, "Joint names, joint1 to joint6"),
            "position": _array({"type": "number"}, "Measured joint positions"),
            "velocity": _array({"type": "number"}, "Velocity of the commanded stream"),
            "command": _array({"type": "number"}, "The servo target sent"),
        },
    ),
}

INFO, WARNING, ERROR = 2, 3, 4  # foxglove.LogLevel
JOINT_NAMES = tuple(f"joint{i}" for i in range(1, 7))

# --- message builders ----------------------------------------------------------------------------------------


def timestamp(ns: int) -> Json:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def vector3(v: ArrayLike) -> Json:
    x, y, z = (float(c) for c in np.asarray(v, dtype=float))
    return {"x": x, "y": y, "z": z}


def quaternion(rotation: ArrayLike) -> Json:
    """A 3x3 rotation matrix as {x, y, z, w}."""
    x, y, z, w = Rotation.from_matrix(np.asarray(rotation, dtype=float)).as_quat()
    return {"x": float(x), "y": float(y), "z": float(z), "w": float(w)}


def pose(T: ArrayLike) -> Json:
    matrix = np.asarray(T, dtype=float)
    return {"position": vector3(matrix[:3, 3]), "orientation": quaternion(matrix[:3, :3])}


def color(r: float, g: float, b: float, a: float = 1.0) -> Json:
    return {"r": r, "g": g, "b": b, "a": a}


def joint_state(ns: int, q: ArrayLike, qd: ArrayLike, q_cmd: ArrayLike) -> Json:
    return {
        "timestamp": timestamp(ns),
        "name": list(JOINT_NAMES),
        "position": np.asarray(q, dtype=float).tolist(),
        "velocity": np.asarray(qd, dtype=float).tolist(),
        "command": np.asarray(q_cmd, dtype=float).tolist(),
    }


def frame_transforms(ns: int, transforms: Sequence[tuple[str, str, ArrayLike]]) -> Json:
    """`(parent, child, parent_from_child 4x4)` triples."""
    out = []
    for parent, child, T in transforms:
        matrix = np.asarray(T, dtype=float)
        out.append(
            {
                "timestamp": timestamp(ns),
                "parent_frame_id": parent,
                "child_frame_id": child,
                "translation": vector3(matrix[:3, 3]),
                "rotation": quaternion(matrix[:3, :3]),
            }
        )
    return {"transforms": out}


def point_cloud(ns: int, frame_id: str, points: ArrayLike) -> Json:
    """xyz points packed as little-endian float32 (12 bytes a point)."""
    xyz = np.ascontiguousarray(np.asarray(points, dtype="<f4").reshape(-1, 3))
    return {
        "timestamp": timestamp(ns),
        "frame_id": frame_id,
        "pose": pose(np.eye(4)),
        "point_stride": 12,
        "fields": [{"name": axis, "offset": 4 * i, "type": FLOAT32} for i, axis in enumerate("xyz")],
        "data": base64.b64encode(xyz.tobytes()).decode("ascii"),
    }


def compressed_image(ns: int, frame_id: str, jpeg: bytes) -> Json:
    return {
        "timestamp": timestamp(ns),
        "frame_id": frame_id,
        "data": base64.b64encode(jpeg).decode("ascii"),
        "format": "jpeg",
    }


def log(ns: int, level: int, message: str, name: str = "harvestd") -> Json:
    return {"timestamp": timestamp(ns), "level": level, "message": message, "name": name, "file": "", "line": 0}


def scene_update(entities: Sequence[Json], deletions: Sequence[Json] = ()) -> Json:
    return {"deletions": list(deletions), "entities": list(entities)}


def delete_all(ns: int) -> Json:
    """Everything shown before on the topic goes (type ALL)."""
    return {"timestamp": timestamp(ns), "type": 1, "id": ""}


def entity(
    ns: int, entity_id: str, frame_id: str = "base", frame_locked: bool = False, **primitives: list[Json]
) -> Json:
    return {
        "timestamp": timestamp(ns),
        "frame_id": frame_id,
        "id": entity_id,
        "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": frame_locked,
        "metadata": [],
        **{name: primitives.get(name, []) for name in _PRIMITIVES},
    }


def delete_entity(ns: int, entity_id: str) -> Json:
    return {"timestamp": timestamp(ns), "type": 0, "id": entity_id}


STEM_COLOUR = color(0.2, 0.7, 0.2)
TRUSS_COLOUR = color(0.85, 0.15, 0.1, 0.8)
PICK_COLOUR = color(1.0, 0.9, 0.0)
GRIPPER_COLOUR = color(0.6, 0.6, 0.7, 0.8)


def stem_entity(ns: int, entity_id: str, stem: StemCurve, z_step: float = 0.01) -> Json:
    """A fitted stem as a line strip along its axis over the fitted range, as thick as the stem."""
    z0, z1 = stem.z_range
    z = np.linspace(z0, z1, max(2, int(np.ceil((z1 - z0) / z_step)) + 1))
    points = [{"x": float(p[0]), "y": float(p[1]), "z": float(p[2])} for p in stem.centre(z)]
    line = {
        "type": 0,
        "pose": pose(np.eye(4)),
        "thickness": 2.0 * stem.radius,
        "scale_invariant": False,
        "points": points,
        "color": STEM_COLOUR,
        "colors": [],
        "indices": [],
    }
    return entity(ns, entity_id, lines=[line])


def sphere(centre: ArrayLike, diameter: float, colour: Json) -> Json:
    T = np.eye(4)
    T[:3, 3] = np.asarray(centre, dtype=float)
    return {"pose": pose(T), "size": vector3([diameter] * 3), "color": colour}


def cylinder_between(a: ArrayLike, b: ArrayLike, radius: float, colour: Json) -> Json:
    """A cylinder whose axis runs from point `a` to point `b` (Foxglove's cylinders stand along their z)."""
    start, end = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    axis = end - start
    length = float(np.linalg.norm(axis))
    rotation = _rotation_taking_z_to(axis / length if length > 0 else np.array([0.0, 0.0, 1.0]))
    T = np.eye(4)
    T[:3, :3] = rotation
    T[:3, 3] = (start + end) / 2.0
    size = vector3([2 * radius, 2 * radius, length])
    return {"pose": pose(T), "size": size, "bottom_scale": 1.0, "top_scale": 1.0, "color": colour}


def truss_entity(ns: int, tcp: ArrayLike, radius: float, top: float, bottom: float) -> Json:
    """The held truss: a vertical capsule under the TCP, from `top` to `bottom` below it."""
    centre = np.asarray(tcp, dtype=float)
    upper, lower = centre - [0.0, 0.0, top], centre - [0.0, 0.0, bottom]
    return entity(
        ns,
        "truss",
        cylinders=[cylinder_between(lower, upper, radius, TRUSS_COLOUR)],
        spheres=[sphere(upper, 2 * radius, TRUSS_COLOUR), sphere(lower, 2 * radius, TRUSS_COLOUR)],
    )


def pick_point_entity(ns: int, point: ArrayLike, diameter: float = 0.02) -> Json:
    return entity(ns, "pick_point", spheres=[sphere(point, diameter, PICK_COLOUR)])


def gripper_entity(ns: int, length: float, radius: float) -> Json:
    """The gripper in the flange frame, locked to it, so `/tf` moves it: a cylinder along the flange's z
    axis to the TCP and an arrow along the approach axis."""
    arrow_pose = np.eye(4)
    arrow_pose[:3, :3] = _rotation_taking_x_to_z()
    arrow = {
        "pose": pose(arrow_pose),
        "shaft_length": 0.8 * length,
        "shaft_diameter": 0.005,
        "head_length": 0.2 * length,
        "head_diameter": 0.015,
        "color": PICK_COLOUR,
    }
    body = cylinder_between([0.0, 0.0, 0.0], [0.0, 0.0, length], radius, GRIPPER_COLOUR)
    return entity(ns, "gripper", frame_id="flange", frame_locked=True, cylinders=[body], arrows=[arrow])


def _rotation_taking_z_to(direction: FloatArray) -> FloatArray:
    rotation, _ = Rotation.align_vectors([direction], [[0.0, 0.0, 1.0]])
    return rotation.as_matrix()


def _rotation_taking_x_to_z() -> FloatArray:
    """Foxglove's arrows point along their x axis; this turns x onto the flange's z (the approach axis)."""
    return np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
