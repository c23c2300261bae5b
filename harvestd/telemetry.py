"""Telemetry and commands on zenoh (`docs/interfaces.md`), JSON payloads under `harvestd/<robot_id>/`.

- `joint_state`: every servo tick, `{"t", "q", "qd", "q_cmd"}`, drained from the servo loop's sample ring
  by a publisher thread of this module, so the servo thread only appends to a deque;
- `state`: on every change and at 1 Hz, `{"mode", "phase", "fault", "held"}`;
- `loop`: 1 Hz servo statistics, `{"rate_hz", "period_p50_ms", "period_p99_ms", "period_max_ms", "missed", ...}`;
- `pick`: one per truss, `{"ok", "outcome", "cycle_time_s", "plan_time_s", "reason"}`;
- `alive`: a liveliness token while the session is open;
- `cmd/<verb>` for start, stop, pause, resume, home: a queryable answering `{"ok": true, "verb", "state"}`, or
  an error reply `{"ok": false, "verb", "reason"}` for a refusal (commands disabled, payload too large or not a
  JSON object, unknown verb, or the daemon's own refusal).

The session is a peer by default, listening on loopback only, with multicast scouting off: nothing on the
network sees the robot unless `[zenoh]` says so. TLS and access control come from a zenoh configuration file
(`zenoh.config_file`, docs/security.md).
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import logging
import re
import threading
import time
from collections.abc import Callable, Coroutine, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import zenoh

from harvestd.config import Config, ZenohConfig
from harvestd.errors import HarvestdError

if TYPE_CHECKING:  # the servo loop brings numpy, scipy and ruckig, which `harvestd monitor` does not need
    from harvestd.servo.messages import ServoSample
    from harvestd.servo.samples import SampleRing
    from harvestd.servo.statistics import LoopStats

log = logging.getLogger(__name__)

VERBS = ("start", "stop", "pause", "resume", "home")
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"  # where the daemon listens, and monitors look, when [zenoh] names none
ANY_LOOPBACK_PORT = "tcp/127.0.0.1:0"  # the fallback when the default port is taken
PUMP_INTERVAL_S = 0.008  # how often the publisher thread drains the sample ring
REPEAT_INTERVAL_S = 1.0  # `state` repeated and `loop` published this often
JSON = zenoh.Encoding.APPLICATION_JSON
RUST_LOCATION = re.compile(r"\s+at /\S+?\.rs:\d+\.?")  # where in zenoh's Rust source an error was raised
JSON5_WRAPPER = re.compile(r'^Json5Err\(Message \{ msg: "(.*?)", location: .*\}\)$', re.DOTALL)


class TelemetryError(HarvestdError):
    """zenoh could not open a session with the configured endpoints."""


# --- messages ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DaemonState:
    mode: str  # e.g. idle, harvesting, paused, homing, faulted
    phase: str | None = None  # the harvest cycle's step or the streamed phase
    fault: str | None = None
    held: bool = False  # a truss in the gripper (added after the first three: older monitors ignore it)

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class PickReport:
    ok: bool
    outcome: str  # `harvestd.outcomes.Outcome`'s value, e.g. picked, held
    cycle_time_s: float | None
    plan_time_s: float | None
    reason: str | None = None

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class CommandReply:
    """The daemon's answer to a command: the state it leads to, or why it is refused."""

    accepted: bool
    state: DaemonState | None = None
    reason: str | None = None

    @classmethod
    def accept(cls, state: DaemonState) -> CommandReply:
        return cls(True, state=state)

    @classmethod
    def refuse(cls, reason: str) -> CommandReply:
        return cls(False, reason=reason)


CommandHandler = Callable[[str, Mapping[str, Any]], CommandReply]


def from_asyncio(
    loop: asyncio.AbstractEventLoop,
    handler: Callable[[str, Mapping[str, Any]], Coroutine[Any, Any, CommandReply]],
    timeout_s: float = 5.0,
) -> CommandHandler:
    """A command handler that runs the daemon's coroutine on its event loop (queries arrive on zenoh threads)."""

    def call(verb: str, args: Mapping[str, Any]) -> CommandReply:
        future = asyncio.run_coroutine_threadsafe(handler(verb, args), loop)
        try:
            return future.result(timeout_s)
        except TimeoutError:
            future.cancel()
            return CommandReply.refuse(f"the daemon did not answer within {timeout_s:g} s")

    return call


def keys(robot_id: str) -> dict[str, str]:
    prefix = f"harvestd/{robot_id}"
    names = ("joint_state", "state", "loop", "pick", "alive")
    return {name: f"{prefix}/{name}" for name in names} | {"cmd": f"{prefix}/cmd"}


# --- sessions ------------------------------------------------------------------------------------------------


