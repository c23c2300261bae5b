"""`harvestd run` (interim, until the daemon lands): bring the arm up, homed and idle, and say what happened.

With `--sim` (or `arm.driver = "sim"`) the simulated ARCS controller runs in-process on loopback; otherwise
the controller at `arm.host:arm.port` is reached with bounded retries. Either way: connect, check the robot
name, power up to Running, home to `arm.home_deg` with moveJoint, one line per step. A controller that is
unreachable or refuses start-up is a `ControllerError`: one line on stderr, exit 2.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import math
import time
from collections.abc import Iterator

from harvestd.config import ArmConfig, Config
from harvestd.drivers.aubo_rpc import AuboRpcClient
from harvestd.drivers.aubo_types import AuboConnectionError, AuboError, os_error_text
from harvestd.errors import ControllerError

POWER_UP_TIMEOUT_S = 30.0


def main(args: argparse.Namespace, config: Config) -> int:
    if args.sim:
        config = config.with_sim()
    with _controller(config) as (arm, label):
        print(f"controller {arm.host}:{arm.port} ({label})", flush=True)
        asyncio.run(_bring_up(arm))
    return 0


@contextlib.contextmanager
def _controller(config: Config) -> Iterator[tuple[ArmConfig, str]]:
    """The arm configuration to connect with: the configured controller, or a simulated one started here."""
    if config.arm.driver != "sim":
        yield config.arm, "configured"
        return
    from sim_drivers.arcs import SimArcsThread

    sim = SimArcsThread(port=config.sim.port, model=config.arm.model, cycle_s=config.sim.cycle_s)
    try:
        host, port = sim.start()
    except OSError as exc:
        reason = os_error_text(exc)
        raise ControllerError(f"simulated controller: cannot listen on 127.0.0.1:{config.sim.port}: {reason}") from None
    try:
        yield dataclasses.replace(config.arm, host=host, port=port), "simulated"
    finally:
        sim.stop()


async def _bring_up(arm: ArmConfig) -> None:
    client = AuboRpcClient.from_config(arm)
    try:
        await client.connect_with_retries(arm.connect_retries)
    except AuboConnectionError as exc:
        raise ControllerError(str(exc)) from None
    try:
        names = await client.robot_names()
        if arm.robot_name not in names:
            raise ControllerError(
                f"{client.address}: no robot {arm.robot_name!r} (arm.robot_name); the controller has {list(names)}"
            )
        print(f"connected, robot {arm.robot_name}, safety {await client.safety_mode()}", flush=True)
        start = time.monotonic()
        modes = await client.power_up(POWER_UP_TIMEOUT_S)
        print(f"powered up: {' -> '.join(modes)} in {time.monotonic() - start:.1f} s", flush=True)
        q_home = [math.radians(d) for d in arm.home_deg]
        seconds = await client.home(q_home, speed=arm.home_speed, acceleration=arm.home_acceleration)
        print(f"homed to {list(arm.home_deg)} deg in {seconds:.1f} s", flush=True)
        print("idle (the harvest cycle comes with the daemon)", flush=True)
    except AuboError as exc:
        raise ControllerError(f"arm start-up failed: {exc}") from None
    finally:
        await client.close()
