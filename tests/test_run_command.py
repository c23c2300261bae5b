"""The interim `harvestd run`: bring-up against the simulated controller, and the one-line start-up errors.

A setting the daemon needs that is wrong (the recording's path, zenoh's endpoints, the detector's weights)
is found before the arm moves: against a simulated controller in this process (a real TCP server), the
arm is still powered off where it started, and the error is the only line on stderr.
"""

from __future__ import annotations

import socket
from collections.abc import Iterator
from pathlib import Path

import pytest

from harvestd.cli import main
from harvestd.config import Config
from sim_drivers.arcs import RobotMode, RobotSnapshot, SimArcsThread


def test_run_sim_powers_up_and_homes(tmp_path, capsys):
    config = tmp_path / "config.toml"
    config.write_text("[arm]\nhome_speed = 3.0\nhome_acceleration = 10.0\n")
    assert main(["run", "--sim", "--config", str(config)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("controller 127.0.0.1:") and lines[0].endswith("(simulated)")
    assert lines[1] == "connected, robot rob1, safety Normal"
    assert lines[2].startswith("powered up: PowerOff -> ") and " -> Running in " in lines[2]
    assert lines[3].startswith(f"homed to {list(Config().arm.home_deg)} deg in ")


def test_unreachable_controller_is_one_line_and_exit_2(tmp_path, capsys):
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    config = tmp_path / "config.toml"
    config.write_text(
        f'[arm]\nhost = "127.0.0.1"\nport = {port}\nconnect_retries = 2\nreconnect_backoff_min_s = 0.01\n'
    )
    assert main(["run", "--config", str(config)]) == 2
    err = capsys.readouterr().err
    assert err == f"cannot reach the arm controller after 3 attempts: 127.0.0.1:{port}: Connection refused\n"


def test_a_robot_name_the_controller_does_not_have_is_one_line_and_exit_2(tmp_path, capsys):
    config = tmp_path / "config.toml"
    config.write_text('[arm]\nrobot_name = "rob2"\n')
    assert main(["run", "--sim", "--config", str(config)]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1
    assert "no robot 'rob2' (arm.robot_name); the controller has ['rob1']" in err[0]


def test_a_simulator_port_in_use_is_one_line_and_exit_2(tmp_path, capsys):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        config = tmp_path / "config.toml"
        config.write_text(f"[sim]\nport = {port}\n")
        assert main(["run", "--sim", "--config", str(config)]) == 2
    assert (
        capsys.readouterr().err == f"simulated controller: cannot listen on 127.0.0.1:{port}: Address already in use\n"
    )


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class Controller:
    """The simulated controller in this process, so the test sees what the arm did."""

    def __init__(self) -> None:
        self.sim = SimArcsThread()
        self.host, self.port = self.sim.start()

    def state(self) -> RobotSnapshot:
        return self.sim.state()


@pytest.fixture
def controller() -> Iterator[Controller]:
    controller = Controller()
    try:
        yield controller
    finally:
        controller.sim.stop()


def settings_file(tmp_path: Path, controller: Controller, listen: str, extra: str = "") -> Path:
    """The daemon on `controller` (not `--sim`, so it stays in this test's hands), with the simulated camera."""
    host, port = controller.host, controller.port
    config = tmp_path / "config.toml"
    config.write_text(
        f'[arm]\nhost = "{host}"\nport = {port}\nconnect_retries = 0\n'
        f'[camera]\ndriver = "sim"\n[zenoh]\nlisten = ["{listen}"]\n{extra}'
    )
    return config


def busy_endpoint() -> tuple[socket.socket, str]:
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen()
    return busy, f"tcp/127.0.0.1:{busy.getsockname()[1]}"


@pytest.mark.parametrize(
    ("case", "message"),
    [
        ("record a folder", "{tmp}: cannot write the recording: it is a folder; give a file name"),
        ("record in a missing folder", "{tmp}/missing/run.mcap: cannot write the recording: no folder {tmp}/missing"),
        ("record where nobody may write", "/sys/harvest.mcap: cannot write the recording: Permission denied"),
        ("weights missing", "detector.weights: no such file: {tmp}/nope.pt"),
        ("zenoh endpoint taken", "zenoh: cannot open a session (listening on {busy}): "),
        ("zenoh endpoint garbage", '{config}: zenoh.listen: "garbage" is not a zenoh endpoint: expected '),
    ],
)
def test_a_bad_setting_is_one_line_and_exit_2_before_the_arm_moves(tmp_path, capsys, controller, case, message):
    busy, taken = busy_endpoint()
    listen = {"zenoh endpoint taken": taken, "zenoh endpoint garbage": "garbage"}.get(
        case, f"tcp/127.0.0.1:{free_port()}"
    )
    extra = f'[detector]\nweights = "{tmp_path}/nope.pt"\n' if case == "weights missing" else ""
    config = settings_file(tmp_path, controller, listen, extra)
    record = {
        "record a folder": str(tmp_path),
        "record in a missing folder": f"{tmp_path}/missing/run.mcap",
        "record where nobody may write": "/sys/harvest.mcap",
    }.get(case)
    with busy:
        status = main(["run", "--config", str(config), *(["--record", record] if record else [])])
    out, err = capsys.readouterr()

    assert status == 2
    assert err.count("\n") == 1 and err.startswith(message.format(tmp=tmp_path, busy=taken, config=config)), err
    assert ".rs" not in err and "Traceback" not in err
    assert "connected" not in out and "powered up" not in out and "homed" not in out, out
    arm = controller.state()
    assert arm.mode is RobotMode.PowerOff and arm.q == (0.0,) * 6  # never powered up, never moved
    assert arm.counters["moves"] == 0 and arm.counters["servo_accepted"] == 0


def test_a_start_up_error_after_homing_is_still_one_line(tmp_path, capsys, controller):
    weights = tmp_path / "broken.pt"
    weights.write_bytes(b"not a model")  # there, so found only when the worker loads it, while the arm homes
    extra = f'[detector]\nweights = "{weights}"\n'
    config = settings_file(tmp_path, controller, f"tcp/127.0.0.1:{free_port()}", extra)
    assert main(["run", "--config", str(config)]) == 2
    out, err = capsys.readouterr()
    assert err.count("\n") == 1 and str(weights) in err, err
    assert "fault" not in out and "servo process" not in out + err, out  # its end on the way out is no fault
    assert controller.state().servo_mode == 0  # and the arm left servo mode


def test_a_start_that_fails_before_the_recording_leaves_the_last_one_where_it_is(tmp_path, capsys, controller):
    last = tmp_path / "harvest.mcap"
    last.write_bytes(b"the last run's recording")
    busy, taken = busy_endpoint()
    config = settings_file(tmp_path, controller, taken)
    with busy:
        assert main(["run", "--config", str(config), "--record", str(last)]) == 2
    assert capsys.readouterr().err.startswith(f"zenoh: cannot open a session (listening on {taken}): ")
    assert last.read_bytes() == b"the last run's recording"  # neither moved aside nor replaced
    assert sorted(p.name for p in tmp_path.iterdir()) == ["config.toml", "harvest.mcap"]