def session_config(settings: ZenohConfig, listen: Sequence[str]) -> zenoh.Config:
    """zenoh's configuration: `zenoh.config_file` when given, then `[zenoh]` for each key that file leaves unset.

    A key counts as set in the file when zenoh reads a value there other than its own default (`mode` and
    `scouting/multicast/enabled` default to unset), so a file with TLS endpoints keeps them and one with only
    access control still listens where `[zenoh]` says.
    """
    try:
        config = zenoh.Config.from_file(settings.config_file) if settings.config_file else zenoh.Config()
    except zenoh.ZError as exc:
        raise TelemetryError(f"zenoh.config_file: {settings.config_file}: {_reason(exc)}") from None
    defaults = zenoh.Config()
    ours = {
        "mode": ("zenoh.mode", settings.mode),
        "connect/endpoints": ("zenoh.connect", list(settings.connect)),
        "listen/endpoints": ("zenoh.listen", list(listen) if settings.mode == "peer" else []),
        "scouting/multicast/enabled": ("zenoh.multicast_scouting", settings.multicast_scouting),
    }
    for key, (name, value) in ours.items():
        if config.get_json(key) != defaults.get_json(key):
            continue
        try:
            config.insert_json5(key, json.dumps(value))
        except zenoh.ZError as exc:
            raise TelemetryError(f"{name}: {json.dumps(value)}: {_reason(exc)}") from None
    return config


def open_session(settings: ZenohConfig, listen: Sequence[str] = ()) -> zenoh.Session:
    """A session on `listen` (peer mode) connecting to `settings.connect`; TelemetryError naming the problem."""
    if settings.mode == "client" and not settings.connect and not settings.config_file:
        raise TelemetryError('zenoh: mode "client" needs a router in zenoh.connect')
    try:
        return zenoh.open(session_config(settings, listen))
    except zenoh.ZError as exc:
        raise TelemetryError(f"zenoh: cannot open a session{_endpoints(settings, listen)}: {_reason(exc)}") from None


def open_daemon_session(settings: ZenohConfig) -> zenoh.Session:
    """The daemon's session: `zenoh.listen`, or loopback on the default port (any free one if it is taken)."""
    if settings.listen or settings.mode == "client":
        return open_session(settings, settings.listen)
    try:
        return open_session(settings, [DEFAULT_ENDPOINT])
    except TelemetryError as exc:
        if "Address already in use" not in str(exc):
            raise
    log.warning(
        "zenoh: %s is taken; listening on a free loopback port (monitors must connect to it explicitly)",
        DEFAULT_ENDPOINT,
    )
    return open_session(settings, [ANY_LOOPBACK_PORT])


def monitor_endpoints(settings: ZenohConfig) -> list[str]:
    """Where a monitor on this machine finds the daemon: its router, its listen endpoints, or the default."""
    if settings.connect:
        return list(settings.connect)
    endpoints = [_loopback(e) for e in settings.listen if not e.endswith(":0")]
    return endpoints or [DEFAULT_ENDPOINT]


def _loopback(endpoint: str) -> str:
    for wildcard in ("0.0.0.0", "[::]"):
        endpoint = endpoint.replace(f"/{wildcard}:", "/127.0.0.1:")
    return endpoint


def _reject_constant(name: str) -> Any:
    raise ValueError(f"{name} is not JSON")


def _reason(exc: BaseException) -> str:
    """zenoh's error as a user can act on it: its first line, without Rust source locations or wrappers."""
    text = RUST_LOCATION.sub("", str(exc)).strip()
    unwrapped = JSON5_WRAPPER.match(text)
    text = unwrapped.group(1) if unwrapped else text
    return text.splitlines()[0] if text else type(exc).__name__


def _endpoints(settings: ZenohConfig, listen: Sequence[str]) -> str:
    """` (listening on ...; connecting to ...)`: what the session was to do, or nothing when it was neither."""
    parts = [f"listening on {', '.join(listen)}"] if listen and settings.mode == "peer" else []
    parts += [f"connecting to {', '.join(settings.connect)}"] if settings.connect else []
    return f" ({'; '.join(parts)})" if parts else ""


# --- the daemon's telemetry ----------------------------------------------------------------------------------


