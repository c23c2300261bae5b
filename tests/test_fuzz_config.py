"""Fuzzed configuration files: every bad one is a one-line `ConfigError` naming the key, and exit 2 from the CLI.

Hypothesis writes TOML from the schema itself (every section and key of `Config`, walked through the dataclass
annotations): unknown keys, values of the wrong type, numbers outside their bounds, broken TOML. A valid value
must load as written; anything else must be refused with a message naming the key it is about (or, for the
cross-field rules, a key of the same rule), never an exception of another kind.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import math
import os
import subprocess
import sys
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from harvestd.cli import main
from harvestd.config import Config, parse_config
from harvestd.errors import ConfigError

REPO = Path(__file__).resolve().parents[1]
SHIPPED = (REPO / "config.toml").read_text()
SOURCE = "fuzz.toml"
FUZZ = settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# Keys that the cross-field checks relate: a value valid on its own may be refused under a partner's name.
CROSS_FIELD = [
    {"arm.joint_lower_limit_deg", "arm.joint_upper_limit_deg", "arm.home_deg"},
    {"arm.reconnect_backoff_min_s", "arm.reconnect_backoff_max_s"},
    {"tool.truss_top", "tool.truss_bottom"},
    {"planner.yaw_range_deg"},
    {"detector.class_names", "detector.pick_point_class", "detector.ripe_class"},
    {"camera.base_from_camera_quat_xyzw"},
    {"camera.flange_from_camera_quat_xyzw"},
    {"calibration.board_in_flange_quat_xyzw"},
    {"calibration.board_in_base_quat_xyzw"},
    {"calibration.min_poses", "calibration.poses"},
    {"calibration.board_marker", "calibration.board_square"},
    {"calibration.distance"},
    {"calibration.board_squares", "calibration.board_dictionary"},
    {"sim.camera_xyz", "sim.camera_quat_xyzw"},  # both or neither, 3 and 4 long
    {"sim.board_xyz", "sim.board_quat_xyzw"},
    {"robot_id"},
    {"zenoh.config_file"},
    {"zenoh.listen"},  # each endpoint must parse: a rule beyond the type, like robot_id's
    {"zenoh.connect"},
]


@dataclass(frozen=True)
class Key:
    """One leaf of the schema: its dotted name, annotation and bounds."""

    section: str | None
    name: str
    hint: Any
    meta: typing.Mapping[str, Any]

    @property
    def dotted(self) -> str:
        return self.name if self.section is None else f"{self.section}.{self.name}"


def schema() -> list[Key]:
    leaves = []
    for top in dataclasses.fields(Config):
        hint = typing.get_type_hints(Config)[top.name]
        if dataclasses.is_dataclass(hint):
            hints = typing.get_type_hints(hint)
            leaves += [Key(top.name, f.name, hints[f.name], f.metadata) for f in dataclasses.fields(hint)]
        else:
            leaves.append(Key(None, top.name, hint, top.metadata))
    return leaves


KEYS = schema()
SECTIONS = sorted({k.section for k in KEYS if k.section})


# --- a small TOML writer (strings as JSON strings, which TOML basic strings accept) ---------------------------


def toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value)  # inf, -inf and nan are spelt as TOML spells them
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False).replace("\x7f", "\\u007f")
    if isinstance(value, list):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{toml_key(k)} = {toml_value(v)}" for k, v in value.items()) + "}"
    raise TypeError(value)


def toml_key(name: str) -> str:
    return name if name and all(c.isascii() and (c.isalnum() or c in "_-") for c in name) else toml_value(name)


def document(key: Key | tuple[str | None, str], value: Any) -> str:
    section, name = (key.section, key.name) if isinstance(key, Key) else key
    line = f"{toml_key(name)} = {toml_value(value)}\n"
    return line if section is None else f"[{section}]\n{line}"


# --- strategies ------------------------------------------------------------------------------------------------

scalars = st.one_of(
    st.booleans(),
    st.integers(-(10**20), 10**20),
    st.floats(),
    st.text(max_size=10),
)
toml_values = st.recursive(
    scalars,
    lambda inner: st.one_of(
        st.lists(inner, max_size=8), st.dictionaries(st.text("abcxyz_", min_size=1, max_size=4), inner, max_size=3)
    ),
    max_leaves=12,
)


def expected(key: Key, value: Any) -> Any:
    """What `key` holds after loading `value`, or ValueError when the value is not valid for it alone."""
    lo, hi = key.meta.get("lo"), key.meta.get("hi")
    origin = typing.get_origin(key.hint)
    if origin is Literal:
        if any(value == c and type(value) is type(c) for c in typing.get_args(key.hint)):
            return value
        raise ValueError
    if origin is tuple:
        element = typing.get_args(key.hint)[0]
        length, min_length = key.meta.get("length"), key.meta.get("min_length", 0)
        if not isinstance(value, list) or (length is not None and len(value) != length) or len(value) < min_length:
            raise ValueError
        return tuple(scalar(v, element, lo, hi) for v in value)
    return scalar(value, key.hint, lo, hi)


def scalar(value: Any, kind: type, lo: float | None, hi: float | None) -> Any:
    if kind in (bool, str):
        if type(value) is not kind:
            raise ValueError
        return value
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError
    if kind is int and not isinstance(value, int):
        raise ValueError
    if not math.isfinite(value) or (lo is not None and value < lo) or (hi is not None and value > hi):
        raise ValueError
    return float(value) if kind is float else value


@st.composite
def out_of_bounds(draw: st.DrawFn) -> tuple[Key, Any]:
    """A number (or one element of a tuple of numbers) just or far outside the key's bounds."""
    bounded = [k for k in KEYS if k.meta.get("lo") is not None and k.meta.get("hi") is not None]
    key = draw(st.sampled_from(bounded))
    lo, hi = key.meta["lo"], key.meta["hi"]
    element = typing.get_args(key.hint)[0] if typing.get_origin(key.hint) is tuple else key.hint
    if element is int:
        bad = draw(st.one_of(st.integers(max_value=math.ceil(lo) - 1), st.integers(min_value=math.floor(hi) + 1)))
    else:
        bad = draw(st.one_of(st.floats(max_value=lo, exclude_max=True), st.floats(min_value=hi, exclude_min=True)))
    if typing.get_origin(key.hint) is tuple:
        values = list(getattr(getattr(Config(), key.section), key.name))
        if not values:  # a list that may be empty (sim.camera_xyz): one bad element
            return key, [bad]
        values[draw(st.integers(0, len(values) - 1))] = bad
        return key, values
    return key, bad


