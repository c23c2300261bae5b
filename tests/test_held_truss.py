"""The truss in the gripper, whatever interrupts its pick: `stop`, `pause`, a fault, a shutdown, `kill -9`.

Each case starts a harvest against the simulated controller (a real TCP server) with the simulated world on
its tool outputs, waits for one phase of a pick (the approach; the cut, once the world has the truss in the
gripper; the retract; the place), interrupts it, and holds the daemon's word against the world's truth: every
truss the world saw cut has exactly one result, on `pick` as in the daemon's book, with the outcome the
world agrees with (`picked`: in the bin; `held`: still in the gripper), the state's `held` is the world's,
nothing is dropped, and no `approaching` state reaches zenoh while the world has a truss in the gripper (the
world read as each state message arrives). The kill -9 cases run the daemon as a process of its own
(`daemon_process`) on a controller that outlives it, killed in each phase in turn and restarted each time.

Every wait is an upper bound, never a timing assertion.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import pytest_asyncio
import zenoh
from fault_rig import FaultRig, command_until_accepted, started, wait_for
from sim_controller import WorldController
from test_kill_restart import children, wait_gone

from harvestd.config import Config, ZenohConfig
from harvestd.daemon import Daemon
from harvestd.harvest_cycle import FOUND_REASON
from harvestd.outcomes import MATCH_RADIUS_M, Outcome, TrussResult
from harvestd.states import State
from harvestd.telemetry import open_session
from sim_drivers.arcs.protocol import method
from sim_drivers.world import SimWorld, WorldEventKind
from sim_drivers.world_rpc import world_report

SEED = 7  # a greenhouse with four ripe trusses the planner accepts and the world sees cut
CUT_DWELL_S = 1.5  # long enough to interrupt a pick between the cut and the retract
WAIT_S = 90.0
START_WAIT_S = 180.0
PHASES = ("approach", "cut", "retract", "place")
STOPPING = "stopping once the truss in the gripper is in the bin"


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class Witness:
    """The daemon's `state` and `pick` on zenoh as an operator sees them, each state beside the world's truth."""

    def __init__(self, world: SimWorld, robot_id: str, *, connect: Sequence[str] = (), listen: Sequence[str] = ()):
        self.world = world
        self.robot_id = robot_id
        self.session = open_session(ZenohConfig(connect=tuple(connect)), listen=list(listen))
        self._lock = threading.Lock()
        self._states: list[tuple[dict[str, Any], int | None]] = []
        self._picks: list[dict[str, Any]] = []
        self.session.declare_subscriber(f"harvestd/{robot_id}/state", self._on_state)
        self.session.declare_subscriber(f"harvestd/{robot_id}/pick", self._on_pick)

    def _on_state(self, sample: zenoh.Sample) -> None:
        held = self.world.held  # the world's truth as the message arrives
        with self._lock:
            self._states.append((json.loads(sample.payload.to_bytes()), held))

    def _on_pick(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self._picks.append(json.loads(sample.payload.to_bytes()))

    def states(self) -> list[tuple[dict[str, Any], int | None]]:
        with self._lock:
            return list(self._states)

    def picks(self) -> list[dict[str, Any]]:
        with self._lock:
            return list(self._picks)

    def mode(self) -> str | None:
        states = self.states()
        return states[-1][0]["mode"] if states else None

    def approaches_with_a_truss(self) -> list[tuple[dict[str, Any], int | None]]:
        """Every `approaching` state that came while the world, or the daemon, had a truss in the gripper."""
        return [
            (m, held) for m, held in self.states() if m["mode"] == "approaching" and (held is not None or m["held"])
        ]

    def command(self, verb: str) -> tuple[bool, dict[str, Any]] | None:
        """(accepted, reply) of `cmd/<verb>`; None when no daemon answered (not linked to this session yet)."""
        replies = list(self.session.get(f"harvestd/{self.robot_id}/cmd/{verb}", timeout=10.0))
        if not replies:
            return None
        reply = replies[0]
        if reply.ok is not None:
            return True, json.loads(reply.ok.payload.to_bytes())
        return False, json.loads(reply.err.payload.to_bytes())

    def close(self) -> None:
        self.session.close()


def cut_trusses(world: SimWorld) -> list[int]:
    return [e.truss for e in world.events() if e.kind is WorldEventKind.HELD and e.truss is not None]


def assert_nothing_dropped(world: SimWorld) -> None:
    """No truss fell: none released away from the bin, none cut while another hung in the gripper."""
    assert not world.dropped, [e for e in world.events() if e.kind is WorldEventKind.DROPPED]


def assert_the_report_agrees_with_the_world(world: SimWorld, results: Sequence[TrussResult]) -> None:
    """Each truss the world saw cut has exactly one result, `picked` if the world has it in the bin, `held` if
    in the gripper (or none yet while the daemon still carries it); and no pick the world does not know."""
    assert_nothing_dropped(world)
    trusses = world.greenhouse.trusses
    for truss in cut_trusses(world):
        point = np.asarray(trusses[truss].pick_point)
        mine = [
            r for r in results if r.point is not None and np.linalg.norm(np.asarray(r.point) - point) <= MATCH_RADIUS_M
        ]
        if truss in world.harvested:
            assert [r.outcome for r in mine] == [Outcome.PICKED], (truss, mine)
        else:
            assert world.held == truss and [r.outcome for r in mine] in ([], [Outcome.HELD]), (truss, mine)
    assert sum(r.ok for r in results) == len(world.harvested), results


async def assert_published(witness: Witness, results: Sequence[TrussResult]) -> None:
    """Every result went out on `pick`, in order, with its outcome."""
    await wait_for(lambda: len(witness.picks()) >= len(results), "the pick messages", timeout=10.0)
    picks = witness.picks()
    assert [(p["ok"], p["outcome"]) for p in picks] == [(r.ok, str(r.outcome)) for r in results]


# --- stop, pause and a fault, with the daemon in this process ---------------------------------------------


@dataclass
class Harvester:
    kind: str
    rig: FaultRig
    daemon: Daemon
    run: asyncio.Task[int]
    witness: Witness


KINDS = ("stop", "pause", "fault")


@pytest_asyncio.fixture(loop_scope="module", scope="module", params=KINDS)
async def harvester(request, tmp_path_factory):
    """One daemon per kind of interruption, a fresh greenhouse for its four cases (each leaves it idle)."""
    tool = dataclasses.replace(Config().tool, cut_dwell_s=CUT_DWELL_S)
    rig = FaultRig(tmp_path_factory.mktemp(f"held_{request.param}"), seed=SEED, tool=tool)
    witness = Witness(rig.world, rig.config.robot_id, connect=(rig.endpoint,))
    try:
        daemon = rig.daemon()
        run = await started(daemon)
        yield Harvester(request.param, rig, daemon, run, witness)
        if not run.done():
            daemon.request_shutdown()
            assert await asyncio.wait_for(run, WAIT_S) == 0
    finally:
        witness.close()
        rig.close()


async def reach(harvester: Harvester, phase: str) -> None:
    """Until the pick is in `phase`; from the cut on, with the truss in the gripper (the world says so)."""
    daemon, rig = harvester.daemon, harvester.rig
    state = {"approach": State.APPROACHING, "cut": State.CUTTING, "retract": State.RETRACTING, "place": State.PLACING}
    if phase == "approach":
        await wait_for(lambda: daemon.states.state is State.APPROACHING and not rig.sim.state().steady, "approaching")
        return
    await wait_for(
        lambda: daemon.states.state is state[phase] and rig.world.held is not None,
        f"{phase} with the truss in the gripper",
        timeout=WAIT_S,
    )
    assert daemon.states.snapshot.held


async def interrupt(harvester: Harvester, phase: str) -> None:
    """The interruption of the harvester's kind, and the command that ends it in idle."""
    daemon, rig = harvester.daemon, harvester.rig
    if harvester.kind == "stop":
        assert (await daemon.command("stop", {})).accepted
        if phase != "approach":
            refused = await daemon.command("start", {})  # the pick in hand is finishing
            assert not refused.accepted and refused.reason == f"start: {STOPPING}"
        await wait_for(lambda: daemon.states.state is State.IDLE, "idle after the stop", timeout=WAIT_S)
    elif harvester.kind == "pause":
        assert (await daemon.command("pause", {})).accepted
        await wait_for(lambda: daemon.states.state is State.PAUSED, "paused", timeout=WAIT_S)
        assert rig.world.held is None and not daemon.states.snapshot.held  # placed before the pause
        assert_the_report_agrees_with_the_world(rig.world, daemon.cycle.book.results)  # and seen gone
        assert (await daemon.command("stop", {})).accepted
    else:
        held = rig.world.held
        rig.call("Sim.triggerProtectiveStop")
        await wait_for(lambda: daemon.states.state is State.FAULT, "the fault")
        assert daemon.states.snapshot.held == (held is not None) and rig.world.held == held
        await wait_for(lambda: harvester.witness.states()[-1][0]["mode"] == "fault", "the fault on zenoh", timeout=10)
        assert harvester.witness.states()[-1][0]["held"] == (held is not None)
        await recover(harvester, "resume" if phase == "retract" else "home")


