"""Configuration: the shipped config.toml equals the defaults, and every bad value names its key."""

import json
from pathlib import Path

import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st

from harvestd.cli import main
from harvestd.config import Config, is_key_chunk, load_config, parse_config
from harvestd.errors import ConfigError
from harvestd.telemetry import keys

REPO = Path(__file__).resolve().parents[1]


def test_shipped_config_lists_exactly_the_defaults():
    assert load_config(REPO / "config.toml") == Config()


def test_every_key_of_the_schema_is_in_the_shipped_file():
    text = (REPO / "config.toml").read_text()
    import dataclasses
    import tomllib

    raw = tomllib.loads(text)
    for section in dataclasses.fields(Config):
        value = getattr(Config(), section.name)
        if dataclasses.is_dataclass(value):
            assert set(raw[section.name]) == {f.name for f in dataclasses.fields(value)}, section.name
        else:
            assert section.name in raw


def test_partial_file_keeps_other_defaults():
    config = parse_config("[arm]\nport = 40000\n")
    assert config.arm.port == 40000
    assert config.arm.host == Config().arm.host
    assert config.planner == Config().planner


def test_values_are_frozen_and_typed():
    config = parse_config('[arm]\njoint_max_speed = [1, 1, 1, 2, 2, 2]\n[zenoh]\nconnect = ["tcp/10.0.0.2:7447"]\n')
    assert config.arm.joint_max_speed == (1.0, 1.0, 1.0, 2.0, 2.0, 2.0)
    assert all(isinstance(v, float) for v in config.arm.joint_max_speed)
    assert config.zenoh.connect == ("tcp/10.0.0.2:7447",)
    with pytest.raises(AttributeError):
        config.arm.port = 1  # type: ignore[misc]


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('[arm]\nport = "abc"', 'config.toml: arm.port: expected an integer 1-65535, got "abc"'),
        ("[arm]\nport = 70000", "config.toml: arm.port: expected an integer 1-65535, got 70000"),
        ("[arm]\nport = 1.5", "config.toml: arm.port: expected an integer 1-65535, got 1.5"),
        ("[arm]\nportt = 1", "config.toml: arm.portt: unknown key"),
        ("colour = 1", "config.toml: colour: unknown key"),
        ("arm = 1", "config.toml: arm: expected a table, got 1"),
        ("[arm]\njoint_max_speed = [-1, 1, 1, 1, 1, 1]", "config.toml: arm.joint_max_speed: expected a list of 6"),
        ("[arm]\njoint_max_speed = [1, 1]", "config.toml: arm.joint_max_speed: expected a list of 6"),
        ('[arm]\nmodel = "aubo_i13"', "config.toml: arm.model: expected one of"),
        ('[harvest]\nautostart = "yes"', 'config.toml: harvest.autostart: expected a boolean, got "yes"'),
        ("[planner]\nd1 = -0.1", "config.toml: planner.d1: expected a number 0-1, got -0.1"),
        ("[servo]\nrate_hz = nan", "config.toml: servo.rate_hz: expected a number"),
        ("[zenoh]\nconnect = [7447]", "config.toml: zenoh.connect: expected a list of strings, got [7447]"),
        ("[arm]\nhome_deg = [0, 0, 0, 0, 0, 200]", "config.toml: arm.home_deg: joint 6 at 200 is outside its limits"),
        ('[detector]\npick_point_class = "stem"', "config.toml: detector.pick_point_class"),
        ('robot_id = "a/b"', "config.toml: robot_id: expected a non-empty name"),
        ("[arm\nport = 1", "config.toml: not valid TOML"),
        ("[calibration]\nmin_poses = 20", "config.toml: calibration.min_poses: above calibration.poses"),
        ("[calibration]\nboard_squares = [20, 20]", "config.toml: calibration.board_squares: a 20x20 board has 200"),
        ("[calibration]\nboard_marker = 0.04", "config.toml: calibration.board_marker: must be smaller than"),
        (
            '[calibration]\nsetup = "eye"',
            'config.toml: calibration.setup: expected one of "eye_to_hand", "eye_in_hand"',
        ),
        (
            "[camera]\nflange_from_camera_quat_xyzw = [0, 0, 0.5, 0.5]",
            "config.toml: camera.flange_from_camera_quat_xyzw: not",
        ),
        ("[sim]\ncamera_xyz = [0.3, 0.1]", "config.toml: sim.camera_xyz: expected [] or a list of 3 numbers, got [0.3"),
        (
            "[sim]\ncamera_xyz = [0.3, 0.1, 0.4]",
            "config.toml: sim.camera_xyz: give it and sim.camera_quat_xyzw together",
        ),
        (
            "[sim]\nboard_xyz = [0, 0, 0]\nboard_quat_xyzw = [1, 1, 0, 0]",
            "config.toml: sim.board_quat_xyzw: not a unit",
        ),
    ],
)
def test_bad_values_name_the_key(text, message):
    with pytest.raises(ConfigError) as info:
        parse_config(text)
    assert str(info.value).startswith(message)
    assert "\n" not in str(info.value)


