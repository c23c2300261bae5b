"""Is a pick feasible on the true stems? Proven infeasible, shown feasible by a witness, or unsettled.

`settle` tries the proofs first (cheap), then the search. A scene neither proves infeasible nor
yields a witness within the search's budget is `UNSETTLED`: the bench reports it apart and counts it
neither way. Verdicts are cached per problem (a hash of everything they depend on) in a directory, so
a bench run pays for the search once per scene.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Any

import numpy as np

from harvestd.benchmarking.truth import proofs, search
from harvestd.benchmarking.truth.arm import TruthArm
from harvestd.benchmarking.truth.world import ToolShape, TruthWorld
from harvestd.config import Config
from harvestd.vision.stems import StemCurve

VERSION = 1  # bump when what a verdict means changes: older cached verdicts are then ignored


class Feasibility(StrEnum):
    FEASIBLE = "feasible"
    INFEASIBLE = "infeasible"
    UNSETTLED = "unsettled"


@dataclass(frozen=True)
class TruthProblem:
    """One pick on the true stems, as plain data (picklable, hashable into a cache key)."""

    stems: tuple[StemCurve, ...]
    ground_z: float
    pick_point: tuple[float, float, float]
    q_init: tuple[float, ...]
    config: Config
    seed: int

    def key(self) -> str:
        c = self.config
        data = {
            "version": VERSION,
            "stems": [s.to_json() for s in self.stems],
            "ground_z": self.ground_z,
            "pick": list(self.pick_point),
            "q_init": list(self.q_init),
            "arm": [c.arm.model, list(c.arm.joint_lower_limit_deg), list(c.arm.joint_upper_limit_deg)],
            "tool": [
                c.tool.length,
                c.tool.radius,
                c.tool.link_radius,
                c.tool.truss_radius,
                c.tool.truss_top,
                c.tool.truss_bottom,
            ],
            "seed": self.seed,
        }
        return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:24]


@dataclass(frozen=True)
class TruthVerdict:
    feasibility: Feasibility
    reason: str  # the proof, the witness's pick (yaw, way up), or what the search found
    search_time_s: float
    witness_theta: float | None = None  # rad
    witness_y_up: bool | None = None

    def to_json(self) -> dict[str, object]:
        return {
            "feasibility": self.feasibility.value,
            "reason": self.reason,
            "search_time_s": self.search_time_s,
            "witness_theta": self.witness_theta,
            "witness_y_up": self.witness_y_up,
        }

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> TruthVerdict:
        theta = data.get("witness_theta")
        up = data.get("witness_y_up")
        return cls(
            Feasibility(str(data["feasibility"])),
            str(data["reason"]),
            float(data["search_time_s"]),
            None if theta is None else float(theta),
            None if up is None else bool(up),
        )


def settle(problem: TruthProblem) -> TruthVerdict:
    """The verdict on one problem, computed here (OMPL seeded from the problem's seed if not yet)."""
    started = time.perf_counter()
    search.seed_ompl(problem.seed)
    config = problem.config
    arm = TruthArm.from_config(config)
    tool = ToolShape.from_config(config.tool)
    world = TruthWorld(arm, tool, problem.stems, problem.ground_z)
    q0 = np.array(problem.q_init)
    if world.clearance(q0, False)[0] <= 0.0:
        raise ValueError(f"seed {problem.seed}: the start configuration already touches a stem or the ground")
    proof = proofs.out_of_reach(arm, problem.pick_point) or proofs.caged(
        problem.stems, problem.pick_point, tool, arm, problem.ground_z, search.CLEAR_RADIUS, search.CLEAR_HEIGHTS
    )
    if proof is not None:
        return TruthVerdict(Feasibility.INFEASIBLE, proof, time.perf_counter() - started)
    rng = np.random.default_rng([problem.seed, 7])
    witness, why = search.find_witness(world, problem.pick_point, q0, rng)
    elapsed = time.perf_counter() - started
    if witness is None:
        return TruthVerdict(Feasibility.UNSETTLED, why, elapsed)
    pose = witness.pick
    up = "up" if pose.y_up else "down"
    reason = f"a pick at yaw {np.degrees(pose.theta):.0f} deg, tool y {up}, found in {elapsed:.1f} s"
    return TruthVerdict(Feasibility.FEASIBLE, reason, elapsed, pose.theta, pose.y_up)


class TruthCache:
    """Verdicts on disk, one JSON file per problem key."""

    def __init__(self, directory: Path) -> None:
        self.directory = directory

    def get(self, problem: TruthProblem) -> TruthVerdict | None:
        path = self.directory / f"{problem.key()}.json"
        try:
            return TruthVerdict.from_json(json.loads(path.read_text(encoding="utf-8")))
        except (OSError, ValueError, KeyError):
            return None

    def put(self, problem: TruthProblem, verdict: TruthVerdict) -> None:
        self.directory.mkdir(parents=True, exist_ok=True)
        path = self.directory / f"{problem.key()}.json"
        temporary = path.with_suffix(".tmp")
        temporary.write_text(json.dumps(verdict.to_json()), encoding="utf-8")
        temporary.replace(path)


def settle_all(
    problems: Sequence[TruthProblem], cache: TruthCache | None, workers: int
) -> Iterator[tuple[int, TruthVerdict]]:
    """(index, verdict) for every problem: from the cache, else settled `workers` at a time, each in a
    fresh process (OMPL's seed is set once per process, so a verdict does not depend on the order)."""
    missing = []
    for index, problem in enumerate(problems):
        cached = cache.get(problem) if cache is not None else None
        if cached is None:
            missing.append(index)
        else:
            yield index, cached
    if not missing:
        return
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload([__name__])
    with context.Pool(max(1, workers), maxtasksperchild=1) as pool:
        results = pool.imap_unordered(_settle_indexed, [(i, problems[i]) for i in missing])
        for index, verdict in results:
            if cache is not None:
                cache.put(problems[index], verdict)
            yield index, verdict


def _settle_indexed(item: tuple[int, TruthProblem]) -> tuple[int, TruthVerdict]:
    index, problem = item
    return index, settle(problem)
