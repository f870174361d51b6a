"""The paper's design MDP (docs/reference.md §1.5-1.8) over the twin: one step is one instruction
(`spec.decode`) carried out by a low level (teleport, motion, clearance), then a settle.

Reward 0.1 on every step that ends with a standing bridge; horizon 30, the last step is
marked `truncated` so the learner bootstraps it.

It lives with the designer, not the trainer: the design search simulates its candidate
instructions in it before the arm moves (`search.py`), and the trainer learns in the same one.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cell.core.scene import MAX_BLOCKS, SLOT_Z, SLOTS, Scene
from cell.core.tasks import TaskConfig, sample_task
from cell.designer.spec import HORIZON, REWARD, decode, in_reach, observe_arrays
from cell.planner.motion import HELD_TOL
from cell.planner.repair import nearest_clear, repair_radius
from cell.sim_twin.world import FAST, SKYLINE_LEN, Profile, World


class DesignEnv:
    """One episode at a time; `reset(state=None)` draws from rho_0 or restores a state."""

    def __init__(self, cfg: TaskConfig | None = None, profile: Profile = FAST, seed: int = 0,
                 max_blocks: int = MAX_BLOCKS, world: World | None = None, low_level: str = "teleport",
                 release_sigma: float = 0.0, repair: bool | tuple = True, refusal_penalty: float = 0.0,
                 reach_penalty: float = 0.0):
        self.cfg = cfg or TaskConfig()
        self.seed(seed)
        # "motion": every instruction must plan as an xArm7 pick-and-place first (a failed plan is
        # a no-op); the planned path is then collapsed to its end, as the reference trains.
        # "mixed": motion with probability `motion_prob` (the current success rate), else teleport.
        # "clearance" (a departure from the paper, ~1000x cheaper than planning): teleport, but
        # a block whose target overlaps another block or a cliff by more than the planner's
        # HELD_TOL is not moved -- the motion generator's commonest refusal of the teleport
        # policy's placements (transfer: GOAL_IN_COLLISION, decks pushed into their neighbours).
        self.low_level = low_level
        # repair: a target that overlaps its neighbours moves to the nearest clear pose within
        # 3 cm sideways / 3 cm up (World.nearest_clear; the planner does the same), else no-op
        self.repair = repair
        # refusal_penalty (a departure from the paper, default 0): subtracted from the reward of
        # a step whose placement the low level refused. A refusal is a no-op, so its advantage
        # is only -(1 - gamma) V(s) ~ -0.01: too faint for the policy to learn to stop asking.
        self.refusal_penalty = refusal_penalty
        # reach_penalty (a departure too, default 0): subtracted when a move is out of reach and
        # the block goes back to its slot. The argmax policy's commonest loop unbuilt is "place a
        # block, then send it back" (cell/bench/stuck.py), which otherwise costs nothing.
        self.reach_penalty = reach_penalty
        self.motion_prob = {}                  # N -> probability of the motion low level ("mixed")
        self.release_sigma = release_sigma
        self.planner = None
        if low_level in ("motion", "mixed"):
            from cell.planner.service import MotionPlanner
            self.planner = MotionPlanner(seed=seed, repair=repair).planner
        self.max_blocks = max_blocks
        self.world = world or World(profile=profile, seed=int(self.rng.integers(2 ** 31)))
        self.t = 0
        self.n = 0
        self.restarted = False

    def seed(self, seed: int):
        """Tasks come from `rng`; the release pushes and the mixed schedule's coin from `push_rng`,
        so how many placements an episode makes does not change the tasks that follow: every
        policy meets the same task sequence from the same seed (paired comparisons)."""
        self.rng = np.random.default_rng(seed)
        self.push_rng = np.random.default_rng([seed, 2])
        if getattr(self, "world", None) is not None:
            self.world.rng = np.random.default_rng([seed, 1])

    def rng_state(self) -> tuple:
        return (self.rng.bit_generator.state, self.world.rng.bit_generator.state,
                self.push_rng.bit_generator.state)

    def set_rng_state(self, state: tuple):
        """A state from before push_rng existed (two generators) leaves push_rng as it is."""
        self.rng.bit_generator.state, self.world.rng.bit_generator.state = state[0], state[1]
        if len(state) > 2:
            self.push_rng.bit_generator.state = state[2]

    # -- episode -------------------------------------------------------------------------------
    def reset(self, state: np.ndarray | None = None, scene: Scene | None = None) -> np.ndarray:
        if not self.world.full:      # no solver history: a restored state replays exactly
            self.world.rebuild()
        if state is not None:
            self.world.set_state(state, redraw_restitution=True)
            self.restarted = True
        else:
            self.world.load_scene(scene if scene is not None else sample_task(self.rng, self.cfg))
            self.restarted = False
        self.n = len(self.world.blocks)
        self.t = 0
        return self.observe()

    def step(self, action):
        """-> obs, reward, truncated, info (success, substeps, moved, out_of_reach)."""
        return self.place(decode(action))

    def place(self, pl):
        """step() for a continuous Placement (None: the no-op), under the same low level: the
        scripted designer's instructions and refined ones go through here."""
        if pl is not None and pl.index >= self.n:      # an absent slot: nothing to move
            pl = None
        substeps, oor, plan_failed = 0, False, None
        if pl is not None and self.planner is not None and (self.low_level == "motion" or
                                                            self.push_rng.random() < self.motion_prob.get(self.n, 0.0)):
            plan = self.planner.plan(self.world.read_scene(), pl)
            if not plan.ok:                      # the reference's failed primitive: nothing moves
                plan_failed = f"{plan.phase}:{plan.failure.name if plan.failure else '?'}"
                pl = None
            elif plan.placed is not None:        # the same box as the target, maybe a symmetric pose
                pl = _Placed(pl.index, tuple(plan.placed[0]), tuple(plan.placed[1]))
        if pl is not None and self.low_level == "clearance":
            target = cleared(self.world, pl, self.repair)
            if target is None:
                plan_failed, pl = "transfer:GOAL_IN_COLLISION (clearance)", None
            elif target != pl.pos:
                pl = _Placed(pl.index, target, pl.quat)
        if pl is not None:
            w = self.world
            if in_reach(pl.pos, pl.quat, w.lengths[pl.index], self.faces()):
                w.teleport(pl.index, pl.pos, pl.quat)
                if self.release_sigma > 0:       # docs/reference.md §7: a random push at the release
                    w.push(pl.index, self.push_rng.normal(0.0, self.release_sigma, 3))
                    w.step(1)
            else:  # out of reach: the block goes back to its own slot
                sx, sy = SLOTS[pl.index]
                w.teleport(pl.index, (sx, sy, SLOT_Z), (0, 0, 0, 1))
                oor = True
            substeps = w.settle()
        heights, counts = self.world.skyline()
        success = bool(counts.all())
        self.t += 1
        truncated = self.t >= HORIZON
        info = dict(success=success, substeps=substeps, moved=pl is not None, out_of_reach=oor, plan_failed=plan_failed,
                    skyline=pad_skyline(heights), n=self.n, restarted=self.restarted)
        reward = REWARD * success - (self.refusal_penalty if plan_failed else 0.0) - (self.reach_penalty if oor else 0.0)
        return self.observe(), reward, truncated, info

    # -- views ---------------------------------------------------------------------------------
    def faces(self):
        return self.world.faces()

    def observe(self) -> np.ndarray:
        w = self.world
        pos, quat, lin, ang = [], [], [], []
        for body in w.blocks:
            a, b = w.p.getBasePositionAndOrientation(body)
            c, d = w.p.getBaseVelocity(body)
            pos.append(a), quat.append(b), lin.append(c), ang.append(d)
        cliffs = [w.p.getBasePositionAndOrientation(c)[0] for c in w.cliffs]
        return observe_arrays(pos, quat, lin, ang, w.lengths, cliffs, w.cliff_half, self.max_blocks)

    def get_state(self) -> np.ndarray:
        return self.world.get_state()

    def scene(self) -> Scene:
        return self.world.read_scene()


