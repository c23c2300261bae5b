"""Soak: the daemon harvests `--trusses` simulated trusses in a row while faults are injected every few picks.

The daemon (`harvestd.daemon.Daemon`, worker process, zenoh, MCAP recording) runs on the simulated drivers
as `harvestd run --sim` does, one greenhouse after another (seed, seed + 1, ...). After every 2-5 trusses
(seeded random) one fault is injected at a random moment of the next truss's cycle, drawn from: the
controller's connections closed, replies delayed past the servo bound, every reply dropped, a stall of the
controller, a protective stop, an emergency stop. Once the daemon holds the fault (state `fault`), the
fault is cleared (the delay set back, the emergency stop released) and `resume` is sent, as an operator
would; the run goes on. Reported:

- picks completed (the daemon's outcomes, and the world's ground truth: trusses in the bin);
- faults injected, faults survived (detected, held, recovered from by `resume`, harvest going on),
  and the longest detection time;
- unsafe commands, which must be 0: servo targets the controller accepted while the daemon held a fault
  (after its stopJoint, or more than the in-flight targets after the detection), targets that jump more
  than the joint speed limits allow in one period, and faults never detected;
- memory: resident set of this process and of the worker process after the first truss and at the end.

    .venv/bin/python benchmarks/bench_soak.py [--trusses 200] [--seed 1] [--fault-seed 0] [--no-record]

The machine has 2 cores shared with whatever else runs: the run's duration and cycle times depend on it.

Measured (`--trusses 200 --seed 1 --fault-seed 0`, recording on; 2 cores shared with other helpers' jobs, load
average 5-10 throughout): 202 trusses over 71 greenhouses in 45.1 min; 140 picked (the world: 139 in the bin,
7 dropped), per-truss cycle time median 11.7 s; 52 faults injected (connection closed 11, replies delayed 11,
replies dropped 5, stall 9, protective stop 11, emergency stop 5), all 52 detected and survived, the longest
detection 1.32 s (replies delayed; the bound from the servo settings is 1.29 s + the VM's slack); 2 faults the
daemon held that were not injected (a servoJoint refused as not operable, cause not found; an internal error,
a truss recorded twice, fixed since), resumed too; unsafe commands 0; resident memory after truss 1 -> 202:
daemon 178 -> 203 MB (+25), worker 427 -> 437 MB (+9); recording 59.6 MB.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import os
import random
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np
from bench_daemon_timing import ArrivalLog, free_port, in_process_log

from harvestd.commands.run import SIMULATOR_PRIORITY, start_realtime
from harvestd.config import Config, HarvestConfig, RecordConfig, ServoConfig, ZenohConfig
from harvestd.control.limiter import JointLimits
from harvestd.daemon import Daemon
from harvestd.drivers.aubo_sync import AuboSyncClient
from harvestd.drivers.aubo_types import AuboConnectionError, AuboTimeoutError
from harvestd.states import State
from harvestd.worker import SimScene
from sim_drivers.arcs import SimArcsThread
from sim_drivers.greenhouse import generate_greenhouse
from sim_drivers.world import SimWorld, WorldEventKind

FAULTS = ("connection closed", "replies delayed", "replies dropped", "stall", "protective stop", "emergency stop")
# The VM's host stalls for tens of milliseconds: the stream tolerates longer silences than the defaults
# (as the daemon tests do); the bounds below follow the configuration.
SOAK_SERVO = ServoConfig(reply_timeout_s=0.25, max_missed_replies=4)
DETECTION_TIMEOUT_S = 30.0  # a fault not held by then counts as undetected (unsafe)
SPEED_TOLERANCE = 1.05  # a step between accepted targets beyond the joint speed limit by this factor is unsafe
STALL_S = 3.0


class Scenes:
    """One greenhouse after another until `trusses` have ended (then the daemon homes and idles)."""

    def __init__(self, world: SimWorld, config: Config, trusses: int, ended: Callable[[], int]) -> None:
        self.world = world
        self._config = config
        self._trusses = trusses
        self._ended = ended
        self.seeds = [world.greenhouse.seed]

    def scene(self) -> SimScene:
        return SimScene(self.world.greenhouse.seed, self.world.removed)

    def next_scene(self) -> bool:
        if self._ended() >= self._trusses:
            return False
        seed = self.seeds[-1] + 1
        self.world.replace_greenhouse(generate_greenhouse(seed, self._config.scene.trusses, self._config))
        self.seeds.append(seed)
        return True


@dataclass
class Injected:
    kind: str
    at: float
    detected: float | None = None
    reason: str = ""
    resumed: float | None = None
    survived: bool = False


class Controller:
    """The test bench's own connection to the simulated controller, reopened when a fault closed it."""

    def __init__(self, host: str, port: int) -> None:
        self._client = AuboSyncClient(host, port, timeout=5.0)
        self._client.connect()

    def call(self, method: str, *params: object, quick: bool = False) -> object:
        for attempt in (1, 2):
            try:
                return self._client.call(method, params, timeout=0.5 if quick else None)
            except AuboTimeoutError:
                if quick:
                    return None  # its reply was dropped; the call took effect
                raise
            except AuboConnectionError:
                if attempt == 2:
                    raise
                self._client.close()
                self._client.connect()
        return None

    def close(self) -> None:
        self._client.close()