async def recover(harvester: Harvester, verb: str) -> None:
    """`home`: the truss to the bin on its way out, then home and idle. `resume`: to the bin, then the harvest
    goes on, and its next approach is stopped (nothing in the gripper by then)."""
    daemon, rig = harvester.daemon, harvester.rig
    await command_until_accepted(daemon, verb)
    if verb == "home":
        await wait_for(lambda: daemon.states.state is State.IDLE, "homed and idle", timeout=WAIT_S)
        return
    await wait_for(lambda: daemon.states.state is State.APPROACHING, "the next approach", timeout=WAIT_S)
    assert rig.world.held is None
    assert (await daemon.command("stop", {})).accepted
    assert daemon.states.state is State.IDLE


@pytest.mark.asyncio(loop_scope="module")
@pytest.mark.parametrize("phase", PHASES)
async def test_an_interrupted_pick_leaves_no_truss_in_the_gripper_and_none_unreported(harvester, phase):
    daemon, rig, witness = harvester.daemon, harvester.rig, harvester.witness
    assert daemon.states.state is State.IDLE and rig.world.held is None
    cut_before = len(cut_trusses(rig.world))
    assert (await daemon.command("start", {})).accepted
    await reach(harvester, phase)
    held = rig.world.held

    await interrupt(harvester, phase)

    assert daemon.states.state is State.IDLE and not daemon.states.snapshot.held
    assert rig.world.held is None
    if held is not None:
        assert held in rig.world.harvested
        picked = [r for r in daemon.cycle.book.results if r.ok]
        assert picked and picked[-1].reason is None  # seen gone by a look, not assumed
    else:
        assert len(cut_trusses(rig.world)) == cut_before  # stopped before any cut
    assert not any(rig.sim.state().tool_outputs)
    assert_the_report_agrees_with_the_world(rig.world, daemon.cycle.book.results)
    await assert_published(witness, daemon.cycle.book.results)
    assert witness.approaches_with_a_truss() == []
    await wait_for(lambda: not witness.states()[-1][0]["held"], "held: false on zenoh", timeout=10.0)


