"""The planner as a bus component sees it: a Scene and a Placement in, a TrajectoryMsg out
(every segment's samples concatenated, with the slices and gripper actions named), and
back from a TrajectoryMsg to the segments a driver plays."""
from __future__ import annotations

import contextlib
import dataclasses
import time

import numpy as np

from cell.core.geometry import block_angle
from cell.core.messages import TrajectoryMsg
from cell.core.scene import quat_to_matrix
from cell.planner.failures import Failure
from cell.planner.pick_place import PickPlacePlanner, PlanResult, Segment
from cell.planner.timing import Trajectory


def plan_to_msg(plan: PlanResult, step: int, planning_s: float) -> TrajectoryMsg:
    if not plan.ok:
        return TrajectoryMsg(t=[], q=[], rate=0.0, step=step, ok=False, planning_s=planning_s,
                             failure=f"{plan.phase}: {plan.failure.name if plan.failure else '?'} {plan.detail}".strip())
    t, q, qd, qdd, segs = [], [], [], [], []
    offset = 0.0
    for s in plan.segments:
        if s.trajectory is None:
            segs.append([s.name, -1, -1, s.gripper or ""])
            continue
        tr = s.trajectory
        first = len(t)
        t += list(map(float, tr.t + offset))
        q += tr.q.tolist()
        qd += tr.qd.tolist()
        qdd += tr.qdd.tolist()
        offset = t[-1]
        segs.append([s.name, first, len(t) - 1, s.gripper or ""])
    rate = 1.0 / float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    return TrajectoryMsg(t=t, q=q, qd=qd, qdd=qdd, rate=rate, step=step, segments=segs, planning_s=planning_s)


def msg_to_segments(msg: TrajectoryMsg, qd=None, qdd=None, segments=None) -> list:
    """The message's named slices as Segments; `qd`/`qdd`/`segments` replace the message's own
    (a driver that derived velocities from the samples, or one motion for the whole message)."""
    t, q = np.asarray(msg.t, float), np.asarray(msg.q, float)
    qd = np.asarray(msg.qd if qd is None else qd, float)
    qdd = np.asarray(msg.qdd if qdd is None else qdd, float)
    out = []
    for name, a, b, grip in (msg.segments if segments is None else segments):
        tr = None
        if a >= 0:
            tr = Trajectory(t[a:b + 1] - t[a], q[a:b + 1], qd[a:b + 1], qdd[a:b + 1])
        out.append(Segment(name, tr, grip or None))
    return out


class ExecutablePlan:
    """What drivers.base.execute_plan plays, rebuilt from a message."""

    def __init__(self, msg: TrajectoryMsg):
        self.ok = msg.ok
        self.failure = msg.failure
        self.phase = None
        self.segments = msg_to_segments(msg)


class MotionPlanner:
    """PickPlacePlanner on its own planning world, with the workspace fence and the hand camera
    (`mount`: T_flange_cam, default the config's) in its collision model; `link_pad`: the
    executing arm's Cartesian tracking bound (robot.py LINK_PAD for a real arm, 0 for the twin)."""

    # off-centre grasps widen the reach to decks on the cliff tops (cell bench plan: success
    # 0.555 -> 0.685 with them, planning p95 still < 0.5 s)
    GRASP_OFFSETS = (0.0, 0.04, -0.04, 0.07, -0.07)

    def __init__(self, seed: int = 0, fence=None, repair: bool = True, mount=None, link_pad: float = 0.0):
        self.planner = PickPlacePlanner(seed=seed, grasp_offsets=self.GRASP_OFFSETS, repair=repair,
                                        link_pad=link_pad)
        if fence is None:
            from cell.core.config import load_config
            f = load_config().fence
            fence = (f.min, f.max)
        self.planner.checker.fence = (np.asarray(fence[0], float), np.asarray(fence[1], float))
        from cell.core.config import load_config
        from cell.core.xarm7 import mount_matrix
        self.planner.checker.mount_camera(mount_matrix(load_config().camera.hand_eye) if mount is None else mount)

    def plan(self, scene, placement, step: int) -> TrajectoryMsg:
        t0 = time.perf_counter()
        result = self.planner.plan(scene, placement, q_start=scene.joints)
        if not result.ok and result.failure == Failure.NO_PATH_IN_TIME:
            # RRT ran out of its time, which a loaded host makes likely: one more draw, with
            # RETRY_TIME times the time, before the cell counts it as a refusal (with the designer
            # out of moves, a refusal can end a build)
            with patient(self.planner):
                result = self.planner.plan(scene, placement, q_start=scene.joints)
        return plan_to_msg(result, step, time.perf_counter() - t0)


