"""One instruction -> fetch, close, transfer, release, lift, home (docs/reference.md §7), or a named failure.

For each grasp candidate (nearest pre-grasp first) and each way to put the block down (the
target box under the block's 8 symmetries: a standing pier can be set down from the robot's
side or from either end of the valley, all the same box) every hand pose is solved before
any path is planned: pre-grasp, grasp, lift (LIFT up from the grasp, block in hand),
pre-place (PRE_PLACE above the place pose: the place descends along -z), place, and retreat
(RETREAT up from the place, hand open). A candidate failing there costs only IK.
Then each phase gets a joint path (motion.py), a trajectory (timing.py) and the per-sample
check; the first candidate that passes everything is the plan. Otherwise the failure of the
candidate that got furthest is returned, with its phase.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from cell.core.scene import Scene
from cell.planner.failures import Failure, PlanFailure
from cell.planner.frames import inv, pos_quat, pose, trans
from cell.planner.grasps import MIN_FLANGE_Z, NAMES, SYMMETRIES, Grasp, feasible_grasps
from cell.planner.motion import GRASP_SLACK, HELD_TOL, CollisionChecker, MotionPlanner, PlannerSettings
from cell.planner.repair import nearest_clear, repair_radius
from cell.planner.robot import Limits, Robot
from cell.planner.timing import DEFAULT_RATE, Trajectory, time_path, validate

PHASES = ("fetch", "close", "transfer", "release", "lift", "home")
MIN_TARGET_Z = 0.045      # docs/reference.md §7: targets lower than this are raised to it
LIFT = 0.05               # m up from the grasp before the transfer
PRE_PLACE = (0.07, 0.05)  # m above the place pose (the lower one near the edge of the reach)
RETREAT = (0.07, 0.05)    # m up (or back along the approach) from the place pose after the release
# m the way home keeps from every block: the placed one rests where physics put it, not exactly
# where it was planned (a path planned 0.2 mm past it grazed it in the gate's twin)
HOME_CLEARANCE = 0.005
OFFSET_MARGIN = 0.03      # an off-centre grasp keeps the pads (3 cm wide) this far inside the ends


@dataclass(frozen=True)
class Instruction:
    """Move block `index` (scene order) to a world pose."""
    index: int
    pos: tuple
    quat: tuple

    @classmethod
    def make(cls, x) -> "Instruction":
        """From an Instruction, a designer Placement (index, pos, quat) or (index, pos, quat)."""
        if isinstance(x, Instruction):
            return x
        if hasattr(x, "index") and hasattr(x, "pos") and hasattr(x, "quat"):
            return cls(int(x.index), tuple(x.pos), tuple(x.quat))
        i, pos, quat = x
        return cls(int(i), tuple(pos), tuple(quat))


class Segment(NamedTuple):
    name: str                          # a phase name
    trajectory: Trajectory | None      # None for gripper-only phases
    gripper: str | None                # "close" | "open" | None


@dataclass
class PlanResult:
    ok: bool
    failure: Failure | None = None
    phase: str | None = None
    segments: list = field(default_factory=list)
    stats: dict = field(default_factory=dict)
    instruction: Instruction | None = None
    block_in_hand: np.ndarray | None = None    # block pose in the flange frame while held
    detail: str = ""
    placed: tuple | None = None                # (pos, quat) the block is put at: the target,
                                               # or the same box under one of its symmetries

    @property
    def duration(self) -> float:
        return sum(s.trajectory.duration for s in self.segments if s.trajectory is not None)


class _Fail(Exception):
    def __init__(self, phase, failure, detail=""):
        super().__init__(detail)
        self.phase, self.failure, self.detail = phase, failure, detail


class PickPlacePlanner:
    """Plans pick-and-place motions on its own planning world (a Robot's World)."""

    def __init__(self, robot: Robot | None = None, settings: PlannerSettings = PlannerSettings(),
                 limits: Limits | None = None, rate: float = DEFAULT_RATE, seed: int = 0,
                 max_time: float = 6.0, grasp_offsets: tuple = (0.0,), repair: bool | tuple = False,
                 link_pad: float = 0.0, grasp_slack: float = GRASP_SLACK):
        self.robot = robot or Robot(limits=limits or Limits(), seed=seed, link_pad=link_pad)
        self.limits = limits or self.robot.limits
        self.checker = CollisionChecker(self.robot, held_clearance=grasp_slack)
        self.motion = MotionPlanner(self.checker, settings, seed)
        self.settings = settings
        self.rate = rate
        self.seed = seed
        self.max_time = max_time               # over all grasp candidates: CPU s of the planning thread
        # grasp offsets along the long axis [m]: (0,) is the reference's centre grasp; more
        # (tried after the centre) widen the reach for decks at the cliffs
        self.grasp_offsets = tuple(grasp_offsets)
        # repair: a target whose block would sink into a neighbour moves to the nearest clear
        # pose (World.nearest_clear: <= 3 cm sideways, <= 3 cm up); off, it fails as the
        # reference's does (transfer: GOAL_IN_COLLISION)
        self.repair = repair

    # -- the entry point -------------------------------------------------------------------
    def plan(self, scene: Scene, instruction, q_start=None) -> PlanResult:
        t0, cpu0 = time.perf_counter(), time.thread_time()
        c0 = self.checker.checks
        stats = dict(candidates=0, rejected=[], settings=self.settings.name)
        try:
            ins = Instruction.make(instruction)
        except (TypeError, ValueError) as e:
            return PlanResult(False, Failure.BAD_INSTRUCTION, "fetch", stats=stats, detail=str(e))
        if not 0 <= ins.index < len(scene.blocks) or not np.all(np.isfinite([*ins.pos, *ins.quat])):
            return PlanResult(False, Failure.BAD_INSTRUCTION, "fetch", stats=stats, instruction=ins,
                              detail=f"block index {ins.index} of {len(scene.blocks)} / non-finite target")
        if ins.pos[2] < MIN_TARGET_Z:
            stats["z_raised"] = MIN_TARGET_Z - ins.pos[2]
            ins = Instruction(ins.index, (ins.pos[0], ins.pos[1], MIN_TARGET_Z), ins.quat)
        q0 = np.asarray(q_start if q_start is not None else
                        (scene.joints if scene.joints is not None else self.robot.home_q()), float)
        self.checker.sync(scene)
        radius = repair_radius(self.repair)
        if radius:
            target = nearest_clear(self.robot.world, ins.index, ins.pos, ins.quat, HELD_TOL, *radius)
            if target is not None and target != tuple(ins.pos):
                stats["repaired"] = float(np.linalg.norm(np.subtract(target, ins.pos)))
                ins = Instruction(ins.index, target, ins.quat)
        b = scene.blocks[ins.index]
        T_block = pose(b.pos, b.quat)
        rejected = []
        half = b.length / 2 - OFFSET_MARGIN
        offsets = [s for s in self.grasp_offsets if abs(s) <= half] or [0.0]
        grasps = feasible_grasps(self.robot, self.checker, T_block, q0, self.seed, rejected, offsets)
        stats["rejected"] = rejected
        best = _Fail("fetch", Failure(rejected[0][1]) if rejected else Failure.NO_IK,
                     f"no feasible grasp: {rejected[:3]}")
        best_tried = False                   # best is still the no-grasp placeholder
        result = None
        home = self.robot.home_q()
        if np.max(np.abs(q0 - home)) > 1e-6:
            # then the grasps IK finds from home: from a scan pose the nearest branch can lead into
            # a place the arm folds onto itself, which the branch a pick from home takes does not
            grasps = list(grasps) + [_Later(lambda: feasible_grasps(self.robot, self.checker, T_block, home,
                                                                    self.seed, rejected, offsets))]
        grasps = _expand(grasps)
        for g in grasps:
            for option in self._place_options(ins, g, stats):
                if time.thread_time() - cpu0 > self.max_time:
                    break
                stats["candidates"] += 1
                try:
                    if isinstance(option, _Fail):
                        raise option
                    result = self._plan_grasp(scene, ins, g, q0, option, stats)
                    break
                except _Fail as f:
                    rejected.append((g.name, f.failure.value, f"{f.phase}: {f.detail}"))
                    if not best_tried or PHASES.index(f.phase) > PHASES.index(best.phase):
                        best, best_tried = f, True   # the first candidate to get furthest
            if result is not None or time.thread_time() - cpu0 > self.max_time:
                break
        self.checker.sync(scene)      # leave the planning world as the scene says
        stats["time"] = time.perf_counter() - t0
        stats["checks"] = self.checker.checks - c0
        if result is None:
            return PlanResult(False, best.failure, best.phase, stats=stats, instruction=ins, detail=best.detail)
        result.stats = stats
        stats["duration"] = result.duration
        return result

    # -- one grasp candidate ---------------------------------------------------------------
    def _ik(self, phase, what, T, seeds, restarts=8, free=False):
        """free: only a collision-free solution will do (another IK branch may clear a
        neighbour the nearest one hits); none -> GOAL_IN_COLLISION naming the first contact."""
        if T[2, 3] < MIN_FLANGE_Z:
            raise _Fail(phase, Failure.NO_IK, f"{what}: hand below the table")
        hits = []

        def clear(q):
            why = self.checker.collision(q)
            if why:
                hits.append(why)
            return not why
        q = self.robot.ik(T, seeds=seeds, restarts=restarts, rng=np.random.default_rng(self.seed),
                          accept=clear if free else None)
        if q is None and hits:
            raise _Fail(phase, Failure.GOAL_IN_COLLISION, hits[0])
        if q is None:
            raise _Fail(phase, Failure.NO_IK, f"{what}: no IK")
        return q

    def _ik_up(self, phase, what, T, heights, seed):
        """IK for T raised by the first of `heights` that has a solution."""
        for k, h in enumerate(heights):
            try:
                return self._ik(phase, what, trans(z=h) @ T, [seed])
            except _Fail:
                if k == len(heights) - 1:
                    raise

    def _retreat(self, T_place, q_place):
        """Up from the open hand, or (when that collides: a side grasp) back along the approach."""
        fail = None
        for T in [trans(z=h) @ T_place for h in RETREAT] + [T_place @ trans(z=-h) for h in RETREAT]:
            try:
                q = self._ik("lift", "retreat", T, [q_place])
                self._free("lift", q)
                return q
            except _Fail as f:
                fail = f if fail is None or f.failure == Failure.GOAL_IN_COLLISION else fail
        raise fail

    def _free(self, phase, *qs):
        for q in qs:
            why = self.checker.collision(q)
            if why:
                raise _Fail(phase, Failure.GOAL_IN_COLLISION, why)

    def _place_options(self, ins: Instruction, g: Grasp, stats) -> list:
        """Ways to put the held block down on the target: the target box pose composed with
        each of the block's 8 symmetries (the same box), nearest place configuration first.
        Each is (j, T_block, T_place, q_lift, q_place), or a _Fail when none works."""
        ck = self.checker
        ti = time.perf_counter()
        ck.attach(ins.index, g.block_in_hand, self._rest_at(ins, g))
        try:
            q_lift = self._ik("transfer", "lift", trans(z=LIFT) @ g.grasp, [g.q_grasp])
            self._free("transfer", q_lift)
        except _Fail as f:
            return [f]
        T_target = pose(ins.pos, ins.quat)
        options, fail = [], None
        for j, S in enumerate(SYMMETRIES):
            T_block = T_target @ S
            T_place = T_block @ inv(g.block_in_hand)
            try:
                q_place = self._ik("transfer", "place", T_place, [q_lift, g.q_grasp], restarts=16, free=True)
            except _Fail as f:
                fail = fail if fail is not None and fail.failure == Failure.GOAL_IN_COLLISION else f
                continue
            options.append((float(np.linalg.norm(q_place - q_lift)), j, T_block, T_place, q_lift, q_place))
        stats["time_ik"] = stats.get("time_ik", 0.0) + time.perf_counter() - ti
        options.sort(key=lambda o: o[0])
        return [o[1:] for o in options] or [fail]

    def _rest_at(self, ins: Instruction, g: Grasp) -> list:
        """Where the held block may touch its support: at the pick and at the target."""
        return [(g.grasp @ g.block_in_hand)[:3, 3], ins.pos]

    def _plan_grasp(self, scene: Scene, ins: Instruction, g: Grasp, q0, option, stats) -> PlanResult:
        ck, i = self.checker, ins.index
        j, T_block, T_place, q_lift, q_place = option
        placed = pos_quat(T_block)
        ti = time.perf_counter()
        # the rest of the configurations before any path: a dead end costs no planning
        ck.attach(i, g.block_in_hand, self._rest_at(ins, g))
        q_pre = self._ik_up("transfer", "pre-place", T_place, PRE_PLACE, q_place)
        self._free("transfer", q_pre)
        ck.detach(*placed)
        q_retreat = self._retreat(T_place, q_place)
        q_home = self.robot.home_q()
        self._free("home", q_home)
        stats["time_ik"] = stats.get("time_ik", 0.0) + time.perf_counter() - ti
        # then the paths, in order, each in its own held-block state
        ck.sync(scene)
        segs = [Segment("fetch", self._fetch(q0, g, stats), None), Segment("close", None, "close")]
        ck.attach(i, g.block_in_hand, self._rest_at(ins, g))
        segs.append(Segment("transfer", self._phase("transfer", [g.q_grasp, q_lift, q_pre, q_place], stats), None))
        segs.append(Segment("release", None, "open"))
        ck.detach(*placed)
        segs.append(Segment("lift", self._phase("lift", [q_place, q_retreat], stats), None))
        ck.keep_clear(q_retreat, HOME_CLEARANCE)
        try:
            segs.append(Segment("home", self._phase("home", [q_retreat, q_home], stats), None))
        finally:
            ck.release_clear()
        stats["grasp"] = g.name
        stats["place_symmetry"] = NAMES[j]
        return PlanResult(True, None, None, segs, stats, ins, g.block_in_hand, placed=placed)

    def _fetch(self, q0, g: Grasp, stats) -> Trajectory:
        """To the grasp; from a scan pose whose way there fails, by way of home (where every
        pick-and-place ends, and from where the design search checked this one)."""
        try:
            return self._phase("fetch", [q0, g.q_pre, g.q_grasp], stats)
        except _Fail:
            home = self.robot.home_q()
            if np.max(np.abs(np.asarray(q0, float) - home)) <= 1e-6:
                raise
            stats["fetch_via_home"] = True
            return self._phase("fetch", [q0, home, g.q_pre, g.q_grasp], stats)

    def _phase(self, phase, goals, stats) -> Trajectory:
        """Path through the goals (each leg: straight line or RRT-Connect), timed, checked."""
        pieces, methods = [np.asarray(goals[0], float)[None]], []
        tp = time.perf_counter()
        for a, b in zip(goals[:-1], goals[1:]):
            try:
                r = self.motion.plan(a, b)
            except PlanFailure as e:
                raise _Fail(phase, e.failure, e.detail) from None
            pieces.append(r.path[1:])
            methods.append(r.method)
        stats.setdefault("methods", {})[phase] = methods
        tt = time.perf_counter()
        stats["time_paths"] = stats.get("time_paths", 0.0) + tt - tp
        try:
            traj = time_path(np.concatenate(pieces), self.limits, self.rate)
            validate(traj, self.limits, self.checker)
        except PlanFailure as e:
            raise _Fail(phase, e.failure, e.detail) from None
        stats["time_timing"] = stats.get("time_timing", 0.0) + time.perf_counter() - tt
        return traj


def plan_pick_place(scene: Scene, instruction, planner: PickPlacePlanner | None = None, **kw) -> PlanResult:
    """One-shot convenience: a fresh planner unless one is given."""
    return (planner or PickPlacePlanner(**kw)).plan(scene, instruction)



class _Later:
    """A list of candidates computed only when the ones before it have all failed."""

    def __init__(self, make):
        self.make = make


def _expand(items):
    for it in items:
        if isinstance(it, _Later):
            yield from it.make()
        else:
            yield it
