"""Round-trip time of the arm drivers to the simulated ARCS controller running as a separate process.

Starts `harvestd sim-arm` on a free loopback port, powers the simulated arm up, then times N sequential
calls of getJointPositions and servoJoint through the asyncio client (`AuboRpcClient`) and the blocking
servo-thread client (`AuboSyncClient`), back to back; and the blocking servoJoint once more paced at
125 Hz, as the servo loop sends it. Then a servo tick's calls paced at 125 Hz, time from the send to the
last reply: servoJoint + getJointPositions (+ getSafetyModeType + getRobotModeType on poll ticks), one
call after another as the loop did before, and as one batch (`exchange`) as it does now; the four kinds
of tick take turns tick by tick, so that the machine's load hits them alike. Prints median, p99 and max
in ms, and the client's CPU time per call (per tick for the ticks).

    .venv/bin/python benchmarks/bench_driver_rtt.py [--calls 2000] [--no-paced]

The machine has 2 cores shared with the simulator process (and whatever else runs): figures are noisy.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import os
import socket
import subprocess
import sys
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

from harvestd.benchmarking.machine import CpuWatch
from harvestd.config import Config
from harvestd.drivers.aubo_rpc import AuboRpcClient
from harvestd.drivers.aubo_sync import AuboSyncClient, Request
from harvestd.drivers.aubo_types import ServoMode

HOME = np.radians(Config().arm.home_deg)
SERVO_PERIOD = 0.008


@dataclass(frozen=True)
class Figures:
    label: str
    rtt_ms: np.ndarray
    cpu_us_per_call: float

    def row(self) -> str:
        median, p99 = np.percentile(self.rtt_ms, [50, 99])
        return (
            f"{self.label:<34} {len(self.rtt_ms):>6} {median:>9.3f} {p99:>9.3f} {self.rtt_ms.max():>9.3f}"
            f" {self.cpu_us_per_call:>10.1f}"
        )


def servo_target(i: int) -> list[float]:
    """A slow sine about HOME: every target is a small step from the last (the controller refuses jumps)."""
    return (HOME + 0.05 * math.sin(i * 2 * math.pi / 500)).tolist()


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def start_simulator(port: int) -> subprocess.Popen[str]:
    process = subprocess.Popen(
        [sys.executable, "-m", "harvestd", "sim-arm", "--port", str(port)],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert process.stdout is not None
    line = process.stdout.readline()
    if "listening" not in line:
        process.kill()
        raise SystemExit(f"sim-arm did not start: {line!r}")
    return process


async def time_async(
    client: AuboRpcClient, label: str, calls: int, call: Callable[[int], Awaitable[object]]
) -> Figures:
    rtt = np.empty(calls)
    cpu = time.process_time()
    for i in range(calls):
        start = time.perf_counter()
        await call(i)
        rtt[i] = time.perf_counter() - start
    return Figures(label, rtt * 1e3, (time.process_time() - cpu) / calls * 1e6)


def time_sync(label: str, calls: int, call: Callable[[int], object], period: float | None = None) -> Figures:
    rtt = np.empty(calls)
    cpu = time.process_time()
    begin = time.monotonic()
    for i in range(calls):
        if period is not None:
            time.sleep(max(0.0, begin + i * period - time.monotonic()))
        start = time.perf_counter()
        call(i)
        rtt[i] = time.perf_counter() - start
    return Figures(label, rtt * 1e3, (time.process_time() - cpu) / calls * 1e6)


async def bench_async(port: int, calls: int) -> list[Figures]:
    async with AuboRpcClient("127.0.0.1", port, call_timeout=1.0) as client:
        await client.power_up(timeout=10.0)
        await client.call("Sim.setJointPositions", [HOME.tolist()])
        await client.set_servo_mode(ServoMode.PLANNED)
        figures = [
            await time_async(client, "async getJointPositions", calls, lambda i: client.joint_positions()),
            await time_async(client, "async servoJoint", calls, lambda i: client.servo_joint(servo_target(i))),
        ]
        await client.set_servo_mode(ServoMode.OFF)
        return figures


def serial_tick(client: AuboSyncClient, i: int, polled: bool) -> None:
    client.servo_joint(servo_target(i), t=SERVO_PERIOD)
    client.joint_positions()
    if polled:
        client.safety_mode()
        client.robot_mode()


def batched_tick(client: AuboSyncClient, i: int, polled: bool) -> None:
    requests: list[Request[object]] = [
        client.servo_joint_request(servo_target(i), t=SERVO_PERIOD),
        client.joint_positions_request(),
    ]
    if polled:
        requests += [client.safety_mode_request(), client.robot_mode_request()]
    replies = client.exchange(*requests)
    for request in requests:
        replies[request].result()


TICKS: list[tuple[str, Callable[[AuboSyncClient, int, bool], None], bool]] = [
    ("tick serial, 2 calls", serial_tick, False),
    ("tick batched, 2 calls", batched_tick, False),
    ("tick serial, 4 calls", serial_tick, True),
    ("tick batched, 4 calls", batched_tick, True),
]


def time_ticks(client: AuboSyncClient, ticks: int) -> list[Figures]:
    """Every kind of tick in turn at 125 Hz: send to last reply of each."""
    rtt: list[list[float]] = [[] for _ in TICKS]
    cpu = [0.0] * len(TICKS)
    begin = time.monotonic()
    for i in range(ticks):
        time.sleep(max(0.0, begin + i * SERVO_PERIOD - time.monotonic()))
        kind = i % len(TICKS)
        _, tick, polled = TICKS[kind]
        cpu_start, start = time.process_time(), time.perf_counter()
        tick(client, i, polled)
        rtt[kind].append(time.perf_counter() - start)
        cpu[kind] += time.process_time() - cpu_start
    return [
        Figures(label, np.array(times) * 1e3, spent / len(times) * 1e6)
        for (label, _, _), times, spent in zip(TICKS, rtt, cpu, strict=True)
    ]


def bench_sync(port: int, calls: int, paced: bool) -> list[Figures]:
    with AuboSyncClient("127.0.0.1", port, timeout=1.0) as client:
        client.set_servo_mode(ServoMode.PLANNED)
        figures = [
            time_sync("blocking getJointPositions", calls, lambda i: client.joint_positions()),
            time_sync("blocking servoJoint", calls, lambda i: client.servo_joint(servo_target(i))),
        ]
        if paced:
            label = "blocking servoJoint paced 125 Hz"
            figures.append(time_sync(label, calls, lambda i: client.servo_joint(servo_target(i)), SERVO_PERIOD))
            figures += time_ticks(client, calls)
        client.set_servo_mode(ServoMode.OFF)
        return figures


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=2000)
    parser.add_argument("--no-paced", action="store_true", help="skip the 125 Hz paced runs (2 x calls x 8 ms)")
    args = parser.parse_args()
    port = free_port()
    simulator = start_simulator(port)
    cpu = CpuWatch.started()
    try:
        figures = asyncio.run(bench_async(port, args.calls)) + bench_sync(port, args.calls, not args.no_paced)
    finally:
        simulator.terminate()
        simulator.wait(10)
    steal = cpu.steal()
    print(
        f"round trip to `harvestd sim-arm` (separate process, 127.0.0.1:{port}), {os.cpu_count()} cores shared,"
        f" VM steal {steal:.0%} of the machine's CPU time meanwhile"
    )
    print(f"{'client / call':<34} {'calls':>6} {'median ms':>9} {'p99 ms':>9} {'max ms':>9} {'cpu us/call':>10}")
    for figure in figures:
        print(figure.row())


if __name__ == "__main__":
    main()