def test_cli_prints_one_line_and_exits_2(tmp_path, capsys):
    bad = tmp_path / "config.toml"
    bad.write_text('[arm]\nport = "abc"\n')
    assert main(["plan", "--config", str(bad), str(tmp_path / "scene.json")]) == 2
    err = capsys.readouterr().err
    assert err == f'{bad}: arm.port: expected an integer 1-65535, got "abc"\n'


def test_missing_config_file_is_a_clear_error(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "nope.toml")


def test_a_file_that_starts_with_a_byte_order_mark_loads(tmp_path):
    path = tmp_path / "config.toml"
    path.write_text('robot_id = "row-7"\n[arm]\nport = 40000\n', encoding="utf-8-sig")  # as Notepad saves it
    assert path.read_bytes().startswith(b"\xef\xbb\xbf")
    config = load_config(path)
    assert config.robot_id == "row-7" and config.arm.port == 40000


@pytest.mark.parametrize(
    "robot_id", ["", "a/b", "row*", "$x", "a?b", "a#b", "row 7", "row\t7", "row\x007", "row\u200b7", "row\u00a07"]
)
def test_a_robot_id_that_is_no_zenoh_key_chunk_is_refused(robot_id):
    with pytest.raises(ConfigError, match=r"^config\.toml: robot_id: expected a non-empty name of printable") as info:
        parse_config(f"robot_id = {json.dumps(robot_id)}\n")
    assert json.dumps(robot_id) in str(info.value)  # shown escaped, so a zero-width space is visible


@settings(max_examples=200, deadline=None)
@given(st.text(max_size=12))
def test_every_robot_id_accepted_makes_canonical_zenoh_keys(robot_id):
    if not is_key_chunk(robot_id):
        return
    for key in keys(robot_id).values():
        assert str(zenoh.KeyExpr(key)) == key
        assert key.split("/")[1] == robot_id


@pytest.mark.parametrize(
    ("key", "endpoint", "problem"),
    [
        ("listen", "garbage", "expected <protocol>/<address>"),
        ("listen", "/127.0.0.1:7447", "expected <protocol>/<address>"),
        ("connect", "tcp/", "expected <protocol>/<address>"),
        ("connect", "tcp/10.0.0.2", "expected host:port after tcp/"),
        ("listen", "tcp/127.0.0.1:http", "expected host:port after tcp/"),
        ("listen", "udp/127.0.0.1:70000", "port 70000 is above 65535"),
    ],
)
def test_an_endpoint_that_does_not_parse_names_its_key_and_itself(key, endpoint, problem):
    with pytest.raises(ConfigError) as info:
        parse_config(f"[zenoh]\n{key} = [{json.dumps(endpoint)}]\n")
    message = str(info.value)
    assert message.startswith(f"config.toml: zenoh.{key}: {json.dumps(endpoint)} is not a zenoh endpoint: {problem}")
    assert ".rs" not in message and "Json5Err" not in message


@pytest.mark.parametrize(
    "endpoint",
    [
        "tcp/127.0.0.1:7447",
        "tcp/[::1]:7447",
        "tcp/0.0.0.0:0#iface=eth0",
        "tls/harvester.local:7447?prio=1",
        "unixsock-stream//run/harvestd/zenoh.sock",
    ],
)
def test_an_endpoint_that_parses_is_kept_and_zenoh_parses_it_too(endpoint):
    assert parse_config(f"[zenoh]\nlisten = [{json.dumps(endpoint)}]\n").zenoh.listen == (endpoint,)
    zenoh.Config().insert_json5("listen/endpoints", json.dumps([endpoint]))


def test_monitor_refuses_a_robot_id_that_is_no_zenoh_key_chunk(capsys):
    with pytest.raises(SystemExit) as info:
        main(["monitor", "--robot", "row\u200b7", "--count", "1"])
    assert info.value.code == 2
    assert "--robot: expected a robot_id: printable, no spaces" in capsys.readouterr().err