def cleared(world: World, pl, repair: bool = True):
    """The clearance low level's target for pl: its own position when block pl.index there
    sinks no more than the planner's HELD_TOL into another block or a cliff, else (repair) the
    nearest such position within reach of a small move, else None."""
    radius = repair_radius(repair)
    if radius:
        return nearest_clear(world, pl.index, pl.pos, pl.quat, HELD_TOL, *radius)
    return tuple(pl.pos) if world.overlap(pl.index, pl.pos, pl.quat) <= HELD_TOL else None


class ClearanceCheck:
    """feasible(scene, placement) -> bool of the "clearance" low level, for designers that run
    outside a DesignEnv (the demonstrations): the block at its target overlaps no other block
    or cliff by more than HELD_TOL. Holds a FAST world of its own."""

    def __init__(self, repair: bool = True):
        self.world = World(profile=FAST)
        self.repair = repair

    def __call__(self, scene: Scene, pl) -> bool:
        self.world.load_scene(scene, redraw_restitution=False, recreate=False)   # same bodies, new poses
        return cleared(self.world, pl, self.repair) is not None

    def close(self):
        self.world.close()


@dataclass(frozen=True)
class _Placed:
    index: int
    pos: tuple
    quat: tuple


def pad_skyline(heights) -> np.ndarray:
    out = np.ones(SKYLINE_LEN, np.float32)
    k = min(len(heights), SKYLINE_LEN)
    out[:k] = heights[:k]
    return out