# --- a shutdown with the truss in the gripper -----------------------------------------------------------


@pytest.mark.asyncio(loop_scope="module")
async def test_a_shutdown_with_the_truss_in_the_gripper_brakes_and_reports_it_held(tmp_path):
    tool = dataclasses.replace(Config().tool, cut_dwell_s=CUT_DWELL_S)
    rig = FaultRig(tmp_path, seed=SEED, tool=tool)
    witness = Witness(rig.world, rig.config.robot_id, connect=(rig.endpoint,))
    try:
        daemon = rig.daemon()
        run = await started(daemon)
        assert (await daemon.command("start", {})).accepted
        await wait_for(lambda: daemon.states.state is State.RETRACTING and rig.world.held is not None, "retracting")
        held = rig.world.held

        daemon.request_shutdown()
        assert await asyncio.wait_for(run, WAIT_S) == 0

        assert rig.world.held == held and rig.sim.state().tool_outputs[rig.config.tool.gripper_output]
        results = daemon.cycle.book.results
        assert [r.outcome for r in results] == [Outcome.HELD]
        assert results[0].line() == "truss 1: held (in the gripper when the daemon stopped)"
        assert rig.lines[-2:] == [results[0].line(), "summary: picked 0 / 1 attempted, median cycle time -, faults 0"]
        assert_the_report_agrees_with_the_world(rig.world, results)
        await assert_published(witness, results)
        assert witness.picks()[0]["reason"] == "held: in the gripper when the daemon stopped"
        assert any(e.endswith(", truss held") for e in rig.recorded_events())
    finally:
        witness.close()
        rig.close()


