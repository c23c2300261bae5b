"""Servo timing of the whole daemon at work: perception, planning, telemetry and recording running beside it.

Runs `harvestd.daemon.Daemon` for `--minutes` on the simulated drivers as `harvestd run --sim` does: the
servo loop in a process of its own, the simulated controller `harvestd sim-arm --world` in another at
SCHED_FIFO below it with the world on its tool outputs, the simulated D415 in the daemon's worker
process, zenoh on loopback, and an MCAP recording unless `--no-record`; harvesting one greenhouse after
another (seed, seed + 1, ...: a new scene when one is exhausted). Then it reports, from the simulated
controller's arrival log of servo targets (the ground truth of `Sim.getServoLog`, paged out every few
seconds so the ring never wraps):

- lateness of each arrival against the ideal 8 ms grid (phase of the earliest on-time arrivals): median,
  p99, max. A tick later than one period takes the next slot (the loop never carries lateness into
  the next tick), so its own slot stays empty: the empty slots are the ticks later than 8 ms, counted
  here, and the gaps of two periods or more between arrivals are listed (the VM host stalls now and
  then for 10-18 ms: those ticks are counted, not hidden);
- the time the VM's host took from this machine's cores over the run (steal, from /proc/stat);
- the per-truss cycle time (perceiving to release) median, and what the world says was harvested.

A fault (the controller refusing a target, say) is answered as an operator would: `resume`, so the run
goes on; faults are counted in the report.

    .venv/bin/python benchmarks/bench_daemon_timing.py [--minutes 10] [--seed 1] [--no-record] [--arrivals FILE]
        [--servo process|thread] [--worker process|thread] [--simulator subprocess|fifo|other]

`--servo thread`, `--worker thread` and the in-process simulators are there to measure what each
process buys. Goals: lateness p99 <= 1 ms, no tick later than 8 ms. The machine has 2 cores shared with
whatever else runs; say so when quoting the figures. To tell the daemon's lateness from the machine's,
a bare SCHED_FIFO thread is timed for 10 s before and after the run, and in a process of its own for the
whole run one such thread pinned to each core (the machine baseline: when one is late by more than a servo
tick's work, its core was taken from every thread on it); each gap in the servo stream is said to
overlap such a stall of a core or not.
"""

from __future__ import annotations

import argparse
import asyncio
import concurrent.futures
import contextlib
import dataclasses
import multiprocessing
import os
import socket
import statistics
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

from harvestd.benchmarking.machine import CpuWatch
from harvestd.commands.run import SIMULATOR_PRIORITY, simulator_process, start_realtime
from harvestd.config import Config, HarvestConfig, RecordConfig, ZenohConfig
from harvestd.daemon import Daemon
from harvestd.drivers.aubo_sync import AuboSyncClient
from harvestd.outcomes import Outcome
from harvestd.servo.realtime import make_current_thread_realtime
from harvestd.servo.statistics import LoopStats
from harvestd.states import State
from harvestd.worker import SimScene
from sim_drivers.arcs import SimArcsThread
from sim_drivers.greenhouse import generate_greenhouse
from sim_drivers.world import SimWorld, WorldEvent, WorldEventKind
from sim_drivers.world_rpc import WorldState, read_world

LOG_READ_INTERVAL_S = 1.0  # small pages: encoding one holds the simulator's loop up
BASELINE_S = 10.0
STALL_MS = 8.0


class LocalWorld:
    """The world in this process, on the in-process simulator's tool outputs."""

    def __init__(self, world: SimWorld, config: Config) -> None:
        self._world = world
        self._config = config

    def scene(self) -> SimScene:
        return SimScene(self._world.greenhouse.seed, self._world.removed)

    def replace(self, seed: int) -> None:
        self._world.replace_greenhouse(generate_greenhouse(seed, self._config.scene.trusses, self._config))

    def events(self) -> list[WorldEvent]:
        return self._world.events()


