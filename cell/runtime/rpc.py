"""The cell's request/response keys, its component names, and the bus form of a designer's
Placement (`Instruction`).

* designer  — rpc/design: SceneMsg -> Instruction (policy, search, or the scripted designer)
* planner   — rpc/plan:   Instruction (+ the latest SceneMsg it heard) -> TrajectoryMsg
* twin      — rpc/scan:   -> SceneMsg (perception of the twin's camera, or its ground truth)
              rpc/execute: TrajectoryMsg -> Status; publishes arm/state at the driver rate and
              stops within one control period when an EStop arrives.

Each component declares a liveliness token `cell/<id>/alive/<name>` and meets the others only
through the bus; `cell serve NAME` runs one alone, `cell build` all of them in one process.
"""
from __future__ import annotations

from cell.core.messages import Instruction
from cell.core.scene import Scene
from cell.designer.spec import Placement

RPC_SCAN, RPC_EXECUTE = "rpc/scan", "rpc/execute"
RPC_DRY_RUN = "rpc/dry_run"          # a pick-and-place played in the twin and put back (cell build --step)
RPC_DESIGN, RPC_PLAN = "rpc/design", "rpc/plan"
COMPONENTS = ("designer", "planner", "twin")


def instruction_of(p: Placement | None, scene: Scene, step: int, source: str, final: bool = False) -> Instruction:
    if p is None:
        return Instruction(block_id=-1, index=-1, y=0.0, z=0.0, theta=0.0, step=step, source=source, done=True,
                           final=final)
    return Instruction(block_id=scene.blocks[p.index].id, index=p.index, y=p.y, z=p.z, theta=p.theta,
                       step=step, source=source)


def placement_of(ins: Instruction) -> Placement:
    return Placement(ins.index, ins.y, ins.z, ins.theta)
