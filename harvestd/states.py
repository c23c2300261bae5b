"""The daemon's state machine: what the robot is doing, which changes are allowed, which commands fit.

A person reading the telemetry sees one of ten states:

    idle ──start──► perceiving ──► planning ──► approaching ──► cutting ──► retracting ──► placing
     ▲                 ▲  │           │  ▲          │                                        │
     │                 │  └─(no target: home or idle)  └─pause: hold──► paused ◄──pause: after release─┤
     │                 └──────────────────── next truss, from the place pose ◄──────────────────────┘
     └── homing ◄── end of harvest, `home`, recovery from fault

Any state may enter `fault` (the controller, the camera or the worker failed); only homing leaves it (a
`resume` or `home` that recovers the controller first). `stop` brakes and ends harvesting in idle.

Beside the state, the snapshot says whether a truss is held: from the cut until the release over the bin,
and from a start-up that finds the gripper closed. With a truss in hand, `stop` and `pause` wait for it
to be placed and seen gone from its plant; `start` and `home` with one held first carry it to the bin
(idle -> retracting or placing: the rest of its way out, or from home to the place pose), and so does a
recovery (homing -> retracting or placing), so no approach starts with a truss in the gripper.

Pure: no I/O, no asyncio. The daemon calls `StateMachine.enter` for every change (a refused change is a
bug, raised as `TransitionError`) and `decide` for every command, which answers with the state the command
leads to or a refusal whose reason names the verb (e.g. "resume: not paused").
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Callable
from dataclasses import dataclass


class State(enum.StrEnum):
    IDLE = "idle"
    PERCEIVING = "perceiving"
    PLANNING = "planning"
    APPROACHING = "approaching"
    CUTTING = "cutting"
    RETRACTING = "retracting"
    PLACING = "placing"
    HOMING = "homing"
    PAUSED = "paused"
    FAULT = "fault"


HARVESTING = frozenset(
    {State.PERCEIVING, State.PLANNING, State.APPROACHING, State.CUTTING, State.RETRACTING, State.PLACING}
)
"""The states of an active harvest cycle (paused is part of a harvest too, but nothing runs)."""

MOVING_WITH_TRUSS = frozenset({State.CUTTING, State.RETRACTING, State.PLACING})
"""Segments a pause lets finish: stopping between the cut and the bin would leave a truss in the gripper."""

_STOPPED = frozenset({State.IDLE, State.FAULT})

ALLOWED: dict[State, frozenset[State]] = {
    State.IDLE: frozenset({State.PERCEIVING, State.HOMING, State.RETRACTING, State.PLACING}),
    State.PERCEIVING: frozenset({State.PLANNING, State.PAUSED, State.HOMING, State.IDLE}),
    State.PLANNING: frozenset({State.APPROACHING, State.PERCEIVING, State.PAUSED, State.HOMING, State.IDLE}),
    State.APPROACHING: frozenset({State.CUTTING, State.PAUSED, State.IDLE}),
    State.CUTTING: frozenset({State.RETRACTING, State.IDLE}),
    State.RETRACTING: frozenset({State.PLACING, State.IDLE}),
    State.PLACING: frozenset({State.PERCEIVING, State.PAUSED, State.HOMING, State.IDLE}),
    State.HOMING: frozenset({State.IDLE, State.PERCEIVING, State.RETRACTING, State.PLACING}),
    State.PAUSED: frozenset({State.PERCEIVING, State.PLANNING, State.APPROACHING, State.HOMING, State.IDLE}),
    State.FAULT: frozenset({State.HOMING}),
}
"""Every allowed change besides entering `fault`, which any state may do."""


class TransitionError(RuntimeError):
    """A change the table does not allow: a bug in the daemon, never a user's mistake."""


@dataclass(frozen=True)
class Snapshot:
    """The state as published on `state`: the mode, the streamed phase, the fault's reason, and whether a truss
    is in the gripper."""

    state: State
    phase: str | None = None
    fault: str | None = None
    held: bool = False


def allowed(source: State, target: State) -> bool:
    return target is State.FAULT or target is source or target in ALLOWED[source]


