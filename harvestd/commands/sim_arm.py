"""`harvestd sim-arm [--host H] [--port P] [--world SEED] [--parent PID]`: the simulated AUBO ARCS controller alone.

Prints its address in one line once it listens, then serves until SIGINT or SIGTERM and exits 0.
An address it cannot listen on is a user error (one line, exit 2). With `--world SEED` the greenhouse
of SEED sits on its tool outputs (`sim_drivers.world_rpc`: cuts and releases decided as in `--sim`,
read back with `Sim.getWorld`); with `--parent PID` it ends when that process does, however it ends:
`harvestd run --sim` starts it so, as the cell's controller beside the daemon.
"""

from __future__ import annotations

import argparse
import asyncio
import ctypes
import os
import signal
import sys

from harvestd.config import Config
from harvestd.drivers.aubo_types import os_error_text
from harvestd.errors import HarvestdError
from sim_drivers.arcs import SimArcsServer
from sim_drivers.world import SimWorld
from sim_drivers.world_rpc import world_methods

_PR_SET_PDEATHSIG = 1
SWITCH_INTERVAL_S = 0.0005  # a thread of this process (the world's builder's results) gives the GIL back soon


def main(args: argparse.Namespace, config: Config) -> int:
    if args.parent is not None:
        _end_with(args.parent)
    model = config.arm.model
    world = None if args.world is None else SimWorld.from_seed(args.world, config)
    server = SimArcsServer(
        host=args.host,
        port=args.port,
        model=model,
        cycle_s=config.sim.cycle_s,
        on_tool_output=None if world is None else world.on_tool_output,
        extra_methods=None if world is None else world_methods(world, config),
    )
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    about = model if world is None else f"{model}, greenhouse {args.world}"
    asyncio.run(_serve(server, f"sim-arm: cannot listen on {args.host}:{args.port}", about))
    return 0


def _end_with(parent: int) -> None:
    """SIGTERM (a clean stop) when `parent` exits; at once if it already has."""
    ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    if os.getppid() != parent:
        raise HarvestdError(f"sim-arm: the parent process {parent} is gone")


async def _serve(server: SimArcsServer, listen_error: str, about: str) -> None:
    try:
        port = await server.start()
    except OSError as exc:
        raise HarvestdError(f"{listen_error}: {os_error_text(exc)}") from None
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    print(f"sim-arm: simulated AUBO ARCS controller ({about}) listening on {server.host}:{port}", flush=True)
    try:
        await stop.wait()
    finally:
        await server.stop()