class RemoteWorld:
    """The world beside `harvestd sim-arm --world` in its own process (`Sim.getWorld`, `Sim.setWorld`)."""

    def __init__(self, control: AuboSyncClient) -> None:
        self._control = control
        self._lock = threading.Lock()  # the daemon's loop asks for scenes, the report for events

    def scene(self) -> SimScene:
        world = self._read()
        return SimScene(world.seed, world.removed)

    def replace(self, seed: int) -> None:
        with self._lock:
            self._control.call("Sim.setWorld", [seed])
        deadline = time.monotonic() + 30.0
        while self._read().seed != seed:
            if time.monotonic() > deadline:
                raise RuntimeError(f"the simulator did not build greenhouse {seed} within 30 s")
            time.sleep(0.05)

    def events(self) -> list[WorldEvent]:
        return list(self._read().events)

    def _read(self) -> WorldState:
        with self._lock:
            return read_world(self._control.call)


class RotatingScene:
    """One greenhouse after another until the time is up (then the daemon homes and idles)."""

    def __init__(self, world: LocalWorld | RemoteWorld, seed: int) -> None:
        self.world = world
        self._deadline = float("inf")
        self.seeds = [seed]

    def until(self, deadline: float) -> None:
        """No new greenhouse within 30 s of `deadline` (monotonic)."""
        self._deadline = deadline

    def scene(self) -> SimScene:
        return self.world.scene()

    def next_scene(self) -> bool:
        if time.monotonic() > self._deadline - 30.0:
            return False
        seed = self.seeds[-1] + 1
        self.world.replace(seed)
        self.seeds.append(seed)
        return True


ServoLogReader = Callable[[int], tuple[int, np.ndarray]]


def in_process_log(sim: SimArcsThread) -> ServoLogReader:
    return sim.servo_log


def remote_log(control: AuboSyncClient) -> ServoLogReader:
    """`Sim.getServoLog` over the wire, page after page."""

    def read(start: int) -> tuple[int, np.ndarray]:
        rows, index = [], start
        while True:
            page = control.call("Sim.getServoLog", [index])
            rows.extend(page["entries"])
            if page["next"] == index or not page["entries"]:
                return index, np.array(rows).reshape(-1, 7)
            index = page["next"]

    return read


class ArrivalLog:
    """Pages the simulator's servo log out as it grows (its ring holds ~13 minutes at 125 Hz)."""

    def __init__(self, read: ServoLogReader) -> None:
        self._read = read
        self._next = 0
        self._rows: list[np.ndarray] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="arrival-log", daemon=True)

    def start(self) -> None:
        self._next, _ = self._read(0)  # from now on: the daemon's start-up homing is no servo stream
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(LOG_READ_INTERVAL_S):
            self.read()

    def read(self) -> None:
        self._next, rows = self._read(self._next)
        if len(rows):
            self._rows.append(rows)

    def stop(self) -> np.ndarray:
        self._stop.set()
        self._thread.join()
        self.read()
        return np.concatenate(self._rows) if self._rows else np.zeros((0, 7))


PHASE_BIN_S = 50e-6  # arrival phases are binned this finely to find the main cluster
EARLY_WINDOW_S = 0.002  # arrivals up to this far before the cluster's peak are its early tail, later ones are late
EARLY_TOLERANCE_S = 0.0005  # an arrival this much before its slot's phase is an early one of that slot


