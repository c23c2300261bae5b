"""`harvestd sim-arm`: the simulated AUBO ARCS controller alone, in the foreground.

Prints its address in one line once it listens, then serves until SIGINT or SIGTERM and exits 0.
An address it cannot listen on is a user error (one line, exit 2).
"""

from __future__ import annotations

import argparse
import asyncio
import signal

from harvestd.config import Config
from harvestd.errors import HarvestdError
from sim_drivers.arcs import SimArcsServer


def main(args: argparse.Namespace, config: Config) -> int:
    model = config.arm.model
    server = SimArcsServer(host=args.host, port=args.port, model=model, cycle_s=config.sim.cycle_s)
    asyncio.run(_serve(server, f"sim-arm: cannot listen on {args.host}:{args.port}", model))
    return 0


async def _serve(server: SimArcsServer, listen_error: str, model: str) -> None:
    try:
        port = await server.start()
    except OSError as exc:
        raise HarvestdError(f"{listen_error}: {exc.strerror or exc}") from None
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    print(f"sim-arm: simulated AUBO ARCS controller ({model}) listening on {server.host}:{port}", flush=True)
    try:
        await stop.wait()
    finally:
        await server.stop()