def check_refusal(message: str, key: str) -> None:
    assert message.startswith(f"{SOURCE}: ") and "\n" not in message and len(message) < 300, message
    named = message.removeprefix(f"{SOURCE}: ").split(": ", 1)[0]
    partners = next((group for group in CROSS_FIELD if key in group), {key})
    assert named == key or named in partners, f"{message!r} does not name {key}"


@FUZZ
@given(key=st.sampled_from(KEYS), value=toml_values)
def test_any_value_for_any_key_loads_as_written_or_is_refused_naming_the_key(key: Key, value: Any) -> None:
    text = document(key, value)
    try:
        want = expected(key, value)
    except ValueError:
        want = ValueError
    try:
        config = parse_config(text, SOURCE)
    except ConfigError as exc:
        check_refusal(str(exc), key.dotted)
        if want is not ValueError:  # valid alone: only a cross-field rule may refuse it
            assert any(key.dotted in group for group in CROSS_FIELD), str(exc)
        return
    assert want is not ValueError, f"{key.dotted} = {value!r} was accepted"
    section = config if key.section is None else getattr(config, key.section)
    assert getattr(section, key.name) == want


@FUZZ
@given(case=out_of_bounds())
def test_a_number_outside_its_bounds_is_refused_naming_the_key(case: tuple[Key, Any]) -> None:
    key, value = case
    with pytest.raises(ConfigError) as caught:
        parse_config(document(key, value), SOURCE)
    check_refusal(str(caught.value), key.dotted)
    assert ": expected " in str(caught.value)


names = st.text(min_size=1, max_size=12).filter(lambda n: n not in {k.name for k in KEYS} | set(SECTIONS))


