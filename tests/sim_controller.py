"""The simulated ARCS controller in a thread with a plain control connection, as the tests share it:
powered up on its own (`PoweredController`), or with a greenhouse's world on its tool outputs for a
daemon to harvest (`WorldController`)."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from harvestd.commands.run import SIMULATOR_PRIORITY, start_realtime
from harvestd.config import Config
from harvestd.drivers.aubo_sync import AuboSyncClient
from sim_drivers.arcs import SimArcsThread, SimArmParams
from sim_drivers.world import SimWorld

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


class WorldController:
    """The simulated controller as `harvestd run --sim` starts it (real-time, below the servo loop), greenhouse
    `seed`'s world on its tool outputs, the arm at home, and a control connection; `base` the config to run
    a daemon against it."""

    def __init__(self, seed: int, extra_methods: dict[str, Callable[..., Any]] | None = None) -> None:
        self.base = dataclasses.replace(Config().with_sim(), scene=dataclasses.replace(Config().scene, seed=seed))
        self.world = SimWorld.from_seed(seed, self.base)
        home = tuple(np.radians(self.base.arm.home_deg))
        quick = SimArmParams(poweron_s=0.02, brake_release_s=0.02, poweroff_s=0.02, initial_q=home)
        self.sim = SimArcsThread(arm=quick, on_tool_output=self.world.on_tool_output, extra_methods=extra_methods)
        self.host, self.port = start_realtime(self.sim, SIMULATOR_PRIORITY)
        self.control = AuboSyncClient(self.host, self.port, timeout=WAIT_S)
        self.control.connect()

    def close(self) -> None:
        self.control.close()
        self.sim.stop()
