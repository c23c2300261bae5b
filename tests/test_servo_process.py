"""What only the servo loop's own process adds: either side dying, and a controller that is not there.

(Everything the loop does while both sides live runs on `ServoProcess` in `test_servo_loop.py`.)
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from test_servo_loop import (
    CONFIG,
    HOME,
    LIMITS,
    OFFSET,
    SETTINGS,
    WAIT_S,
    EventLog,
    _wait_for,
    arm_at,
    minimum_jerk,
)

from harvestd.drivers.aubo_types import AuboConnectionError
from harvestd.servo.messages import FaultReason, PhaseEntered, ServoFault, ServoStateError
from harvestd.servo.process import ServoProcess

REPO = Path(__file__).resolve().parents[1]


def test_the_servo_process_dying_mid_motion_is_a_fault_and_refuses_to_arm(controller):
    events = EventLog()
    servo = ServoProcess(arm_at(controller), LIMITS, SETTINGS, on_event=events)
    servo.start()
    try:
        servo.arm().result(WAIT_S)
        motion = servo.execute(minimum_jerk(HOME, HOME + OFFSET, 3.0, {"approach": 0.0}))
        events.wait_for(PhaseEntered)
        assert servo.alive

        os.kill(servo._process.pid, signal.SIGKILL)

        fault = events.wait_for(ServoFault)
        assert fault.reason is FaultReason.INTERNAL_ERROR and "not running" in fault.detail
        with pytest.raises(ServoFault):
            motion.result(WAIT_S)
        assert not servo.alive and not servo.armed
        with pytest.raises(ServoStateError, match="not running"):
            servo.arm().result(WAIT_S)
    finally:
        servo.stop()


PARENT = textwrap.dedent(
    """
    import dataclasses, sys, time
    import numpy as np
    from harvestd.config import Config
    from harvestd.control.limiter import JointLimits
    from harvestd.servo.settings import ServoSettings
    from harvestd.servo.trajectory import StreamTrajectory
    from harvestd.servo.process import ServoProcess

    if __name__ == "__main__":
        config = Config()
        arm = dataclasses.replace(config.arm, host=sys.argv[1], port=int(sys.argv[2]))
        servo = ServoProcess(arm, JointLimits.from_arm_config(config.arm), ServoSettings.from_config(config))
        servo.start()
        q = servo.arm().result(10)
        s = np.linspace(0.0, 1.0, 1000)[:, None]
        servo.execute(StreamTrajectory.from_samples(q + 0.6 * (10 * s**3 - 15 * s**4 + 6 * s**5)))
        print(servo._process.pid, flush=True)
        time.sleep(60)
    """
)


def test_the_daemon_killed_mid_motion_leaves_the_arm_stopped_and_out_of_servo_mode(controller, tmp_path):
    script = tmp_path / "parent.py"
    script.write_text(PARENT)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    parent = subprocess.Popen(  # the script imports this checkout's harvestd, whichever one is installed
        [sys.executable, str(script), controller.host, str(controller.port)], stdout=subprocess.PIPE, text=True, env=env
    )
    try:
        child = int(parent.stdout.readline())
        _wait_for(lambda: controller.sim.state().servo_mode == 1)
        time.sleep(0.5)  # in the middle of the 8 s motion

        parent.kill()
        parent.wait(WAIT_S)

        _wait_for(lambda: controller.sim.state().servo_mode == 0)
        _wait_for(lambda: not _running(child))
        count = len(controller.servo_log())
        time.sleep(0.1)
        assert len(controller.servo_log()) == count  # nothing streams any more
        q = controller.control.call("rob1.RobotState.getJointPositions")
        assert np.max(np.abs(np.asarray(q) - HOME)) < 0.5  # stopped on the way, not run to the end
    finally:
        parent.kill()


def _running(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as stat:
            return stat.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def test_no_controller_at_the_address_is_a_connection_error_at_start():
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]  # nobody listens once it is closed
    arm = replace(CONFIG.arm, host="127.0.0.1", port=port, connect_timeout_s=0.5)
    servo = ServoProcess(arm, LIMITS, SETTINGS)
    with pytest.raises(AuboConnectionError):
        servo.start()
    servo.stop()