@FUZZ
@given(section=st.one_of(st.none(), st.sampled_from(SECTIONS)), name=names, value=toml_values)
def test_an_unknown_key_is_refused_by_its_name(section: str | None, name: str, value: Any) -> None:
    with pytest.raises(ConfigError) as caught:
        parse_config(document((section, name), value), SOURCE)
    message = str(caught.value)
    quoted = toml_key(name) if toml_key(name) == name else json.dumps(name)
    where = quoted if section is None else f"{section}.{quoted}"
    assert message == f"{SOURCE}: {where}: unknown key"


@st.composite
def broken_toml(draw: st.DrawFn) -> str:
    """The shipped file, cut short or with junk spliced in somewhere."""
    at = draw(st.integers(0, len(SHIPPED)))
    kind = draw(st.sampled_from(["truncate", "splice", "nest", "duplicate"]))
    if kind == "truncate":
        return SHIPPED[:at]
    if kind == "nest":
        depth = draw(st.integers(2_000, 20_000))
        return f"deep = {'[' * depth}{']' * depth}\n" + SHIPPED
    if kind == "duplicate":
        return SHIPPED + "\n[" + draw(st.sampled_from(SECTIONS)) + "]\n"
    junk = draw(st.text(alphabet=st.sampled_from("=[]{}\"',.#\n\\ x1é\x00\x7f"), min_size=1, max_size=6))
    return SHIPPED[:at] + junk + SHIPPED[at:]


@FUZZ
@given(text=broken_toml())
def test_broken_toml_loads_or_is_one_line_naming_the_problem(text: str) -> None:
    try:
        parse_config(text, SOURCE)
    except ConfigError as exc:
        message = str(exc)
        assert message.startswith(f"{SOURCE}: ") and "\n" not in message and len(message) < 300, message
        named = message.removeprefix(f"{SOURCE}: ").split(": ", 1)[0]
        known = named in {k.dotted for k in KEYS} or named in SECTIONS
        assert named == "not valid TOML" or known or message.endswith(": unknown key"), message


# --- the CLI -------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def workdir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("fuzz-config")


def run_cli(config: Path, scene: Path) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        status = main(["plan", "--config", str(config), str(scene)])
    return status, err.getvalue()


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(key=st.sampled_from(KEYS), value=toml_values)
def test_the_cli_prints_the_loaders_one_line_and_exits_2(workdir: Path, key: Key, value: Any) -> None:
    config, scene = workdir / "fuzz.toml", workdir / "no-scene.json"
    config.write_text(document(key, value), encoding="utf-8")
    try:
        parse_config(config.read_text(encoding="utf-8"), str(config))
        message = f"{scene}: cannot read: No such file or directory"  # a valid configuration: on to the scene
    except ConfigError as exc:
        message = str(exc)
    assert run_cli(config, scene) == (2, message + "\n")


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (b'robot_id = "caf\xe9"\n', "not valid TOML (not UTF-8 text)"),
        (b"[arm]\nport = 1" + b"0" * 5000 + b"\n", "not valid TOML: Exceeds the limit"),
        (b"x = " + b"[" * 100_000, "not valid TOML: nested too deeply"),
        (b'[zenoh]\nconfig_file = "/nonexistent/zenoh.json5"\n', 'zenoh.config_file: no such file: "/nonexistent'),
        (b"[arm]\njoint_max_speed = [" + b"1.0, " * 100_000 + b"]\n", "arm.joint_max_speed: expected a list of 6"),
    ],
)
def test_hostile_configs_are_one_short_line(workdir: Path, data: bytes, message: str) -> None:
    config = workdir / "bad.toml"
    config.write_bytes(data)
    status, err = run_cli(config, workdir / "no-scene.json")
    assert status == 2 and err.startswith(f"{config}: {message}") and err.count("\n") == 1, err
    assert len(err) < len(str(config)) + 200, err


def test_the_installed_command_prints_one_line_and_no_traceback(tmp_path: Path) -> None:
    config = tmp_path / "bad.toml"
    config.write_bytes(b"x = " + b"[" * 100_000)
    done = subprocess.run(
        [sys.executable, "-m", "harvestd", "plan", "--config", str(config), "scene.json"],
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, "OPENBLAS_NUM_THREADS": "1"},
    )
    assert done.returncode == 2 and done.stdout == ""
    assert done.stderr == f"{config}: not valid TOML: nested too deeply\n"
