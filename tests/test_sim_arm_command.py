"""`harvestd sim-arm` as a subprocess and `SimArcsThread`, each driven by a plain blocking socket client."""

from __future__ import annotations

import json
import select
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from harvestd.drivers.json_stream import JsonStreamDecoder
from sim_drivers.arcs import SimArcsThread, SimArmParams

START_TIMEOUT_S = 60.0  # a cold interpreter imports numpy and pinocchio; the machine is shared


class BlockingClient:
    """A few lines of `socket`: what any independent program would write to talk to the controller."""

    def __init__(self, host: str, port: int) -> None:
        self.sock = socket.create_connection((host, port), timeout=5.0)
        self.decoder = JsonStreamDecoder()
        self.next_id = 0

    def call(self, method: str, *params: object) -> object:
        self.next_id += 1
        request = {"jsonrpc": "2.0", "id": self.next_id, "method": method, "params": list(params)}
        self.sock.sendall(json.dumps(request).encode())
        while not (replies := self.decoder.feed(self.sock.recv(65536))):
            pass
        assert replies[0]["id"] == self.next_id and "result" in replies[0], replies
        return replies[0]["result"]

    def wait_mode(self, mode: str) -> None:
        deadline = time.monotonic() + 5.0
        while self.call("rob1.RobotState.getRobotModeType") != mode:
            assert time.monotonic() < deadline, f"never reached {mode}"
            time.sleep(0.01)

    def close(self) -> None:
        self.sock.close()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_sim_arm(port: int) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "harvestd", "sim-arm", "--host", "127.0.0.1", "--port", str(port)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def first_line(process: subprocess.Popen[str]) -> str:
    assert process.stdout is not None
    ready, _, _ = select.select([process.stdout], [], [], START_TIMEOUT_S)
    assert ready, "sim-arm printed nothing"
    return process.stdout.readline()


@pytest.mark.parametrize("stop_signal", [signal.SIGINT, signal.SIGTERM])
def test_sim_arm_serves_an_independent_client_and_stops_on_a_signal(stop_signal):
    port = free_port()
    process = start_sim_arm(port)
    try:
        line = first_line(process)
        assert f"127.0.0.1:{port}" in line and line.count("\n") == 1
        client = BlockingClient("127.0.0.1", port)
        assert client.call("getRobotNames") == ["rob1"]
        assert client.call("rob1.RobotManage.poweron") == 0
        client.wait_mode("Idle")
        assert client.call("rob1.RobotManage.startup") == 0
        client.wait_mode("Running")
        assert client.call("rob1.MotionControl.moveJoint", [0.2] * 6, 8.0, 2.0, 0.0, 0.0) == 0
        while client.call("rob1.RobotState.isSteady") is not True:
            time.sleep(0.01)
        assert np.allclose(client.call("rob1.RobotState.getJointPositions"), 0.2)
        client.close()
        process.send_signal(stop_signal)
        assert process.wait(timeout=10) == 0
        assert process.stderr is not None and "Traceback" not in process.stderr.read()
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()


def test_sim_arm_on_a_busy_port_is_a_one_line_error():
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        result = subprocess.run(
            [sys.executable, "-m", "harvestd", "sim-arm", "--port", str(port)],
            capture_output=True,
            text=True,
            timeout=START_TIMEOUT_S,
        )
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1 and f"cannot listen on 127.0.0.1:{port}" in result.stderr


def test_thread_runs_the_controller_beside_a_blocking_caller():
    outputs = []
    sim = SimArcsThread(
        arm=SimArmParams(poweron_s=0.02, brake_release_s=0.02, poweroff_s=0.02),
        on_tool_output=lambda index, value, q: outputs.append((index, value)),
    )
    host, port = sim.start()
    try:
        assert host == "127.0.0.1"
        client = BlockingClient(host, port)
        assert client.call("rob1.RobotManage.poweron") == 0
        client.wait_mode("Idle")
        assert client.call("rob1.RobotManage.startup") == 0
        client.wait_mode("Running")
        assert client.call("rob1.MotionControl.setServoModeSelect", 1) == 0
        assert client.call("rob1.MotionControl.servoJoint", [0.01] * 6, 0, 0, 0.008, 0.05, 150) == 0
        assert client.call("rob1.IoControl.setToolDigitalOutput", 1, True) == 0
        next_index, log = sim.servo_log()
        assert next_index == 1 and np.allclose(log[0, 1:], 0.01)
        assert sim.state().tool_outputs[1] is True and outputs == [(1, True)]
        client.close()
    finally:
        sim.stop()
    with pytest.raises(OSError):
        socket.create_connection((host, port), timeout=1.0)


def test_thread_reports_a_port_it_cannot_bind():
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        sim = SimArcsThread(port=busy.getsockname()[1])
        with pytest.raises(OSError):
            sim.start()
        sim.stop()