# --- kill -9 and the restart that finds the gripper closed ------------------------------------------------


class DaemonProcess:
    """`daemon_process` in a subprocess, its standard output collected line by line as it comes."""

    def __init__(self, config: Path) -> None:
        tests = Path(__file__).parent
        path = [str(tests), *filter(None, [os.environ.get("PYTHONPATH")])]
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(path)}
        self.process = subprocess.Popen(
            [sys.executable, "-m", "daemon_process", str(config)],
            cwd=tests.parent,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.lines: list[str] = []
        self._arrived: queue.SimpleQueue[str | None] = queue.SimpleQueue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.process.stdout is not None
        for line in self.process.stdout:
            self._arrived.put(line.rstrip("\n"))
        self._arrived.put(None)

    def wait_line(self, prefix: str, timeout: float = START_WAIT_S) -> str:
        deadline = time.monotonic() + timeout
        while True:
            try:
                line = self._arrived.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                raise AssertionError(f"no {prefix!r} within {timeout} s: {self.lines}") from None
            if line is None:
                stderr = self.process.stderr.read() if self.process.stderr else ""
                raise AssertionError(f"the daemon ended before {prefix!r}: {self.lines}\n{stderr}")
            self.lines.append(line)
            if line.startswith(prefix):
                return line

    def kill(self) -> None:
        """SIGKILL, and its worker and servo processes gone with it (as systemd would find them)."""
        helpers = children(self.process.pid)
        os.kill(self.process.pid, signal.SIGKILL)
        assert self.process.wait(30) == -signal.SIGKILL
        assert wait_gone(helpers, 10.0) == []

    def close(self) -> None:
        if self.process.poll() is None:
            self.process.kill()
            self.process.wait()


class Cell(WorldController):
    """A controller in this process with the world on its tool outputs (`Sim.getWorld` for the daemon's camera),
    and a zenoh session the daemons connect to, restart after restart."""

    def __init__(self, tmp: Path) -> None:
        super().__init__(SEED, extra_methods={"Sim.getWorld": method(lambda: world_report(self.world))})
        host, port = self.host, self.port
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.robot_id = "held-truss"
        self.witness = Witness(self.world, self.robot_id, listen=(endpoint,))
        self.config = tmp / "config.toml"
        self.config.write_text(
            f'robot_id = "{self.robot_id}"\n'
            f'[arm]\nhost = "{host}"\nport = {port}\nreconnect_backoff_max_s = 0.5\n'
            f'[camera]\ndriver = "sim"\n[scene]\nseed = {SEED}\n[tool]\ncut_dwell_s = {CUT_DWELL_S}\n'
            f"[harvest]\nmax_retries = 5\n[servo]\nreply_timeout_s = 0.25\nmax_missed_replies = 4\n"
            f'[zenoh]\nallow_commands = true\nconnect = ["{endpoint}"]\nlisten = ["tcp/127.0.0.1:{free_port()}"]\n'
        )
        self.daemons: list[DaemonProcess] = []

    def daemon(self) -> DaemonProcess:
        daemon = DaemonProcess(self.config)
        self.daemons.append(daemon)
        daemon.wait_line("ready: ")
        return daemon

    def command(self, verb: str) -> dict[str, Any]:
        """`verb` over zenoh, sent again while no daemon answers (its session not linked to this one yet)."""
        deadline = time.monotonic() + WAIT_S
        while (answer := self.witness.command(verb)) is None:
            assert time.monotonic() < deadline, f"{verb}: no daemon answered"
            time.sleep(0.1)
        accepted, reply = answer
        assert accepted, reply
        return reply

    def close(self) -> None:
        for daemon in self.daemons:
            daemon.close()
        self.witness.close()
        super().close()


def until(condition: Callable[[], bool], what: str, timeout: float = WAIT_S) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.005)


