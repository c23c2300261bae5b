"""Fuzzed scene files through `harvestd plan`: every malformed file is exit 2 with one line naming the problem.

Hypothesis mutates a small valid scene (wrong types, missing keys, NaN and infinities, huge and misshapen
arrays, deep nesting, bytes that are not UTF-8, truncation) and the CLI's own `main` runs on the file; a
traceback would escape `main` and fail the test. Mutations that keep the scene valid must still plan or
refuse with a reason (exit 0). A few cases go through a real `python -m harvestd` process as well.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from stem_scenes import sample_cloud, stem

from harvestd.cli import main
from harvestd.config import Config
from harvestd.plan_file import MAX_SCENE_BYTES

CONFIG = Config()
PICK = [0.05, -0.52, 0.25]
CLOUD = np.round(sample_cloud([stem(0.05, -0.61), stem(-0.12, -0.57)], (-0.05, 0.55), per_metre=800, seed=5), 4)
VALID = {
    "version": 1,
    "robot": "aubo_i3",
    "q_init": np.round(np.radians(CONFIG.arm.home_deg), 6).tolist(),
    "pick_point": PICK,
    "place_point": list(CONFIG.planner.place_point),
    "cloud": CLOUD.tolist(),
}
REQUIRED = ("q_init", "pick_point", "cloud")
VECTORS = {"q_init": 6, "pick_point": 3, "place_point": 3}
FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@dataclass(frozen=True)
class Case:
    """A scene file's bytes and a fragment the error line must contain (the key or the kind of problem)."""

    data: bytes
    names: str

    def __repr__(self) -> str:  # what hypothesis prints for a failing example: the start, not megabytes
        return f"Case({self.data[:300]!r}... ({len(self.data)} bytes), names={self.names!r})"


def encoded(scene: object) -> bytes:
    return json.dumps(scene).encode()


# --- strategies: one per kind of damage ----------------------------------------------------------------------

not_a_list = st.one_of(
    st.none(), st.booleans(), st.integers(), st.floats(allow_nan=False, allow_infinity=False), st.text(max_size=8)
)
wrong_element = st.one_of(st.none(), st.booleans(), st.text(max_size=4), st.lists(st.integers(), max_size=3))


@st.composite
def wrong_type(draw: st.DrawFn) -> Case:
    key = draw(st.sampled_from([*VECTORS, "cloud"]))
    value = draw(st.one_of(not_a_list, st.dictionaries(st.text(max_size=3), st.integers(), max_size=2)))
    if value is None and key == "place_point":  # null is the configuration's place point
        value = "here"
    return Case(encoded({**VALID, key: value}), key)


@st.composite
def wrong_element_type(draw: st.DrawFn) -> Case:
    key = draw(st.sampled_from(list(VECTORS)))
    vector = list(VALID[key])
    vector[draw(st.integers(0, len(vector) - 1))] = draw(wrong_element)
    return Case(encoded({**VALID, key: vector}), key)


@st.composite
def missing_key(draw: st.DrawFn) -> Case:
    key = draw(st.sampled_from(REQUIRED))
    return Case(encoded({k: v for k, v in VALID.items() if k != key}), f"missing key {key!r}")


@st.composite
def non_finite(draw: st.DrawFn) -> Case:
    """NaN and infinities as JSON's non-standard constants, or as a literal that overflows to infinity."""
    key = draw(st.sampled_from([*VECTORS, "cloud"]))
    constant = draw(st.sampled_from(["NaN", "Infinity", "-Infinity", "1e999", "-1e400"]))
    marker = 123456.5  # a number that appears nowhere else in the scene
    if key == "cloud":
        cloud = VALID["cloud"][:]
        row = draw(st.integers(0, len(cloud) - 1))
        cloud[row] = [cloud[row][0], marker, cloud[row][2]]
        scene = {**VALID, "cloud": cloud}
        names = f"cloud[{row}]" if constant[-1].isdigit() else f"{constant.lstrip('-')} is not a number"
    else:
        vector = list(VALID[key])
        vector[draw(st.integers(0, len(vector) - 1))] = marker
        scene = {**VALID, key: vector}
        names = key if constant[-1].isdigit() else f"{constant.lstrip('-')} is not a number"
    return Case(encoded(scene).replace(str(marker).encode(), constant.encode()), names)