RETRY_TIME = 3.0         # the second draw's RRT time, x the first's


@contextlib.contextmanager
def patient(planner):
    """A PickPlacePlanner whose RRT attempts get RETRY_TIME times their time limit, for one retry."""
    motion = getattr(planner, "motion", None)
    st = getattr(motion, "settings", None)
    if st is None or st.time_limit is None:
        yield planner
        return
    motion.settings = dataclasses.replace(st, time_limit=st.time_limit * RETRY_TIME)
    try:
        yield planner
    finally:
        motion.settings = st


class PlanCheck:
    """feasible(scene, placement) -> bool for the design search on the motion low level: does
    the pick-and-place plan (grasp, OMPL paths, Ruckig timing, every sample checked)? The
    check plans for real on a planning world of its own; `checks`, `failed` and `seconds`
    count what it cost, `reused` the answers taken from an earlier check.

    The cell re-designs after every scan (the scene it sees is never exactly the one the
    simulation predicted), and each design checks the same later moves again on scenes a
    millimetre apart. An answer is reused for a scene and a placement within REUSE_MM and
    REUSE_DEG of one already checked, from the same start joints: a plan does not hinge on a
    millimetre, and the planner node plans the move for real before it runs."""

    REUSE_MM, REUSE_DEG, REUSE_RAD = 3.0, 2.0, 0.005
    MEMORY = 256

    def __init__(self, seed: int = 0, repair: bool = True, link_pad: float = 0.0):
        self.planner = MotionPlanner(seed=seed, repair=repair, link_pad=link_pad).planner
        self.checks = self.failed = self.reused = 0
        self.seconds = 0.0
        self._memo: list = []        # (ids, positions, rotations, placement, joints, answer), newest last

    def __call__(self, scene, placement) -> bool:
        ids = tuple(b.id for b in scene.blocks)
        pos = np.array([b.pos for b in scene.blocks], float)
        rots = [quat_to_matrix(b.quat) for b in scene.blocks]
        pl = np.array([placement.y, placement.z, placement.theta], float)
        joints = None if scene.joints is None else np.asarray(scene.joints, float)
        for m in reversed(self._memo):
            if self._same(m, ids, pos, rots, placement.index, pl, joints):
                self.reused += 1
                return m[-1]
        t0 = time.perf_counter()
        ok = bool(self.planner.plan(scene, placement, q_start=scene.joints).ok)
        self.seconds += time.perf_counter() - t0
        self.checks += 1
        self.failed += not ok
        self._memo = self._memo[-(self.MEMORY - 1):] + [(ids, pos, rots, placement.index, pl, joints, ok)]
        return ok

    def _same(self, m, ids, pos, rots, index, pl, joints) -> bool:
        mids, mpos, mrots, mindex, mpl, mjoints, _ = m
        if mids != ids or mindex != index or (mjoints is None) != (joints is None):
            return False
        mm, rad = self.REUSE_MM / 1000.0, np.radians(self.REUSE_DEG)
        if np.abs(mpl[:2] - pl[:2]).max() > mm or abs(mpl[2] - pl[2]) > rad or np.abs(mpos - pos).max() > mm:
            return False
        if joints is not None and np.abs(mjoints - joints).max() > self.REUSE_RAD:
            return False
        # as solids: a perceived block may carry its marker on another face than the simulated one
        return all(block_angle(a, b) <= rad for a, b in zip(mrots, rots))