class Telemetry:
    """The daemon's zenoh side: publishers, the liveliness token, the command queryable and a publisher thread."""

    def __init__(
        self, config: Config, handler: CommandHandler | None = None, session: zenoh.Session | None = None
    ) -> None:
        self._settings = config.zenoh
        self.keys = keys(config.robot_id)
        self._handler = handler
        self._session = session
        self._owns_session = session is None
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._token: zenoh.LivelinessToken | None = None
        self._queryable: zenoh.Queryable[None] | None = None
        self._state = DaemonState("starting")
        self._state_lock = threading.Lock()
        self._pump: threading.Thread | None = None
        self._closing = threading.Event()
        self._samples: SampleRing | None = None
        self._statistics: Callable[[], LoopStats] | None = None
        self._next_repeat = 0.0

    def open(self) -> Telemetry:
        if self._session is None:
            self._session = open_daemon_session(self._settings)
        session = self._session
        for name in ("joint_state", "state", "loop", "pick"):
            self._publishers[name] = session.declare_publisher(self.keys[name], encoding=JSON)
        self._token = session.liveliness().declare_token(self.keys["alive"])
        self._queryable = session.declare_queryable(f"{self.keys['cmd']}/**", self._on_query)
        self._pump = threading.Thread(target=self._run_pump, name="telemetry", daemon=True)
        self._pump.start()
        return self

    def close(self) -> None:
        self._closing.set()
        if self._pump is not None:
            self._pump.join()
            self._pump = None
        publishers, self._publishers = self._publishers, {}
        for entity in (self._queryable, self._token, *publishers.values()):
            if entity is not None:
                entity.undeclare()
        self._queryable, self._token = None, None
        if self._owns_session and self._session is not None:
            self._session.close()
            self._session = None

    def __enter__(self) -> Telemetry:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- publishing (any thread) ---------------------------------------------------------------------------

    def publish_state(self, state: DaemonState) -> None:
        """Publish at once when the state changed; it is repeated at 1 Hz either way."""
        with self._state_lock:
            changed = state != self._state
            self._state = state
        if changed:
            self._put("state", state.to_json())

    def publish_loop(self, stats: LoopStats) -> None:
        self._put("loop", stats.to_json())

    def publish_pick(self, report: PickReport) -> None:
        self._put("pick", report.to_json())

    def publish_joint_state(self, sample: ServoSample) -> None:
        self._put("joint_state", sample.to_json())

    def _put(self, name: str, message: Mapping[str, Any]) -> None:
        """Publish one message; one that cannot be sent is logged and dropped, never raised into a caller."""
        publisher = self._publishers.get(name)
        if publisher is None:
            return
        try:
            publisher.put(json.dumps(message, allow_nan=False))
        except ValueError as exc:  # NaN or infinity: not JSON
            log.error("telemetry: %s message dropped: %s", name, exc)
        except zenoh.ZError as exc:  # closing under our feet
            log.debug("telemetry: %s message dropped: %s", name, exc)

    # --- the publisher thread (runs while open) -------------------------------------------------------------

    def follow_servo(self, samples: SampleRing, statistics: Callable[[], LoopStats]) -> None:
        """From now on the publisher thread drains `samples` to `joint_state` and publishes `loop` at 1 Hz."""
        self._samples, self._statistics = samples, statistics

    def _run_pump(self) -> None:
        while not self._closing.wait(PUMP_INTERVAL_S):
            self.pump(time.monotonic())

    def pump(self, now: float) -> None:
        """One round of the publisher thread: every queued sample, then what is due at `now`."""
        if self._samples is not None:
            for sample in self._samples.drain():
                self.publish_joint_state(sample)
        if now >= self._next_repeat:
            self._next_repeat += REPEAT_INTERVAL_S
            if self._next_repeat <= now:  # late by more than a period: start the schedule again from now
                self._next_repeat = now + REPEAT_INTERVAL_S
            with self._state_lock:
                state = self._state
            self._put("state", state.to_json())
            if self._statistics is not None:
                self.publish_loop(self._statistics())

    # --- commands (zenoh's threads) ------------------------------------------------------------------------

    def _on_query(self, query: zenoh.Query) -> None:
        with query:  # leaving it finalises the query, so the asker is never left waiting for more replies
            key = str(query.key_expr)
            verb = key.removeprefix(self.keys["cmd"] + "/")
            reply = self._answer(verb, query.payload.to_bytes() if query.payload is not None else b"")
            if reply.accepted:
                assert reply.state is not None
                state = reply.state.to_json()
                query.reply(key, json.dumps({"ok": True, "verb": verb, "state": state}), encoding=JSON)
            else:
                query.reply_err(json.dumps({"ok": False, "verb": verb, "reason": reply.reason}), encoding=JSON)

    def _answer(self, verb: str, payload: bytes) -> CommandReply:
        limit = self._settings.max_command_bytes
        if len(payload) > limit:
            return CommandReply.refuse(f"payload of {len(payload)} bytes is over zenoh.max_command_bytes ({limit})")
        if not self._settings.allow_commands:
            return CommandReply.refuse("commands are disabled (zenoh.allow_commands = false)")
        if verb not in VERBS:
            return CommandReply.refuse(f"unknown command {verb!r}; expected one of {', '.join(VERBS)}")
        try:
            args = json.loads(payload, parse_constant=_reject_constant) if payload.strip() else {}
        except (ValueError, RecursionError):  # not UTF-8, not JSON, NaN, nested too deeply, a 5000-digit number
            return CommandReply.refuse("the payload is not JSON")
        if not isinstance(args, dict):
            return CommandReply.refuse("the payload must be a JSON object")
        if self._handler is None:
            return CommandReply.refuse("the daemon takes no commands yet")
        try:
            return self._handler(verb, args)
        except Exception:  # the daemon's handler failed: answer the query, keep zenoh's thread alive
            log.exception("command %s failed", verb)
            return CommandReply.refuse(f"{verb} failed inside the daemon (see its log)")
