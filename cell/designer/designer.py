"""The designer as the cell uses it: a loaded policy that turns a `Scene` into the next
instruction, and a dry-run loop that carries instructions out in the twin without the arm."""
from __future__ import annotations

from dataclasses import dataclass

import torch

from ..scene import Scene
from .env import HORIZON, Placement, decode
from .observation import observe
from .policy_file import load_policy


@dataclass
class Step:
    step: int
    action: tuple
    placement: Placement | None       # None: the designer chose the no-op
    success: bool
    refused: str | None = None        # the low level's reason when the block did not move


class Designer:
    def __init__(self, folder):
        self.model, self.card = load_policy(folder)
        self.folder = str(folder)

    def action(self, scene: Scene, deterministic: bool = True, generator=None) -> tuple:
        obs = observe(scene, self.model.cfg.max_blocks)
        with torch.no_grad():
            a, _, _ = self.model.act(torch.as_tensor(obs)[None], deterministic=deterministic, generator=generator)
        return tuple(int(x) for x in a[0])

    def propose(self, scene: Scene) -> Placement | None:
        return decode(self.action(scene))


def dry_run(designer: Designer, env, scene: Scene, stop_on_success: bool = True) -> list:
    """Design a bridge for `scene` with the steps of `env` (a DesignEnv: teleport, or clearance,
    where a target in another body is repaired or refused); returns the steps."""
    env.reset(scene=scene)
    steps = []
    for t in range(HORIZON):
        a = designer.action(env.scene())
        _, _, _, info = env.step(a)
        steps.append(Step(t, a, decode(a), info["success"], info.get("plan_failed")))
        if stop_on_success and info["success"]:
            break
    return steps