def kill_in(cell: Cell, daemon: DaemonProcess, phase: str) -> int | None:
    """`start`, the truss a killed run left in the gripper to the bin first, then kill -9 in `phase` of the next
    pick; the truss in the gripper then."""
    witness, world = cell.witness, cell.world
    held = world.held
    reply = cell.command("start")
    assert reply["state"]["mode"] == ("placing" if held is not None else "perceiving"), reply
    if held is not None:
        until(lambda: held in world.harvested, f"truss {held} in the bin")
    if phase == "approach":
        until(lambda: witness.mode() == "approaching" and not cell.sim.state().steady, "approaching")
    elif phase == "cut":
        until(lambda: world.held is not None, "a truss cut and in the gripper")
    else:
        mode = {"retract": "retracting", "place": "placing"}[phase]
        until(lambda: witness.mode() == mode and world.held is not None, f"{mode} with a truss")
    daemon.kill()
    return world.held


def restart(cell: Cell, held: int | None) -> DaemonProcess:
    """The daemon again, which says what it found in the gripper, homes with it and waits in idle saying so."""
    witness = cell.witness
    daemon = cell.daemon()
    found = [line for line in daemon.lines if line.startswith("the gripper is closed")]
    assert len(found) == (held is not None), daemon.lines
    assert cell.world.held == held  # homed with it, still in the gripper
    ready = len(witness.states())
    until(lambda: len(witness.states()) > ready, "the restarted daemon's state on zenoh")
    assert witness.states()[-1][0] == {"mode": "idle", "phase": None, "fault": None, "held": held is not None}
    return daemon


def test_kill_9_in_every_phase_then_a_restart_that_finds_the_gripper_closed_places_it_first(tmp_path):
    cell = Cell(tmp_path)
    witness, world = cell.witness, cell.world
    try:
        daemon = cell.daemon()
        for phase in PHASES:
            held = kill_in(cell, daemon, phase)
            assert (held is None) == (phase == "approach"), (phase, held)
            daemon = restart(cell, held)
            assert witness.approaches_with_a_truss() == []

        # The last run: `home` takes the truss found in the gripper to the bin first, then homes.
        held = world.held
        assert held is not None
        reply = cell.command("home")
        assert reply["state"]["mode"] == "placing", reply
        until(lambda: held in world.harvested and witness.mode() == "idle", "placed, homed and idle")
        daemon.process.send_signal(signal.SIGTERM)
        assert daemon.process.wait(WAIT_S) == 0
        summary = daemon.wait_line("summary: ")
        assert summary.startswith("summary: picked 1 / 1 attempted"), daemon.lines
        assert f"truss 1: picked; {FOUND_REASON}" in daemon.lines

        assert_nothing_dropped(world)
        assert world.held is None and len(world.harvested) == len(set(cut_trusses(world))) == 3
        picks = witness.picks()
        assert [(p["outcome"], p["reason"]) for p in picks] == [("picked", FOUND_REASON)] * 3, picks
        assert witness.approaches_with_a_truss() == []
    finally:
        cell.close()
