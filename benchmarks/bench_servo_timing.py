"""How punctually servo targets reach the controller: an asyncio task, the servo thread, the servo process.

Starts `harvestd sim-arm` (a separate process) on a free loopback port, powers the simulated arm up,
and streams the same slow in-limit trajectory (through the same `JointLimiter`, one servoJoint and
one getJointPositions per tick, absolute deadlines that skip whole late periods) for `--seconds`:

- `asyncio`: a task on the daemon's asyncio client (`AuboRpcClient`), `asyncio.sleep` to each deadline;
- `thread SCHED_OTHER` / `thread SCHED_FIFO`: `harvestd.servo.loop.ServoLoop` on its own blocking
  connection, at realtime priority 0 and at `servo.realtime_priority`;
- `process`: the same loop in a process of its own (`harvestd.servo.process.ServoProcess`), as the
  daemon runs it;

each idle and with a thread beside it in this process running pure-Python work (as the daemon's
telemetry, recorder and event loop would). The
switch interval is `servo.switch_interval_s` in every run (the daemon sets it process-wide).

Figures come from the controller's servo log (`Sim.getServoLog`: each accepted target with its arrival
time on the shared monotonic clock): lateness of each arrival against the ideal 8 ms grid through the
earliest arrivals (median, p99, max), the spacing of arrivals, and the deadlines missed, i.e. ticks
later than one period (by the loop's design such a tick takes the next slot and its own is skipped).

    .venv/bin/python benchmarks/bench_servo_timing.py [--seconds 20] [--rounds 4]
        [--variants asyncio,other,fifo,process]

The variants take turns in short rounds so that a change in the machine's load hits them alike. The
machine has 2 cores shared with the simulator process and whatever else runs, and a virtual machine's
host may take time away from it (steal, printed beside each run): figures are noisy.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import math
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

from harvestd.benchmarking.machine import CpuWatch
from harvestd.config import Config
from harvestd.control.limiter import JointLimiter, JointLimits
from harvestd.drivers.aubo_rpc import AuboRpcClient
from harvestd.drivers.aubo_sync import AuboSyncClient
from harvestd.drivers.aubo_types import ServoMode
from harvestd.servo.loop import ServoLoop
from harvestd.servo.process import ServoProcess
from harvestd.servo.settings import ServoSettings
from harvestd.servo.trajectory import StreamTrajectory

CONFIG = Config()
SETTINGS = ServoSettings.from_config(CONFIG)
PERIOD = SETTINGS.period_s
LIMITS = JointLimits.from_arm_config(CONFIG.arm)
SIMULATOR_PRIORITY = 70


@dataclass(frozen=True)
class Figures:
    label: str
    targets: int
    lateness_ms: np.ndarray
    spacing_ms: np.ndarray
    missed: int

    def merged(self, other: Figures) -> Figures:
        """Two runs of the same variant pooled (each measured against its own grid)."""
        return Figures(
            self.label,
            self.targets + other.targets,
            np.concatenate([self.lateness_ms, other.lateness_ms]),
            np.concatenate([self.spacing_ms, other.spacing_ms]),
            self.missed + other.missed,
        )

    def row(self) -> str:
        late50, late99 = np.percentile(self.lateness_ms, [50, 99])
        gap50, gap99 = np.percentile(self.spacing_ms, [50, 99])
        return (
            f"{self.label:<40} {self.targets:>6} {late50:>7.2f} {late99:>7.2f} {self.lateness_ms.max():>7.2f}"
            f" {gap50:>7.2f} {gap99:>7.2f} {self.spacing_ms.max():>7.2f} {self.missed:>7}"
        )


def grid_figures(label: str, arrivals: np.ndarray, period: float) -> Figures:
    """Lateness against the grid whose phase is that of the earliest arrivals (the end of the widest gap
    between arrival phases modulo the period), and the slots of that grid no target arrived in."""
    t = arrivals - arrivals[0]
    phases = np.sort(np.mod(t, period))
    gaps = np.diff(np.append(phases, phases[0] + period))
    phase = phases[(int(np.argmax(gaps)) + 1) % len(phases)]
    shifted = t - phase
    slot = np.floor(shifted / period)
    lateness = shifted - slot * period
    missed = int(slot[-1] - slot[0] + 1 - len(np.unique(slot)))
    return Figures(label, len(arrivals), lateness * 1e3, np.diff(arrivals) * 1e3, missed)


def sine_stream(q0: np.ndarray, seconds: float) -> StreamTrajectory:
    """A slow swing of every joint about `q0`, at rest at both ends (whole periods of a raised cosine)."""
    swing = 4.0
    n = round(math.ceil(seconds / swing) * swing / PERIOD) + 1
    t = np.arange(n)[:, None] * PERIOD
    q = q0 + 0.2 * (1.0 - np.cos(2.0 * math.pi * t / swing)) / 2.0
    return StreamTrajectory.from_samples(q, ["bench"] * n, PERIOD)


def python_load(stop: threading.Event) -> None:
    """Pure-Python work holding the GIL as much as the interpreter lets it."""
    x = 0
    while not stop.is_set():
        for i in range(10_000):
            x += i * i


def with_load(loaded: bool, run: Callable[[], None]) -> None:
    stop = threading.Event()
    worker = threading.Thread(target=python_load, args=(stop,), daemon=True)
    if loaded:
        worker.start()
    try:
        run()
    finally:
        stop.set()
        if loaded:
            worker.join()


# --- the two ways of streaming -------------------------------------------------------------------------------


async def stream_asyncio(port: int, trajectory: StreamTrajectory) -> None:
    async with AuboRpcClient("127.0.0.1", port, call_timeout=1.0) as client:
        q0 = await client.joint_positions()
        limiter = JointLimiter(LIMITS, PERIOD, q0)
        await client.set_servo_mode(ServoMode.PLANNED)
        origin, k = time.monotonic(), 0
        for i in range(len(trajectory)):
            k += 1
            deadline = origin + k * PERIOD
            await asyncio.sleep(max(0.0, deadline - time.monotonic()))
            k += max(0, int((time.monotonic() - deadline) // PERIOD))
            q = limiter.step_track(trajectory.q[i], trajectory.qd[i], trajectory.qdd[i])
            await client.servo_joint(q, t=PERIOD, lookahead_time=SETTINGS.lookahead_s, gain=SETTINGS.gain)
            await client.joint_positions()
        await client.set_servo_mode(ServoMode.OFF)


def stream_thread(port: int, trajectory: StreamTrajectory, priority: int, own_process: bool = False) -> str:
    """Stream through `ServoLoop` (in this process, or in its own as `ServoProcess`); returns its scheduling and
    its own view (wake lateness, reply times)."""
    settings = dataclasses.replace(SETTINGS, realtime_priority=priority)
    loop: ServoLoop | ServoProcess
    if own_process:
        loop = ServoProcess(dataclasses.replace(CONFIG.arm, host="127.0.0.1", port=port), LIMITS, settings)
    else:
        loop = ServoLoop(AuboSyncClient("127.0.0.1", port), LIMITS, settings)
    status = loop.start()
    wake_max = reply_max = 0.0
    try:
        loop.arm().result(5.0)
        motion = loop.execute(trajectory)
        while not motion.done():
            time.sleep(0.5)  # the loop's statistics cover the last second
            stats = loop.statistics()
            wake_max, reply_max = max(wake_max, stats.lateness_max_ms), max(reply_max, stats.reply_max_ms)
        motion.result()
        loop.disarm().result(5.0)
        stats = loop.statistics()
    finally:
        loop.stop()
    own = f"wake late max {wake_max:.2f} ms, reply max {reply_max:.2f} ms, deadlines missed {stats.missed}"
    return f"{status.describe()}|{own}"


# --- the controller ------------------------------------------------------------------------------------------


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def start_simulator(port: int) -> tuple[subprocess.Popen[str], str]:
    """`harvestd sim-arm`, at SCHED_FIFO below the servo thread when permitted: a real controller is a
    real-time system, and the figures should time the sender, not the simulator's own scheduling."""
    command = [sys.executable, "-m", "harvestd", "sim-arm", "--port", str(port)]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, text=True)
    assert process.stdout is not None
    line = process.stdout.readline()
    if "listening" not in line:
        process.kill()
        raise SystemExit(f"sim-arm did not start: {line!r}")
    try:
        os.sched_setscheduler(process.pid, os.SCHED_FIFO, os.sched_param(SIMULATOR_PRIORITY))
    except OSError as exc:
        return process, f"SCHED_OTHER ({exc.strerror})"
    return process, f"SCHED_FIFO {SIMULATOR_PRIORITY}"