def rss_mb(pid: int | str = "self") -> float:
    with open(f"/proc/{pid}/status") as status:
        for line in status:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def worker_pid() -> int | None:
    children = Path(f"/proc/{os.getpid()}/task/{os.getpid()}/children").read_text().split()
    for pid in children:
        with open(f"/proc/{pid}/cmdline", "rb") as cmdline:
            if b"spawn_main" in cmdline.read():
                return int(pid)
    return None


class Soak:
    def __init__(
        self, daemon: Daemon, control: Controller, config: Config, rng: random.Random, kinds: tuple[str, ...]
    ) -> None:
        self.daemon = daemon
        self.kinds = kinds
        self.control = control
        self.config = config
        self.rng = rng
        self.faults: list[Injected] = []
        self.spontaneous: list[str] = []  # faults the daemon held that were not injected
        self.memory: list[tuple[int, float, float]] = []  # (trusses ended, this process MB, worker MB)

    @property
    def ended(self) -> int:
        assert self.daemon.cycle is not None
        return len(self.daemon.cycle.book.results)

    async def run(self, trusses: int) -> None:
        daemon = self.daemon
        assert (await daemon.command("start", {})).accepted
        next_fault = self.rng.randint(2, 5)
        while daemon.states.state is not State.IDLE or self.ended < 1:
            if self.ended >= 1 and not self.memory:
                self._sample_memory()
            if self.ended >= next_fault and self.ended < trusses:
                await self._inject(self.rng.choice(self.kinds))
                next_fault = self.ended + self.rng.randint(2, 5)
            elif daemon.states.state is State.FAULT:  # not one injected: resumed all the same, and counted
                self.spontaneous.append(daemon.states.snapshot.fault or "")
                print(f"fault not injected: {self.spontaneous[-1]}; resuming", flush=True)
                await self._resume()
            await asyncio.sleep(0.05)
            if daemon.states.state is State.IDLE and self.ended < trusses:
                break  # the harvest ended early (no scene left): reported as such
        self._sample_memory()

    def _sample_memory(self) -> None:
        pid = worker_pid()
        self.memory.append((self.ended, rss_mb(), rss_mb(pid) if pid else float("nan")))

    async def _inject(self, kind: str) -> None:
        daemon = self.daemon
        await asyncio.sleep(self.rng.uniform(0.0, 4.0))  # somewhere in the next truss's cycle
        if daemon.states.state in (State.IDLE, State.FAULT):
            return
        fault = Injected(kind, time.monotonic())
        self.faults.append(fault)
        self._raise(kind)
        deadline = fault.at + DETECTION_TIMEOUT_S
        while daemon.states.state is not State.FAULT and time.monotonic() < deadline:
            await asyncio.sleep(0.005)
        if daemon.states.state is not State.FAULT:
            self._clear(kind)
            print(f"fault {kind}: NOT DETECTED within {DETECTION_TIMEOUT_S:g} s", flush=True)
            return
        fault.detected = time.monotonic()
        fault.reason = daemon.states.snapshot.fault or ""
        self._clear(kind)
        if kind == "stall":
            await asyncio.sleep(max(0.0, fault.at + STALL_S + 0.2 - time.monotonic()))
        await asyncio.sleep(0.5)  # the operator looks before resuming
        fault.resumed = await self._resume()
        while daemon.states.state in (State.HOMING, State.FAULT) and time.monotonic() < fault.resumed + 60.0:
            if daemon.states.state is State.FAULT and (daemon.states.snapshot.fault or "").startswith("recovery"):
                break
            await asyncio.sleep(0.05)
        fault.survived = daemon.states.state not in (State.FAULT, State.HOMING)
        print(
            f"fault {kind}: held after {fault.detected - fault.at:.2f} s ({fault.reason}); "
            f"{'recovered' if fault.survived else 'NOT recovered'}",
            flush=True,
        )

    async def _resume(self) -> float:
        """`resume` until accepted (refused while the driver reconnects); returns when it was accepted."""
        refusals: set[str] = set()
        while not (reply := await self.daemon.command("resume", {})).accepted:
            if reply.reason not in refusals:
                refusals.add(reply.reason or "")
                print(f"resume refused: {reply.reason}", flush=True)
            await asyncio.sleep(0.2)
        return time.monotonic()

    def _raise(self, kind: str) -> None:
        control, servo = self.control, self.config.servo
        if kind == "connection closed":
            control.call("Sim.closeConnections")
        elif kind == "replies delayed":
            control.call("Sim.setReplyDelay", 4 * servo.reply_timeout_s)
        elif kind == "replies dropped":
            control.call("Sim.setDropFraction", 1.0, self.rng.randrange(1 << 16))
        elif kind == "stall":
            control.call("Sim.stall", STALL_S)
        elif kind == "protective stop":
            control.call("Sim.triggerProtectiveStop")
        else:
            control.call("Sim.triggerEmergencyStop")

    def _clear(self, kind: str) -> None:
        if kind == "replies delayed":
            self.control.call("Sim.setReplyDelay", 0.0)
        elif kind == "replies dropped":
            self.control.call("Sim.setDropFraction", 0.0, 0, quick=True)
        elif kind == "emergency stop":
            self.control.call("Sim.releaseEmergencyStop")


