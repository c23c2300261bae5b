"""The interim `harvestd run`: bring-up against the simulated controller, and the one-line start-up errors."""

from __future__ import annotations

import socket

from harvestd.cli import main
from harvestd.config import Config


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