def servo_log(control: AuboSyncClient, start: int) -> np.ndarray:
    """Every target accepted since log index `start`: rows [t_arrival, q1..q6]."""
    rows, index = [], start
    while True:
        page = control.call("Sim.getServoLog", [index])
        rows.extend(page["entries"])
        if page["next"] == index or not page["entries"]:
            return np.array(rows)
        index = page["next"]


def power_up(control: AuboSyncClient) -> None:
    for method, mode in (("poweron", "Idle"), ("startup", "Running")):
        control.call(f"rob1.RobotManage.{method}")
        deadline = time.monotonic() + 10.0
        while control.call("rob1.RobotState.getRobotModeType") != mode:
            if time.monotonic() > deadline:
                raise SystemExit(f"the simulated arm did not reach {mode}")
            time.sleep(0.02)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0, help="streaming time of each variant, in all")
    parser.add_argument("--rounds", type=int, default=4, help="interleave the variants in this many rounds")
    parser.add_argument(
        "--variants", default="asyncio,other,fifo,process", help="comma-separated: asyncio, other, fifo, process"
    )
    args = parser.parse_args()
    sys.setswitchinterval(SETTINGS.switch_interval_s)
    port = free_port()
    simulator, simulator_scheduling = start_simulator(port)
    figures: dict[str, Figures] = {}
    steal: dict[str, list[float]] = {}
    try:
        with AuboSyncClient("127.0.0.1", port, timeout=2.0) as control:
            power_up(control)
            q0 = np.asarray(control.joint_positions())
            trajectory = sine_stream(q0, args.seconds / args.rounds)
            runs: dict[str, Callable[[], str]] = {
                "asyncio": lambda: (asyncio.run(stream_asyncio(port, trajectory)), "asyncio task|")[1],
                "other": lambda: "thread SCHED_OTHER|" + stream_thread(port, trajectory, 0).split("|")[1],
                "fifo": lambda: "thread " + stream_thread(port, trajectory, SETTINGS.realtime_priority),
                "process": lambda: (
                    "own process, thread "
                    + stream_thread(port, trajectory, SETTINGS.realtime_priority, own_process=True)
                ),
            }
            for round_ in range(args.rounds):
                for variant in args.variants.split(","):
                    for loaded in (False, True):
                        start = control.call("Sim.getState")["servo_log_next"]
                        labels: list[str] = []
                        cpu = CpuWatch.started()
                        with_load(loaded, lambda: labels.append(runs[variant]()))  # noqa: B023 - called at once
                        name, own = labels[0].split("|")
                        label = f"{name}, {'python load' if loaded else 'idle'}"
                        steal.setdefault(label, []).append(cpu.steal())
                        run = grid_figures(label, servo_log(control, start)[:, 0], PERIOD)
                        figures[label] = figures[label].merged(run) if label in figures else run
                        notes = [f"round {round_ + 1}", f"VM steal {steal[label][-1]:.0%}"] + ([own] if own else [])
                        print(run.row(), f"  [{'; '.join(notes)}]", flush=True)
    finally:
        simulator.terminate()
        simulator.wait(10)
    print()
    print(
        f"servo targets at `harvestd sim-arm` (separate process, {simulator_scheduling}), {args.seconds:g} s a "
        f"variant in {args.rounds} interleaved rounds at {1 / PERIOD:g} Hz, switch interval "
        f"{SETTINGS.switch_interval_s * 1e3:g} ms, {os.cpu_count()} cores shared"
    )
    print(
        f"{'variant':<40} {'ticks':>6} {'late50':>7} {'late99':>7} {'lateMax':>7} {'gap50':>7} {'gap99':>7}"
        f" {'gapMax':>7} {'>period':>7}   (ms)  VM steal"
    )
    for label, figure in figures.items():
        print(figure.row(), f"   {np.mean(steal[label]):.0%}")


if __name__ == "__main__":
    main()