def unsafe_commands(arrivals: np.ndarray, faults: list[Injected], stops: list[float], config: Config) -> list[str]:
    """Every servo target the controller should never have accepted, described."""
    unsafe: list[str] = []
    in_flight = config.servo.max_missed_replies + 1
    for fault in faults:
        if fault.detected is None:
            unsafe.append(f"{fault.kind} at {fault.at:.1f}: never detected")
            continue
        end = fault.resumed if fault.resumed is not None else float("inf")
        held = arrivals[(arrivals[:, 0] > fault.detected) & (arrivals[:, 0] < end), 0]
        if len(held) > in_flight:
            unsafe.append(f"{fault.kind}: {len(held)} targets accepted while the fault was held")
        stop = next((t for t in stops if fault.at < t < end), None)
        if stop is not None and (held > stop).any():
            unsafe.append(f"{fault.kind}: {int((held > stop).sum())} targets accepted after stopJoint")
    period = 1.0 / config.servo.rate_hz
    limit = np.asarray(JointLimits.from_arm_config(config.arm).max_velocity)
    gaps = np.diff(arrivals[:, 0])
    steps = np.abs(np.diff(arrivals[:, 1:], axis=0))
    contiguous = gaps < 2.5 * period  # steps within one stream (not across a restart after a recovery)
    fast = (steps > SPEED_TOLERANCE * limit * period).any(axis=1) & contiguous
    if fast.any():
        unsafe.append(f"{int(fast.sum())} target steps beyond the joint speed limits")
    return unsafe


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trusses", type=int, default=200)
    parser.add_argument("--seed", type=int, default=1, help="the first greenhouse")
    parser.add_argument("--fault-seed", type=int, default=0, help="which faults, when")
    parser.add_argument("--no-record", action="store_true")
    parser.add_argument("--faults", nargs="+", choices=FAULTS, default=FAULTS, help="the kinds to draw from")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        record = "" if args.no_record else str(Path(tmp) / "soak.mcap")
        base = Config().with_sim()
        config = dataclasses.replace(
            base,
            scene=dataclasses.replace(base.scene, seed=args.seed),
            harvest=HarvestConfig(max_retries=base.harvest.max_retries),
            zenoh=ZenohConfig(listen=(f"tcp/127.0.0.1:{free_port()}",)),
            record=dataclasses.replace(RecordConfig(), path=record),
            servo=SOAK_SERVO,
        )
        world = SimWorld.from_seed(args.seed, config)
        sim = SimArcsThread(model=config.arm.model, on_tool_output=world.on_tool_output)
        host, port = start_realtime(sim, SIMULATOR_PRIORITY)
        config = dataclasses.replace(
            config, arm=dataclasses.replace(config.arm, host=host, port=port, reconnect_backoff_max_s=0.5)
        )
        control = Controller(host, port)
        scenes = Scenes(
            world, config, args.trusses, lambda: 0 if daemon.cycle is None else len(daemon.cycle.book.results)
        )
        daemon = Daemon(config, scene_source=scenes, say=lambda line: print(line, flush=True))
        log = ArrivalLog(in_process_log(sim))
        started = time.monotonic()
        soak = Soak(daemon, control, config, random.Random(args.fault_seed), tuple(args.faults))
        try:
            asyncio.run(_run(daemon, soak, log, args.trusses))
            arrivals = log.stop()
            stops = [float(t) for t in control.call("Sim.getState")["stop_joint_times"]]  # type: ignore[index]
        finally:
            control.close()
            sim.stop()
        wall = time.monotonic() - started
        recorded = Path(record).stat().st_size / 1e6 if record else 0.0
    report(daemon, world, scenes, soak, unsafe_commands(arrivals, soak.faults, stops, config), wall, recorded)


