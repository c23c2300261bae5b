"""The simulated ARCS controller in a thread, powered up and running, with a plain control connection:
the rig the servo, security and hostile-reply tests share."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

import numpy as np

from harvestd.drivers.aubo_sync import AuboSyncClient
from sim_drivers.arcs import SimArcsThread, SimArmParams

WAIT_S = 5.0  # an upper bound for waits, never a timing assertion


def wait_for(condition: Callable[[], bool], what: str) -> None:
    deadline = time.monotonic() + WAIT_S
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.005)


class PoweredController:
    """`SimArcsThread` with quick power transitions, the arm at `initial_q`, and `control` connected."""

    def __init__(self, initial_q: Sequence[float], power_up: bool = True) -> None:
        quick = SimArmParams(poweron_s=0.01, brake_release_s=0.01, poweroff_s=0.01, initial_q=tuple(initial_q))
        self.sim = SimArcsThread(arm=quick)
        self.host, self.port = self.sim.start()
        self.control = AuboSyncClient(self.host, self.port, timeout=WAIT_S)
        self.control.connect()
        if power_up:
            self.power_up()

    def power_up(self) -> None:
        self.control.call("rob1.RobotManage.poweron")
        wait_for(lambda: self.control.call("rob1.RobotState.getRobotModeType") == "Idle", "Idle")
        self.control.call("rob1.RobotManage.startup")
        wait_for(lambda: self.control.call("rob1.RobotState.getRobotModeType") == "Running", "Running")

    def q(self) -> np.ndarray:
        return np.array(self.sim.state().q)

    def servo_log(self) -> np.ndarray:
        return self.sim.servo_log(0)[1]

    def close(self) -> None:
        self.control.close()
        self.sim.stop()
