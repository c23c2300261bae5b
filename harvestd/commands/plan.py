"""`harvestd plan SCENE.json [-o PLAN.json] [--planner ops|rrtconnect|aorrtc|prmstar]`: one pick, offline.

The scene file's robot model and place point (when given) override the configuration's. `ops` plans
with OPS and rolls the task-priority controller out through its waypoints; the other planners are
OMPL's, over the same stem model, to pick configurations of their own (`harvestd.control.baselines`);
their plans have no sub-space. A pick OPS
refuses (no feasible sub-space, a pick point out of reach) is still a plan: `ok` false with the
reason, exit status 0; a `q_init` outside the joint limits is no start the arm can have: one line, exit 2.
The plan goes to `-o` or standard output.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util

from harvestd.config import Config
from harvestd.control.acceptance import accepted
from harvestd.control.limiter import JointLimits
from harvestd.control.pick_plan import PickPlan, plan_pick_ops
from harvestd.errors import HarvestdError
from harvestd.plan_file import Scene, check_points, check_start_pose, read_scene, write_plan


def main(args: argparse.Namespace, config: Config) -> int:
    scene = read_scene(args.scene)
    if scene.robot is not None:
        config = dataclasses.replace(config, arm=dataclasses.replace(config.arm, model=scene.robot))
    check_start_pose(scene, config.arm, args.scene)
    check_points(scene, config, args.scene)
    plan = plan_ops(scene, config) if args.planner == "ops" else plan_baseline(args.planner, scene, config)
    plan = accepted(plan, JointLimits.from_arm_config(config.arm))  # what the daemon would stream, or refuse
    text = write_plan(plan, args.output)
    if args.output is None:
        print(text, end="")
    return 0


def plan_ops(scene: Scene, config: Config) -> PickPlan:
    plan, _, _ = plan_pick_ops(scene.cloud, scene.pick_point, scene.q_init, scene.place_point, config)
    return plan


def plan_baseline(planner: str, scene: Scene, config: Config) -> PickPlan:
    """An OMPL baseline through `harvestd.control.baselines.plan_with_ompl`, when that module is installed."""
    if importlib.util.find_spec("harvestd.control.baselines") is None:
        raise HarvestdError(f"planner {planner!r} is not available: harvestd.control.baselines is not installed")
    from harvestd.control.baselines import plan_with_ompl
    from harvestd.control.ompl_legs import is_baseline

    if not is_baseline(planner):
        raise HarvestdError(f"unknown planner {planner!r}")
    environment, baseline = plan_with_ompl(
        planner,
        scene.cloud,
        scene.pick_point,
        scene.q_init,
        scene.place_point,
        config,
    )
    return PickPlan(
        ok=baseline.ok,
        reason=baseline.reason,
        planner=planner,
        plan_time_s=baseline.plan_time_s,
        stems=environment.stems,
        subspace=None,
        q_pick=baseline.q_pick if baseline.ok else None,
        nodes=baseline.nodes if baseline.ok else 0,
        trajectory=baseline.trajectory if baseline.ok else None,
    )
