"""The simulated world beside a simulated controller in another process, reached over its JSON-RPC.

`harvestd sim-arm --world SEED` hosts a `SimWorld` on the controller's tool outputs, as a real cell has
its plants beside its controller; a daemon or a benchmark in another process asks it what happened:

- `Sim.getWorld` -> `{"seed", "removed", "held", "harvested", "dropped", "events": [{"t", "kind",
  "truss", "tcp", "detail"}]}` (trusses by index in the greenhouse of `seed`);
- `Sim.setWorld(seed)` -> 0 at once; the greenhouse of `seed` (150-300 ms to generate) is built in a
  process of its own, at SCHED_OTHER, and replaces the current one when ready: built on a thread here,
  it would take the controller's GIL for milliseconds while servo targets wait; spawned from the
  controller at its SCHED_FIFO (inherited), its start-up and first build (seconds of CPU at real-time
  priority on one of two cores) were the likely cause of a timing run's only fault: three servo
  replies in a row later than the bound at the first greenhouse change, a 2.7 s gap in the stream.
  `Sim.getWorld` reports the new seed from then on.
"""

from __future__ import annotations

import concurrent.futures
import multiprocessing
import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from harvestd.config import Config
from harvestd.servo.realtime import make_current_process_ordinary
from sim_drivers.arcs.protocol import Kind, Method, method
from sim_drivers.greenhouse import generate_greenhouse
from sim_drivers.world import SimWorld, WorldEvent, WorldEventKind


def world_methods(world: SimWorld, config: Config) -> dict[str, Method]:
    """The `Sim.*` methods of a world, to add to the simulated controller's method table.

    The greenhouse builder's process is spawned here, before the controller listens (and before `run
    --sim` raises it to SCHED_FIFO): spawned at the first `Sim.setWorld`, its start held the
    controller's replies for 50-70 ms, once per timing run, the servo stream's longest gap that no
    stall of the machine's cores explained.
    """
    context = multiprocessing.get_context("spawn")
    builder = concurrent.futures.ProcessPoolExecutor(1, mp_context=context, initializer=make_current_process_ordinary)
    builder.submit(os.getpid)  # the pool spawns its process at the first submission

    def set_world(seed: int) -> int:
        built = builder.submit(generate_greenhouse, seed, config.scene.trusses, config)
        built.add_done_callback(lambda done: world.replace_greenhouse(done.result()))
        return 0

    return {
        "Sim.getWorld": method(lambda: world_report(world)),
        "Sim.setWorld": method(set_world, seed=Kind.INT),
    }


def world_report(world: SimWorld) -> dict[str, Any]:
    held = world.held
    return {
        "seed": world.greenhouse.seed,
        "removed": sorted(world.removed),
        "held": held,
        "harvested": sorted(world.harvested),
        "dropped": sorted(world.dropped),
        "events": [
            {"t": e.t, "kind": e.kind.value, "truss": e.truss, "tcp": list(e.tcp), "detail": e.detail}
            for e in world.events()
        ],
    }


@dataclass(frozen=True)
class WorldState:
    """`Sim.getWorld` read back."""

    seed: int
    removed: frozenset[int]
    held: int | None
    harvested: frozenset[int]
    dropped: frozenset[int]
    events: tuple[WorldEvent, ...]

    @classmethod
    def from_json(cls, reply: dict[str, Any]) -> WorldState:
        events = tuple(
            WorldEvent(float(e["t"]), WorldEventKind(e["kind"]), e["truss"], tuple(e["tcp"]), str(e["detail"]))
            for e in reply["events"]
        )
        return cls(
            int(reply["seed"]),
            frozenset(reply["removed"]),
            reply["held"],
            frozenset(reply["harvested"]),
            frozenset(reply["dropped"]),
            events,
        )


def read_world(call: Callable[..., Any]) -> WorldState:
    """The world of the controller behind `call` (e.g. `AuboSyncClient.call`)."""
    return WorldState.from_json(call("Sim.getWorld"))
