"""`harvestd run [--config FILE] [--sim] [--bunches N] [--record FILE.mcap] [--seed S]`: the daemon.

Without `--sim` it runs as a systemd service until SIGTERM: homed and idle, harvesting on `cmd/start`
(at once with `harvest.autostart`). With `--sim` (the same as `arm.driver = "sim"` and `camera.driver =
"sim"`) the simulated ARCS controller runs in this process on loopback, the simulated D415 in the
daemon's worker looks at the greenhouse of `scene.seed` (`--seed`), and a `SimWorld` decides from the
controller's tool outputs what each cut really did; the daemon harvests every ripe truss it can (or
`--bunches N`), prints one line per truss and a summary, and exits 0 (1 if a fault stopped it: with
nobody to send `resume`, a `--sim` run stops the arm and ends rather than holding the fault forever).

The simulator thread is started at SCHED_FIFO `SIMULATOR_PRIORITY`, below the servo thread, when the
process may: a real controller answers from a real-time core, and an in-process simulator scheduled
like any other thread would make its own latency look like the daemon's.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import logging
import sys
import threading
from collections.abc import Iterator
from concurrent.futures import Future

from harvestd.config import Config
from harvestd.daemon import Daemon
from harvestd.drivers.aubo_types import os_error_text
from harvestd.errors import ControllerError
from harvestd.realtime import make_current_thread_realtime
from harvestd.worker import SimScene
from sim_drivers.arcs import SimArcsThread
from sim_drivers.world import SimWorld

SIMULATOR_PRIORITY = 70  # below servo.realtime_priority (80 by default)


def main(args: argparse.Namespace, config: Config) -> int:
    config = with_arguments(config, args)
    simulated = config.arm.driver == "sim" and config.camera.driver == "sim"
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr, format="%(levelname)s %(name)s: %(message)s")
    world = SimWorld.from_seed(config.scene.seed, config) if config.camera.driver == "sim" else None
    with simulated_controller(config, world) as config:
        daemon = Daemon(config, scene_source=None if world is None else WorldScene(world), exit_when_done=simulated)
        return asyncio.run(daemon.run())


def with_arguments(config: Config, args: argparse.Namespace) -> Config:
    """The configuration with the command line's overrides applied."""
    if args.sim:
        config = config.with_sim()
    if args.record is not None:
        config = dataclasses.replace(config, record=dataclasses.replace(config.record, path=args.record))
    if args.seed is not None:
        config = dataclasses.replace(config, scene=dataclasses.replace(config.scene, seed=args.seed))
    if args.bunches is not None:
        config = dataclasses.replace(config, harvest=dataclasses.replace(config.harvest, bunches=args.bunches))
    return config


class WorldScene:
    """The daemon's view of the simulated world: what the simulated camera shows; one greenhouse, then done."""

    def __init__(self, world: SimWorld) -> None:
        self.world = world

    def scene(self) -> SimScene:
        return SimScene(self.world.greenhouse.seed, self.world.removed)

    def next_scene(self) -> bool:
        return False


@contextlib.contextmanager
def simulated_controller(config: Config, world: SimWorld | None) -> Iterator[Config]:
    """The configuration to run with: as given, or pointing at a simulated controller started here."""
    if config.arm.driver != "sim":
        print(f"controller {config.arm.host}:{config.arm.port}", flush=True)
        yield config
        return
    sim = SimArcsThread(
        port=config.sim.port,
        model=config.arm.model,
        cycle_s=config.sim.cycle_s,
        on_tool_output=None if world is None else world.on_tool_output,
    )
    try:
        host, port = start_realtime(sim, SIMULATOR_PRIORITY)
    except OSError as exc:
        reason = os_error_text(exc)
        raise ControllerError(f"simulated controller: cannot listen on 127.0.0.1:{config.sim.port}: {reason}") from None
    print(f"controller {host}:{port} (simulated)", flush=True)
    try:
        yield dataclasses.replace(config, arm=dataclasses.replace(config.arm, host=host, port=port))
    finally:
        sim.stop()


def start_realtime(sim: SimArcsThread, priority: int) -> tuple[str, int]:
    """`sim.start()` from a thread at SCHED_FIFO `priority` (when permitted), so the simulator's thread inherits it."""
    started: Future[tuple[str, int]] = Future()

    def start() -> None:
        make_current_thread_realtime(priority)
        try:
            started.set_result(sim.start())
        except Exception as exc:  # handed to the caller, who re-raises it
            started.set_exception(exc)

    starter = threading.Thread(target=start, name="sim-starter")
    starter.start()
    starter.join()
    return started.result()