def lateness_against_grid(arrivals: np.ndarray, period: float) -> tuple[np.ndarray, int]:
    """Each arrival's lateness (s) against the grid `phase + k * period`, and the grid slots nothing arrived in.

    The phase is that of the earliest on-time arrivals: the 1st percentile of the arrival phases around the
    densest phase bin (from `EARLY_WINDOW_S` before it to the rest of the period after it). Over minutes
    late ticks put arrivals at every phase, so "just after the widest gap between phases" (the rule used
    before) could land anywhere in the period and shift every figure by milliseconds. The few arrivals
    up to `EARLY_TOLERANCE_S` before the phase have a small negative lateness.
    """
    t = arrivals - arrivals[0]
    phases = np.mod(t, period)
    counts, edges = np.histogram(phases, bins=max(1, round(period / PHASE_BIN_S)), range=(0.0, period))
    peak = edges[int(np.argmax(counts))] + 0.5 * (edges[1] - edges[0])
    offsets = np.mod(phases - peak + EARLY_WINDOW_S, period) - EARLY_WINDOW_S  # [-early window, period - it)
    phase = peak + float(np.percentile(offsets, 1.0))
    slots = np.floor((t - phase + EARLY_TOLERANCE_S) / period)
    lateness = (t - phase) - slots * period
    skipped = int(slots[-1] - slots[0] + 1 - len(np.unique(slots)))
    return lateness, skipped


SIMULATORS = {
    "fifo": "a thread of the daemon's process at SCHED_FIFO",
    "other": "a thread of the daemon's process at SCHED_OTHER",
    "subprocess": "`harvestd sim-arm --world`, a process of its own at SCHED_FIFO",
}


def machine_baseline(seconds: float, period: float, priority: int) -> str:
    """A bare SCHED_FIFO thread waking every period in an otherwise idle process: what the machine allows now.
    When this thread is late, no servo loop can be on time (the VM host stalls its cores)."""
    lateness: list[float] = []

    def tick() -> None:
        make_current_thread_realtime(priority)
        origin = time.monotonic()
        for k in range(1, round(seconds / period)):
            deadline = origin + k * period
            remaining = deadline - time.monotonic() - 2e-4
            if remaining > 0:
                time.sleep(remaining)
            while time.monotonic() < deadline:
                pass
            lateness.append(time.monotonic() - deadline)

    thread = threading.Thread(target=tick, name="baseline")
    thread.start()
    thread.join()
    late = np.array(lateness) * 1e3
    p50, p99 = np.percentile(late, [50, 99])
    return (
        f"machine baseline (a bare SCHED_FIFO thread, {seconds:g} s): lateness median {p50:.2f} ms, p99 {p99:.2f} ms, "
        f"max {late.max():.2f} ms, {int((late > period * 1e3).sum())} of {len(late)} later than one period"
    )


CORE_STALL_S = 0.003  # a bare thread this late had its core taken (the servo tick itself runs ~1 ms at most)


