"""`harvestd monitor [--robot ID] [--count N]`: a robot's live telemetry as readable lines.

It connects (as a peer that listens nowhere) to where the daemon on this machine listens, as the same
configuration file says, or to `zenoh.connect` (a router), and prints the robot's coming and going,
every state message, the 1 Hz loop statistics, each pick, and the joints at most once a second, until
interrupted or until N state lines have been printed.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import queue
import time
from collections.abc import Callable
from typing import Any

import zenoh

from harvestd.config import Config
from harvestd.telemetry import keys, monitor_endpoints, open_session

JOINTS_EVERY_S = 1.0


def main(args: argparse.Namespace, config: Config) -> int:
    robot = args.robot or config.robot_id
    endpoints = monitor_endpoints(config.zenoh)
    settings = dataclasses.replace(config.zenoh, connect=tuple(endpoints))
    lines: queue.SimpleQueue[tuple[str, str]] = queue.SimpleQueue()
    session = open_session(settings, listen=())
    try:
        _subscribe(session, keys(robot), robot, lines.put)
        print(f"watching harvestd/{robot} via {', '.join(endpoints)} (Ctrl-C to stop)", flush=True)
        state_lines = 0
        while not args.count or state_lines < args.count:
            try:
                kind, text = lines.get(timeout=0.25)
            except queue.Empty:
                continue
            print(f"{time.strftime('%H:%M:%S')} {text}", flush=True)
            state_lines += kind == "state"
    except KeyboardInterrupt:
        pass
    finally:
        session.close()
    return 0


def _subscribe(
    session: zenoh.Session, key: dict[str, str], robot: str, emit: Callable[[tuple[str, str]], None]
) -> None:
    """Callback subscribers, which stay declared until the session closes."""
    last_joints = [0.0]

    def on(kind: str, format_message: Callable[[dict[str, Any]], str]) -> Callable[[zenoh.Sample], None]:
        def callback(sample: zenoh.Sample) -> None:
            emit((kind, describe(kind, sample.payload.to_bytes(), format_message)))

        return callback

    def on_joints(sample: zenoh.Sample) -> None:
        now = time.monotonic()
        if now - last_joints[0] >= JOINTS_EVERY_S:
            last_joints[0] = now
            emit(("joints", describe("joints", sample.payload.to_bytes(), format_joints)))

    def on_alive(sample: zenoh.Sample) -> None:
        up = sample.kind == zenoh.SampleKind.PUT
        emit(("alive", f"{'alive':7} {robot} is {'up' if up else 'gone'}"))

    session.declare_subscriber(key["state"], on("state", format_state))
    session.declare_subscriber(key["loop"], on("loop", format_loop))
    session.declare_subscriber(key["pick"], on("pick", format_pick))
    session.declare_subscriber(key["joint_state"], on_joints)
    session.liveliness().declare_subscriber(key["alive"], on_alive, history=True)


def describe(kind: str, payload: bytes, format_message: Callable[[dict[str, Any]], str]) -> str:
    """One line for one message; a malformed payload is shown, never fatal."""
    try:
        message = json.loads(payload)
        return f"{kind:7} {format_message(message)}"
    except (ValueError, TypeError, KeyError, AttributeError) as exc:
        return f"{kind:7} malformed payload ({type(exc).__name__}): {payload[:80]!r}"


def format_state(message: dict[str, Any]) -> str:
    fault = message["fault"]
    held = " held=truss" if message.get("held") else ""  # a daemon before `held` sends none
    return f"mode={message['mode']} phase={message['phase'] or '-'} fault={fault or '-'}{held}"


def format_loop(message: dict[str, Any]) -> str:
    return (
        f"{message['rate_hz']:.1f} Hz  period p50 {message['period_p50_ms']:.2f} ms  "
        f"p99 {message['period_p99_ms']:.2f} ms  max {message['period_max_ms']:.2f} ms  missed {message['missed']}"
    )


def format_pick(message: dict[str, Any]) -> str:
    plan = _seconds(message["plan_time_s"])
    if message["ok"]:
        return f"ok      cycle {_seconds(message['cycle_time_s'])}  plan {plan}"
    return f"failed  ({message['reason'] or 'no reason given'})  plan {plan}"


def format_joints(message: dict[str, Any]) -> str:
    q = " ".join(f"{math.degrees(x):7.2f}" for x in message["q"])
    return f"q [deg] {q}"


def _seconds(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f} s"