@st.composite
def out_of_range(draw: st.DrawFn) -> Case:
    """Finite but absurd: a position beyond 100 m, a joint beyond 2 pi, a 300-digit integer."""
    key = draw(st.sampled_from([*VECTORS, "cloud"]))
    value = draw(st.one_of(st.floats(101.0, 1e300), st.floats(-1e300, -101.0), st.just(10**300), st.just(-(10**300))))
    if key == "cloud":
        row = draw(st.integers(0, len(CLOUD) - 1))
        cloud = VALID["cloud"][:]
        cloud[row] = [value, cloud[row][1], cloud[row][2]]
        return Case(encoded({**VALID, "cloud": cloud}), f"cloud[{row}]")
    vector = list(VALID[key])
    vector[draw(st.integers(0, len(vector) - 1))] = value
    return Case(encoded({**VALID, key: vector}), key)


@st.composite
def wrong_shape(draw: st.DrawFn) -> Case:
    key = draw(st.sampled_from([*VECTORS, "cloud"]))
    if key == "cloud":
        row = draw(st.integers(0, len(CLOUD) - 1))
        cloud = VALID["cloud"][:]
        width = draw(st.integers(0, 8).filter(lambda n: n != 3))
        cloud[row] = [0.1] * width if draw(st.booleans()) else [[0.1, 0.2, 0.3]]
        return Case(encoded({**VALID, "cloud": cloud}), f"cloud[{row}]")
    length = draw(st.one_of(st.integers(0, 12), st.integers(1000, 200_000)).filter(lambda n: n != VECTORS[key]))
    return Case(encoded({**VALID, key: [0.0] * length}), key)


@st.composite
def deep_nesting(draw: st.DrawFn) -> Case:
    """Nesting past what the parser can recurse into, at the top or inside a value."""
    depth = draw(st.integers(3_000, 200_000))
    nested = "[" * depth + "]" * depth
    if draw(st.booleans()):
        return Case(nested.encode(), "nested too deeply")
    key = draw(st.sampled_from(REQUIRED))
    text = encoded({**VALID, key: "HOLE"}).replace(b'"HOLE"', nested.encode())
    return Case(text, "nested too deeply")


@st.composite
def moderately_nested(draw: st.DrawFn) -> Case:
    """Nesting the parser accepts, where a vector or a point belongs."""
    depth = draw(st.integers(2, 400))
    key = draw(st.sampled_from(list(VECTORS)))
    nested: object = [0.0]
    for _ in range(depth):
        nested = [nested]
    return Case(encoded({**VALID, key: nested}), key)


@st.composite
def not_utf8(draw: st.DrawFn) -> Case:
    text = encoded(VALID)
    at = draw(st.integers(0, len(text)))
    junk = draw(st.sampled_from([b"\xff", b"\xfe\xfe", b"\xc3\x28", b"\xed\xa0\x80", b"\xf8\x88\x80\x80\x80"]))
    return Case(text[:at] + junk + text[at:], "not UTF-8")


@st.composite
def truncated(draw: st.DrawFn) -> Case:
    text = encoded(VALID)
    return Case(text[: draw(st.integers(0, len(text) - 1))], "not valid JSON")


@st.composite
def not_an_object(draw: st.DrawFn) -> Case:
    value = draw(st.one_of(not_a_list, st.lists(st.integers(), max_size=4)))
    return Case(encoded(value), "expected a JSON object")


@st.composite
def bad_robot_or_version(draw: st.DrawFn) -> Case:
    if draw(st.booleans()):
        robot = draw(st.one_of(st.text(max_size=12), st.integers(), st.booleans()).filter(lambda r: r != "aubo_i3"))
        if isinstance(robot, str) and robot in ("aubo_i5", "aubo_i10", "aubo_i12", "aubo_i16"):
            robot = robot + "x"
        return Case(encoded({**VALID, "robot": robot}), "robot: unknown model")
    version = draw(st.one_of(st.integers().filter(lambda v: v != 1), st.text(max_size=3), st.booleans()))
    return Case(encoded({**VALID, "version": version}), "version: expected 1")


