"""`python -m daemon_process CONFIG`: the daemon as a process of its own, on a controller that outlives it.

`harvestd run --sim` ends its simulated controller with the daemon, so a `kill -9` there takes the gripper's
state with it; here the controller (and the world on its tool outputs) is the test's, and the simulated camera
looks at that world through `Sim.getWorld`, as `run --sim` does with its own.
"""

from __future__ import annotations

import asyncio
import sys

from harvestd.commands.run import RemoteWorldScene
from harvestd.config import load_config
from harvestd.daemon import Daemon
from harvestd.drivers.aubo_sync import AuboSyncClient


def main(config_file: str) -> int:
    config = load_config(config_file)
    with AuboSyncClient(config.arm.host, config.arm.port, timeout=5.0) as control:
        return asyncio.run(Daemon(config, scene_source=RemoteWorldScene(control)).run())


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