async def _run(daemon: Daemon, soak: Soak, log: ArrivalLog, trusses: int) -> None:
    task = asyncio.create_task(daemon.run())
    ready = asyncio.create_task(daemon.wait_started())
    await asyncio.wait({task, ready}, return_when=asyncio.FIRST_COMPLETED)
    if task.done():
        task.result()
        return
    log.start()
    soaking = asyncio.ensure_future(soak.run(trusses))
    try:  # until the soak is done, or the daemon ends (SIGTERM, Ctrl-C)
        await asyncio.wait({task, soaking}, return_when=asyncio.FIRST_COMPLETED)
        if soaking.done():
            soaking.result()
    finally:
        soaking.cancel()
        daemon.request_shutdown()
        await task


def report(
    daemon: Daemon, world: SimWorld, scenes: Scenes, soak: Soak, unsafe: list[str], wall: float, recorded: float
) -> None:
    assert daemon.cycle is not None
    results = daemon.cycle.book.results
    picked = sum(r.ok for r in results)
    cycles = [r.cycle_time_s for r in results if r.ok and r.cycle_time_s is not None]
    kinds = [e.kind for e in world.events()]
    detected = [f for f in soak.faults if f.detected is not None]
    survived = [f for f in soak.faults if f.survived]
    print()
    print(
        f"soak: {len(results)} trusses ended over {len(scenes.seeds)} greenhouses in {wall / 60:.1f} min "
        f"({os.cpu_count()} cores shared)"
    )
    median = f"{statistics.median(cycles):.2f} s" if cycles else "-"
    print(
        f"picks completed: {picked} (the world: {kinds.count(WorldEventKind.HARVESTED)} in the bin, "
        f"{kinds.count(WorldEventKind.DROPPED)} dropped); per-truss cycle time median {median}"
    )
    by_kind = {kind: sum(f.kind == kind for f in soak.faults) for kind in FAULTS}
    print(
        f"faults injected: {len(soak.faults)} ({', '.join(f'{k} {v}' for k, v in by_kind.items())}); "
        f"detected {len(detected)}, survived {len(survived)}; daemon faults {daemon.faults}"
    )
    if detected:
        worst = max(detected, key=lambda f: (f.detected or 0.0) - f.at)
        print(f"longest detection: {(worst.detected or 0.0) - worst.at:.2f} s ({worst.kind})")
    print(f"faults not injected (resumed too): {len(soak.spontaneous)}" + "".join(f"\n  {r}" for r in soak.spontaneous))
    print(f"unsafe commands: {len(unsafe)}" + "".join(f"\n  {u}" for u in unsafe))
    if len(soak.memory) >= 2:
        (n0, own0, worker0), (n1, own1, worker1) = soak.memory[0], soak.memory[-1]
        print(
            f"memory (RSS) after truss {n0} -> after truss {n1}: daemon {own0:.0f} -> {own1:.0f} MB "
            f"({own1 - own0:+.0f}), worker {worker0:.0f} -> {worker1:.0f} MB ({worker1 - worker0:+.0f})"
        )
    if recorded:
        print(f"recording: {recorded:.1f} MB")


if __name__ == "__main__":
    sys.exit(main())