malformed = st.one_of(
    wrong_type(),
    wrong_element_type(),
    missing_key(),
    non_finite(),
    out_of_range(),
    wrong_shape(),
    deep_nesting(),
    moderately_nested(),
    not_utf8(),
    truncated(),
    not_an_object(),
    bad_robot_or_version(),
)


# --- the tests -----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def workdir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("fuzz-scene")


def run_plan(path: Path, *extra: str) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        status = main(["plan", str(path), *extra])
    return status, err.getvalue()


@FUZZ
@given(case=malformed)
def test_a_malformed_scene_is_exit_2_with_one_line_naming_the_problem(workdir: Path, case: Case) -> None:
    path = workdir / "scene.json"
    path.write_bytes(case.data)
    status, err = run_plan(path)
    assert status == 2
    assert err.count("\n") == 1 and err.endswith("\n"), err
    assert err.startswith(f"{path}: ") and case.names in err, err
    assert len(err) < 400, err


@st.composite
def valid_mutation(draw: st.DrawFn) -> dict:
    """Still a scene: other joints, another pick point, a thinner or empty cloud, defaults, extra keys, ints."""
    scene = dict(VALID)
    scene["q_init"] = draw(st.lists(st.floats(-3.0, 3.0), min_size=6, max_size=6))
    scene["pick_point"] = [
        draw(st.floats(-0.4, 0.4)),
        draw(st.floats(-0.9, -0.3)),
        draw(st.integers(0, 1) if draw(st.booleans()) else st.floats(0.0, 0.6)),
    ]
    keep = draw(st.integers(0, len(CLOUD)))
    scene["cloud"] = CLOUD[:keep].tolist()
    for key in ("robot", "place_point", "version"):
        if draw(st.booleans()):
            del scene[key]
    scene.update(draw(st.dictionaries(st.sampled_from(["note", "camera", "extra"]), st.integers(), max_size=2)))
    return scene


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scene=valid_mutation())
def test_a_scene_still_valid_after_mutation_plans_or_is_refused_with_a_reason(workdir: Path, scene: dict) -> None:
    path, out = workdir / "valid.json", workdir / "plan.json"
    path.write_text(json.dumps(scene))
    out.unlink(missing_ok=True)
    status, err = run_plan(path, "-o", str(out))
    assert status == 0, err
    plan = json.loads(out.read_text())
    assert isinstance(plan["ok"], bool)
    if plan["ok"]:
        assert plan["reason"] is None and len(plan["trajectory"]["q"]) == len(plan["trajectory"]["phase"])
    else:
        assert isinstance(plan["reason"], str) and plan["reason"] and plan["trajectory"] is None


def test_a_scene_file_over_the_size_bound_is_refused_before_it_is_read(tmp_path: Path) -> None:
    path = tmp_path / "huge.json"
    with path.open("wb") as f:  # sparse: no disk is used, and nothing of it may be read
        f.truncate(MAX_SCENE_BYTES + 1)
    status, err = run_plan(path)
    assert status == 2
    assert err == f"{path}: {MAX_SCENE_BYTES + 1} bytes is over the {MAX_SCENE_BYTES} byte limit of a scene file\n"


@pytest.mark.parametrize(
    ("data", "names"),
    [
        (b"[" * 100_000, "nested too deeply"),
        (encoded({**VALID, "q_init": [0, 0, 0, 0, 0, 10**400]}), "q_init"),
    ],
)
def test_the_installed_command_prints_one_line_and_no_traceback(tmp_path: Path, data: bytes, names: str) -> None:
    path = tmp_path / "scene.json"
    path.write_bytes(data)
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    done = subprocess.run(
        [sys.executable, "-m", "harvestd", "plan", str(path)], capture_output=True, text=True, timeout=120, env=env
    )
    assert done.returncode == 2, done.stderr
    assert done.stdout == ""
    assert "Traceback" not in done.stderr and done.stderr.count("\n") == 1, done.stderr
    assert done.stderr.startswith(f"{path}: ") and names in done.stderr
