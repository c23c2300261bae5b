"""`harvestd run [--config FILE] [--sim] [--bunches N] [--record FILE.mcap] [--seed S]`: the daemon.

Without `--sim` it runs as a systemd service until SIGTERM: homed and idle, harvesting on `cmd/start`
(at once with `harvest.autostart`). With `--sim` (the same as `arm.driver = "sim"` and `camera.driver =
"sim"`) the simulated ARCS controller runs as a process of its own on loopback (`harvestd sim-arm
--world S`, with the greenhouse of `scene.seed` on its tool outputs deciding what each cut really did),
the simulated D415 in the daemon's worker looks at that greenhouse as the world reports it; the daemon
harvests every ripe truss it can (or `--bunches N`), prints one line per truss and a summary, and exits 0
(1 if a fault stopped it: with nobody to send `resume`, a `--sim` run stops the arm and ends rather than
holding the fault forever).

The simulator is a process of its own, at SCHED_FIFO `SIMULATOR_PRIORITY` below the servo loop when
permitted, and ends with the daemon: a real controller answers from its own real-time core, and one
sharing the daemon's GIL would make its latency look like the daemon's. (`start_realtime` starts the
in-process `SimArcsThread` of the tests the same way.)
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import logging
import os
import subprocess
import sys
import threading
from collections.abc import Iterator
from concurrent.futures import Future

from harvestd.config import Config
from harvestd.daemon import Daemon, SceneSource
from harvestd.drivers.aubo_sync import AuboSyncClient
from harvestd.errors import ControllerError
from harvestd.servo.realtime import make_current_thread_realtime
from harvestd.worker import SimScene
from sim_drivers.arcs import SimArcsThread
from sim_drivers.world import SimWorld
from sim_drivers.world_rpc import read_world

SIMULATOR_PRIORITY = 70  # below servo.realtime_priority (80 by default)


def main(args: argparse.Namespace, config: Config) -> int:
    config = with_arguments(config, args)
    simulated = config.arm.driver == "sim" and config.camera.driver == "sim"
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr, format="%(levelname)s %(name)s: %(message)s")
    with simulated_controller(config, args.config) as (config, scenes):
        daemon = Daemon(config, scene_source=scenes, exit_when_done=simulated)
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
    """The daemon's view of a simulated world in this process: what the simulated camera shows; one greenhouse."""

    def __init__(self, world: SimWorld) -> None:
        self.world = world

    def scene(self) -> SimScene:
        return SimScene(self.world.greenhouse.seed, self.world.removed)

    def next_scene(self) -> bool:
        return False


class RemoteWorldScene:
    """The same view of the world beside the simulated controller's process (`Sim.getWorld`)."""

    def __init__(self, control: AuboSyncClient) -> None:
        self.control = control

    def scene(self) -> SimScene:
        world = read_world(self.control.call)
        return SimScene(world.seed, world.removed)

    def next_scene(self) -> bool:
        return False


@contextlib.contextmanager
def simulated_controller(config: Config, config_file: str | None) -> Iterator[tuple[Config, SceneSource | None]]:
    """The configuration to run with (as given, or pointing at a simulated controller started here) and the
    simulated world the camera looks at, if any."""
    if config.arm.driver != "sim":
        print(f"controller {config.arm.host}:{config.arm.port}", flush=True)
        world = SimWorld.from_seed(config.scene.seed, config) if config.camera.driver == "sim" else None
        yield config, None if world is None else WorldScene(world)
        return
    with simulator_process(config, config_file) as (host, port), AuboSyncClient(host, port, timeout=5.0) as control:
        print(f"controller {host}:{port} (simulated)", flush=True)
        config = dataclasses.replace(config, arm=dataclasses.replace(config.arm, host=host, port=port))
        yield config, RemoteWorldScene(control) if config.camera.driver == "sim" else None


@contextlib.contextmanager
def simulator_process(config: Config, config_file: str | None) -> Iterator[tuple[str, int]]:
    """`harvestd sim-arm` on loopback with the greenhouse of `scene.seed`, ending with this process."""
    command = [sys.executable, "-m", "harvestd", "sim-arm", "--port", str(config.sim.port)]
    command += ["--world", str(config.scene.seed), "--parent", str(os.getpid())]
    if config_file is not None:
        command += ["--config", config_file]
    # A session of its own: Ctrl-C reaches the daemon, which stops the arm before the controller goes.
    process = subprocess.Popen(
        command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
    )
    try:
        assert process.stdout is not None and process.stderr is not None
        line = process.stdout.readline()
        if " listening on " not in line:
            process.wait(10.0)
            errors = process.stderr.read().strip().splitlines()
            reason = errors[-1].removeprefix("sim-arm: ") if errors else "it did not start"
            raise ControllerError(f"simulated controller: {reason}")
        host, _, port = line.rsplit(" ", 1)[-1].strip().rpartition(":")
        with contextlib.suppress(PermissionError):
            os.sched_setscheduler(process.pid, os.SCHED_FIFO, os.sched_param(SIMULATOR_PRIORITY))
        yield host, int(port)
    finally:
        process.terminate()
        try:
            process.wait(10.0)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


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