class StateMachine:
    """The current state with its streamed phase and fault; `on_change` hears every change."""

    def __init__(self, on_change: Callable[[Snapshot, Snapshot], None] | None = None) -> None:
        self._snapshot = Snapshot(State.IDLE)
        self._on_change = on_change

    @property
    def state(self) -> State:
        return self._snapshot.state

    @property
    def snapshot(self) -> Snapshot:
        return self._snapshot

    def enter(self, target: State, *, phase: str | None = None, fault: str | None = None) -> Snapshot:
        """Change to `target` (a fault needs its reason); TransitionError if the table forbids it. A held truss
        stays held."""
        source = self._snapshot.state
        if not allowed(source, target):
            raise TransitionError(f"{source} -> {target} is not an allowed transition")
        if (target is State.FAULT) != (fault is not None):
            raise TransitionError("the fault state, and only it, carries a reason")
        return self._set(Snapshot(target, phase, fault, self._snapshot.held))

    def set_phase(self, phase: str | None) -> Snapshot:
        """The streamed phase changed within the same state (e.g. `home` while homing)."""
        return self._set(dataclasses.replace(self._snapshot, phase=phase))

    def set_held(self, held: bool) -> Snapshot:
        """A truss went into the gripper (the cut, or found there at start-up) or left it (the release)."""
        return self._set(dataclasses.replace(self._snapshot, held=held))

    def _set(self, snapshot: Snapshot) -> Snapshot:
        previous, self._snapshot = self._snapshot, snapshot
        if snapshot != previous and self._on_change is not None:
            self._on_change(previous, snapshot)
        return snapshot


# --- commands -------------------------------------------------------------------------------------------------


class Verb(enum.StrEnum):
    START = "start"
    STOP = "stop"
    PAUSE = "pause"
    RESUME = "resume"
    HOME = "home"


@dataclass(frozen=True)
class Decision:
    """A command's answer: the state it leads to, or why it is refused."""

    accepted: bool
    leads_to: State | None = None
    reason: str | None = None

    @classmethod
    def accept(cls, state: State) -> Decision:
        return cls(True, leads_to=state)

    @classmethod
    def refuse(cls, verb: Verb, why: str) -> Decision:
        return cls(False, reason=f"{verb}: {why}")


@dataclass(frozen=True)
class CommandContext:
    """What a command's answer depends on besides the state."""

    state: State
    fault: str | None = None
    pause_pending: bool = False  # a pause is asked for and waits for the segment to end
    resume_state: State = State.PERCEIVING  # where a resume from paused goes on
    controller_connected: bool = True
    holding: bool = False  # a truss in the gripper: start and home carry it to the bin first
    stop_pending: bool = False  # a stop is asked for and waits for the truss in hand to be placed


def decide(verb: Verb, context: CommandContext) -> Decision:
    """Whether `verb` fits `context`, and the state it leads to."""
    state = context.state
    if context.stop_pending:
        return Decision.refuse(verb, "stopping once the truss in the gripper is in the bin")
    if verb is Verb.START:
        if state is State.IDLE:
            return Decision.accept(State.PLACING if context.holding else State.PERCEIVING)
        return Decision.refuse(verb, _busy_reason(context, "already harvesting"))
    if verb is Verb.STOP:
        if state in HARVESTING or state in (State.PAUSED, State.HOMING):
            return Decision.accept(State.IDLE)
        return Decision.refuse(verb, _busy_reason(context, "not harvesting"))
    if verb is Verb.PAUSE:
        if state in HARVESTING and not context.pause_pending:
            return Decision.accept(State.PAUSED)
        if state is State.PAUSED or context.pause_pending:
            return Decision.refuse(verb, "already paused")
        return Decision.refuse(verb, _busy_reason(context, "not harvesting"))
    if verb is Verb.RESUME:
        if state is State.PAUSED:
            return Decision.accept(context.resume_state)
        if context.pause_pending and state in HARVESTING:  # the pause had not taken effect yet: call it off
            return Decision.accept(state)
        if state is State.FAULT:
            return _recover(verb, context)
        return Decision.refuse(verb, "not paused")
    if verb is Verb.HOME:
        if state in (State.IDLE, State.PAUSED):
            return Decision.accept(State.PLACING if context.holding else State.HOMING)
        if state is State.FAULT:
            return _recover(verb, context)
        if state is State.HOMING:
            return Decision.refuse(verb, "already homing")
        return Decision.refuse(verb, f"harvesting ({state}); stop or pause first")
    raise ValueError(f"unknown verb {verb!r}")  # Verb is closed: a bug in the caller


def _recover(verb: Verb, context: CommandContext) -> Decision:
    if not context.controller_connected:
        return Decision.refuse(verb, f"in fault ({context.fault}) and the controller is not connected yet")
    return Decision.accept(State.HOMING)


def _busy_reason(context: CommandContext, default: str) -> str:
    if context.state is State.FAULT:
        return f"in fault ({context.fault}); use resume or home"
    if context.state is State.PAUSED:
        return "paused; use resume or stop"
    if context.state is State.HOMING:
        return "homing"
    if context.state is State.IDLE:
        return "not harvesting"
    return default