@dataclasses.dataclass(frozen=True)
class CoreWatch:
    """Bare SCHED_FIFO threads, one pinned to each core, over the run: when either is late, that core was
    taken from every thread on it (the VM host, the kernel): no servo loop on it could have been on time."""

    summaries: tuple[str, ...]  # one per core
    stalls: np.ndarray  # rows (from, to), monotonic s: a core's bare thread was later than CORE_STALL_S

    def overlapping(self, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
        """For each interval [start, end], whether a core's stall overlaps it."""
        if not len(self.stalls):
            return np.zeros(len(starts), dtype=bool)
        order = np.argsort(self.stalls[:, 0])
        stall_from, stall_to = self.stalls[order, 0], np.maximum.accumulate(self.stalls[order, 1])
        before = np.searchsorted(stall_from, ends, side="right") - 1  # the last stall that began by `end`
        return (before >= 0) & (stall_to[np.maximum(before, 0)] >= starts)


def watch_cores(seconds: float, period: float, priority: int) -> CoreWatch:
    """`machine_baseline` on every core at once, each thread pinned, with the times of its late wake-ups."""
    cores = sorted(os.sched_getaffinity(0))
    results: dict[int, tuple[list[float], list[float]]] = {core: ([], []) for core in cores}

    def tick(core: int) -> None:
        os.sched_setaffinity(0, {core})  # the calling thread only
        make_current_thread_realtime(priority)
        deadlines, lateness = results[core]
        origin = time.monotonic()
        for k in range(1, round(seconds / period)):
            deadline = origin + k * period
            remaining = deadline - time.monotonic() - 2e-4
            if remaining > 0:
                time.sleep(remaining)
            while time.monotonic() < deadline:
                pass
            deadlines.append(deadline)
            lateness.append(time.monotonic() - deadline)

    threads = [threading.Thread(target=tick, args=(core,), name=f"core-{core}") for core in cores]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    summaries, stalls = [], []
    for core, (deadlines, lateness) in results.items():
        late = np.array(lateness)
        late_ms = late * 1e3
        p99 = np.percentile(late_ms, 99)
        summaries.append(
            f"core {core}: p99 {p99:.2f} ms, max {late_ms.max():.2f} ms, "
            f"{int((late > period).sum())} of {len(late)} later than one period"
        )
        taken = late > CORE_STALL_S
        start = np.array(deadlines)[taken]
        stalls.append(np.column_stack([start, start + late[taken]]))
    return CoreWatch(tuple(summaries), np.concatenate(stalls) if stalls else np.zeros((0, 2)))


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--seed", type=int, default=1, help="the first greenhouse")
    parser.add_argument("--no-record", action="store_true", help="run without the MCAP recording")
    parser.add_argument("--arrivals", metavar="FILE", help="save the arrival log (rows t, q1..q6) as .npy")
    parser.add_argument(
        "--worker",
        choices=("process", "thread"),
        default="process",
        help="where perception and planning run (thread: in the daemon's process, to measure what the process buys)",
    )
    parser.add_argument(
        "--servo",
        choices=("process", "thread"),
        default="process",
        help="where the servo loop runs (thread: in the daemon's process, to measure what its own process buys)",
    )
    parser.add_argument(
        "--simulator",
        choices=("subprocess", "fifo", "other"),
        default="subprocess",
        help="`harvestd sim-arm --world` in a process of its own at SCHED_FIFO (as `harvestd run --sim` runs it), "
        "or the simulator in this process at SCHED_FIFO below the servo loop or at SCHED_OTHER",
    )
    args = parser.parse_args()
    run_seconds = args.minutes * 60.0
    period = 1.0 / Config().servo.rate_hz
    before = machine_baseline(BASELINE_S, period, Config().servo.realtime_priority)
    cpu = CpuWatch.started()
    beside = concurrent.futures.ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"))
    during = beside.submit(watch_cores, run_seconds + 30.0, period, Config().servo.realtime_priority)

    with tempfile.TemporaryDirectory() as tmp:
        record = "" if args.no_record else str(Path(tmp) / "bench.mcap")
        base = Config().with_sim()
        config = dataclasses.replace(
            base,
            scene=dataclasses.replace(base.scene, seed=args.seed),
            harvest=HarvestConfig(autostart=True, max_retries=base.harvest.max_retries),
            zenoh=ZenohConfig(listen=(f"tcp/127.0.0.1:{free_port()}",)),
            record=dataclasses.replace(RecordConfig(), path=record),
        )
        with contextlib.ExitStack() as stack:
            world: LocalWorld | RemoteWorld
            if args.simulator == "subprocess":
                host, port = stack.enter_context(simulator_process(config, None))
                control = stack.enter_context(AuboSyncClient(host, port, timeout=5.0))
                world = RemoteWorld(stack.enter_context(AuboSyncClient(host, port, timeout=5.0)))
                read = remote_log(control)
            else:
                local = SimWorld.from_seed(args.seed, config)
                sim = SimArcsThread(model=config.arm.model, on_tool_output=local.on_tool_output)
                host, port = start_realtime(sim, SIMULATOR_PRIORITY) if args.simulator == "fifo" else sim.start()
                stack.callback(sim.stop)
                world = LocalWorld(local, config)
                read = in_process_log(sim)
            config = dataclasses.replace(config, arm=dataclasses.replace(config.arm, host=host, port=port))
            started = time.monotonic()
            scenes = RotatingScene(world, args.seed)
            daemon = Daemon(
                config, scene_source=scenes, say=_print, worker_placement=args.worker, servo_placement=args.servo
            )
            log = ArrivalLog(read)
            asyncio.run(_run(daemon, log, scenes, run_seconds))
            arrivals = log.stop()
            wall = time.monotonic() - started
            world_events = world.events()
        recorded = Path(record).stat().st_size if record else 0

    steal = cpu.steal()
    cores = during.result()
    beside.shutdown()
    after = machine_baseline(BASELINE_S, period, config.servo.realtime_priority)
    print(f"\nservo loop in a {args.servo}, worker in a {args.worker}, simulator: {SIMULATORS[args.simulator]}")
    print(f"before the run, {before}")
    print(f"after the run, {after}")
    print(
        "during the run, in a process of its own beside the daemon, a bare SCHED_FIFO thread pinned to each core: "
        + "; ".join(cores.summaries)
        + f"; {len(cores.stalls)} wake-ups later than {CORE_STALL_S * 1e3:g} ms"
    )
    print(f"VM steal over the run: {100 * steal:.1f} % of the cores' time")
    if args.arrivals:
        np.save(args.arrivals, arrivals)
    report(daemon, world_events, scenes, arrivals, cores, period, wall, recorded)


def _print(line: str) -> None:
    print(line, flush=True)


async def _run(daemon: Daemon, log: ArrivalLog, scenes: RotatingScene, seconds: float) -> None:
    task = asyncio.create_task(daemon.run())
    started = asyncio.create_task(daemon.wait_started())
    await asyncio.wait({task, started}, return_when=asyncio.FIRST_COMPLETED)
    if task.done():
        task.result()  # start-up failed: its error
        return
    log.start()
    scenes.until(time.monotonic() + seconds)
    asyncio.get_running_loop().call_later(seconds, daemon.request_shutdown)
    operator = asyncio.create_task(_resume_after_faults(daemon))
    sampler = asyncio.create_task(_sample_loop_statistics(daemon))
    try:
        await task
    finally:
        operator.cancel()
        sampler.cancel()


LOOP_SECONDS: list[LoopStats] = []


async def _sample_loop_statistics(daemon: Daemon) -> None:
    """The servo loop's own view, one window a second: how late it woke, how long the controller took."""
    while True:
        await asyncio.sleep(1.0)
        stats = daemon.servo_statistics()
        if stats is not None:
            LOOP_SECONDS.append(stats)


async def _resume_after_faults(daemon: Daemon) -> None:
    """What an operator would do: after a fault, `resume` (once the controller is back), so the run goes on."""
    while True:
        await asyncio.sleep(0.5)
        if daemon.states.state is State.FAULT:
            print(f"fault: {daemon.states.snapshot.fault}; resuming", flush=True)
            while not (await daemon.command("resume", {})).accepted:
                await asyncio.sleep(0.5)


def report(
    daemon: Daemon,
    world_events: list[WorldEvent],
    scenes: RotatingScene,
    arrivals: np.ndarray,
    cores: CoreWatch,
    period: float,
    wall: float,
    recorded_bytes: int,
) -> None:
    print()
    print(f"harvestd daemon on the simulated drivers, {wall / 60:.1f} min, {os.cpu_count()} cores shared")
    if len(arrivals) < 2:
        print("no servo targets arrived")
        return
    lateness, skipped = lateness_against_grid(arrivals[:, 0], period)
    late_ms = lateness * 1e3
    p50, p99 = np.percentile(late_ms, [50, 99])
    gaps_ms = np.diff(arrivals[:, 0]) * 1e3
    long_gap = gaps_ms > 2 * STALL_MS - 0.5
    stalls = np.sort(gaps_ms[long_gap])[::-1]
    machine = cores.overlapping(arrivals[:-1, 0][long_gap], arrivals[1:, 0][long_gap])
    print(
        f"servo targets at the controller: {len(arrivals)} over {arrivals[-1, 0] - arrivals[0, 0]:.0f} s; lateness "
        f"against the {period * 1e3:g} ms grid: median {p50:.2f} ms, p99 {p99:.2f} ms, max {late_ms.max():.2f} ms"
    )
    slots = len(arrivals) + skipped
    print(
        f"ticks later than one period (their slot stays empty, the tick takes the next): {skipped} of {slots} "
        f"({100 * skipped / slots:.2f} %)"
    )
    listed = f" (longest: {', '.join(f'{v:.1f}' for v in stalls[:10])} ms)" if len(stalls) else ""
    print(f"gaps between arrivals of two periods or more: {len(stalls)}{listed}")
    if len(stalls):
        own = np.sort(gaps_ms[long_gap][~machine])[::-1]
        listed = f" (longest: {', '.join(f'{v:.1f}' for v in own[:10])} ms)" if len(own) else ""
        print(
            f"  of which {int(machine.sum())} overlap a stall of a core (its bare thread woke more than "
            f"{CORE_STALL_S * 1e3:g} ms late), {len(own)} do not{listed}"
        )
    # Arrivals whose way from their slot's start to the controller no core stall overlapped: the stack's own.
    clear = ~cores.overlapping(arrivals[:, 0] - lateness - EARLY_TOLERANCE_S, arrivals[:, 0])
    own_skipped = int(np.sum(np.maximum(np.round(gaps_ms[long_gap][~machine] / (period * 1e3)) - 1, 0)))
    if clear.any():
        c50, c99 = np.percentile(late_ms[clear], [50, 99])
        print(
            f"outside the cores' stalls ({int(clear.sum())} arrivals): lateness median {c50:.2f} ms, p99 {c99:.2f} ms, "
            f"max {late_ms[clear].max():.2f} ms; ticks later than one period {own_skipped}"
        )
    if LOOP_SECONDS:
        wake = np.array([s.lateness_p99_ms for s in LOOP_SECONDS])
        reply = np.array([s.reply_p99_ms for s in LOOP_SECONDS])
        print(
            f"the servo loop's own view, per second: wake-up lateness p99 median {np.median(wake):.2f} ms "
            f"(worst second {wake.max():.2f}), reply time p99 median {np.median(reply):.2f} ms "
            f"(worst {reply.max():.2f}); deadlines it missed {LOOP_SECONDS[-1].missed}, "
            f"late replies {LOOP_SECONDS[-1].late_replies}"
        )
    assert daemon.cycle is not None
    results = daemon.cycle.book.results
    cycles = [r.cycle_time_s for r in results if r.ok and r.cycle_time_s is not None]
    outcomes: dict[Outcome, int] = {}
    for r in results:
        outcomes[r.outcome] = outcomes.get(r.outcome, 0) + 1
    median = f"{statistics.median(cycles):.2f} s" if cycles else "-"
    print(f"trusses: {len(results)} over {len(scenes.seeds)} greenhouses, per-truss cycle time median {median}")
    steps: dict[str, list[float]] = {}
    for r in results:
        for step, seconds in r.phases if r.ok else ():
            steps.setdefault(step, []).append(seconds)
    if steps:
        medians = ", ".join(f"{step} {statistics.median(values):.2f}" for step, values in steps.items())
        ahead = sum(r.planned_ahead for r in results if r.ok)
        print(f"per-step medians of the picked trusses (s): {medians}; planned ahead {ahead} of {len(cycles)}")
    print("outcomes: " + ", ".join(f"{k} {v}" for k, v in sorted(outcomes.items())) + f"; faults {daemon.faults}")
    kinds = [e.kind for e in world_events]
    print(
        f"the world's ground truth: {kinds.count(WorldEventKind.HARVESTED)} trusses in the bin, "
        f"{kinds.count(WorldEventKind.DROPPED)} dropped, {kinds.count(WorldEventKind.MISSED)} cuts that missed"
    )
    if recorded_bytes:
        print(f"recording: {recorded_bytes / 1e6:.1f} MB")


if __name__ == "__main__":
    sys.exit(main())
