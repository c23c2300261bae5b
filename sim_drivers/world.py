"""The simulated world: what physically happens to the trusses when the simulated arm cuts and lets go.

It owns the greenhouse of a seed and listens to the simulated controller's tool outputs
(`SimArcsThread(on_tool_output=world.on_tool_output)`), each with the joint vector of that instant:

- the cutter closing cuts a truss only if the TCP (forward kinematics of q with the tool offset) is
  within `CUT_TOLERANCE_M` of the truss's true pick point and the approach axis (tool z) is within
  `APPROACH_TILT_DEG` of horizontal. With the gripper closed the truss is then held; with it open the
  cut truss falls (dropped). A cut anywhere else cuts nothing.
- the gripper opening with a truss held harvests it if the TCP is within `PLACE_TOLERANCE_M` of the
  bin (`planner.place_point`) and drops it anywhere else.

A truss that is held, harvested or dropped is off its plant: `removed` is what the simulated camera must
no longer show. The daemon never asks the world whether a cut worked; it looks again, as a real one
does. The events are the ground truth for tests and benchmarks. The callback runs on the simulator's
thread; everything is guarded by one lock.
"""

from __future__ import annotations

import enum
import math
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from harvestd.benchmarking.truth.arm import TruthArm
from harvestd.config import Config
from sim_drivers.greenhouse import Greenhouse, generate_greenhouse

CUT_TOLERANCE_M = 0.005
APPROACH_TILT_DEG = 3.0
PLACE_TOLERANCE_M = 0.05


class WorldEventKind(enum.StrEnum):
    HELD = "held"  # cut with the gripper closed: the truss hangs in the gripper
    MISSED = "missed"  # the cutter closed on no truss's pick point
    HARVESTED = "harvested"  # released over the bin
    DROPPED = "dropped"  # released elsewhere, or cut with the gripper open


@dataclass(frozen=True)
class WorldEvent:
    t: float  # time.monotonic()
    kind: WorldEventKind
    truss: int | None
    tcp: tuple[float, float, float]
    detail: str


class SimWorld:
    def __init__(self, greenhouse: Greenhouse, config: Config) -> None:
        self._arm = TruthArm.from_config(config)  # the world's own kinematics, not the planner's
        self._gripper_output = config.tool.gripper_output
        self._cutter_output = config.tool.cutter_output
        self._place_point = np.asarray(config.planner.place_point, dtype=float)
        self._lock = threading.Lock()
        self._outputs: dict[int, bool] = {}
        self._events: list[WorldEvent] = []
        self._load(greenhouse)

    @classmethod
    def from_seed(cls, seed: int, config: Config) -> SimWorld:
        return cls(generate_greenhouse(seed, config.scene.trusses, config), config)

    def _load(self, greenhouse: Greenhouse) -> None:
        self._greenhouse = greenhouse
        self._held: int | None = None
        self._harvested: set[int] = set()
        self._dropped: set[int] = set()

    def replace_greenhouse(self, greenhouse: Greenhouse) -> None:
        """A new scene (the next row): every truss back on its plant, nothing held."""
        with self._lock:
            self._load(greenhouse)

    # --- what the camera and the tests see ---------------------------------------------------------------

    @property
    def greenhouse(self) -> Greenhouse:
        with self._lock:
            return self._greenhouse

    @property
    def removed(self) -> frozenset[int]:
        """Trusses no longer on their plants: held, harvested or dropped."""
        with self._lock:
            held = set() if self._held is None else {self._held}
            return frozenset(self._harvested | self._dropped | held)

    @property
    def held(self) -> int | None:
        with self._lock:
            return self._held

    @property
    def harvested(self) -> frozenset[int]:
        with self._lock:
            return frozenset(self._harvested)

    @property
    def dropped(self) -> frozenset[int]:
        with self._lock:
            return frozenset(self._dropped)

    def events(self) -> list[WorldEvent]:
        with self._lock:
            return list(self._events)

    def ripe_left(self) -> list[int]:
        """Ripe trusses still on their plants."""
        removed = self.removed
        return [i for i, truss in self.greenhouse.present() if truss.ripe and i not in removed]

    # --- the simulated controller's hook (its thread) ----------------------------------------------------

    def on_tool_output(self, index: int, value: bool, q: Sequence[float] | ArrayLike) -> None:
        with self._lock:
            was = self._outputs.get(index, False)
            self._outputs[index] = bool(value)
            if value == was:
                return
            frames = self._arm.frames(np.asarray(q, dtype=float))
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = frames.tool[0], frames.tcp[0]
            if index == self._cutter_output and value:
                self._cut(T)
            elif index == self._gripper_output and not value:
                self._release(T[:3, 3])

    def _cut(self, T: np.ndarray) -> None:
        tcp = T[:3, 3]
        tilt = math.degrees(math.asin(min(1.0, abs(float(T[2, 2])))))
        truss = self._truss_at(tcp)
        if truss is None:
            self._note(WorldEventKind.MISSED, None, tcp, self._miss_detail(tcp))
            return
        if tilt > APPROACH_TILT_DEG:
            self._note(
                WorldEventKind.MISSED,
                truss,
                tcp,
                f"approach axis {tilt:.1f} deg from horizontal (> {APPROACH_TILT_DEG})",
            )
            return
        if self._outputs.get(self._gripper_output, False) and self._held is None:
            self._held = truss
            self._note(WorldEventKind.HELD, truss, tcp, "cut and held")
        else:
            self._dropped.add(truss)
            self._note(WorldEventKind.DROPPED, truss, tcp, "cut with the gripper open: fell")

    def _release(self, tcp: np.ndarray) -> None:
        truss, self._held = self._held, None
        if truss is None:
            return
        distance = float(np.linalg.norm(tcp - self._place_point))
        if distance <= PLACE_TOLERANCE_M:
            self._harvested.add(truss)
            self._note(WorldEventKind.HARVESTED, truss, tcp, "released over the bin")
        else:
            self._dropped.add(truss)
            self._note(WorldEventKind.DROPPED, truss, tcp, f"released {distance:.3f} m from the bin")

    def _truss_at(self, tcp: np.ndarray) -> int | None:
        """The truss on its plant whose pick point is within the cut tolerance of `tcp` (the nearest)."""
        removed = self._harvested | self._dropped | ({self._held} if self._held is not None else set())
        best, best_distance = None, CUT_TOLERANCE_M
        for i, truss in self._greenhouse.present():
            if i in removed:
                continue
            distance = float(np.linalg.norm(np.asarray(truss.pick_point) - tcp))
            if distance <= best_distance:
                best, best_distance = i, distance
        return best

    def _miss_detail(self, tcp: np.ndarray) -> str:
        points = self._greenhouse.pick_points
        if not len(points):
            return "no truss in the scene"
        distances = np.linalg.norm(points - tcp, axis=1)
        nearest = int(np.argmin(distances))
        return f"nearest pick point (truss {nearest}) {distances[nearest] * 1000:.1f} mm away"

    def _note(self, kind: WorldEventKind, truss: int | None, tcp: np.ndarray, detail: str) -> None:
        x, y, z = (float(v) for v in tcp)
        self._events.append(WorldEvent(time.monotonic(), kind, truss, (x, y, z), detail))
