"""The planner's model of the xArm7 + gripper: limits, forward kinematics, seeded IK, home.

IK runs PyBullet's `calculateInverseKinematics` on a planning world (a `World(full=True)`
nobody steps), from the seeds given and then from seeded random restarts; every answer is
put back inside the joint limits (the +-2 pi joints are wrapped next to the first seed) and
verified by the DH forward kinematics (< 2 mm, < 2 deg), so PyBullet's IK is never trusted.
The same target, seeds and `Robot(seed=...)` give the same answer, whatever was asked before.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cell.core.scene import ROBOT_BASE
from cell.core.xarm7 import DH, JOINT_LIMITS, TCP_OFFSET, fk_dh
from cell.planner.frames import matrix_to_quat, pose_error, rot, trans
from cell.sim_twin.world import HOME_JOINTS, REFERENCE, World

DOF = 7
CONTINUOUS = np.array([True, False, True, False, True, False, True])   # the +-360 deg joints
# Gripper (cell/sim_twin/assets/make_xarm7_urdf.py): each finger travels inwards from 0 (open,
# 8.5 cm between the pads) to 0.0415 (closed); a w-wide block is touched at (0.085 - w) / 2.
FINGER_OPEN = 0.0
FINGER_CLOSED = 0.0415
FINGER_OPEN_GAP = 0.085
FINGER_REACH = 0.18                 # flange to the pad tips along the approach
HOME_FLANGE = (1.0, 0.3, 0.6)       # docs/reference.md §7: after reset the hand goes top-down here (the
                                    # flange: with the TCP there the arm is out of reach)
# DH geometry for the reach test: the shoulder (F1 origin) to the F5 origin is at most
# |(d3 + d5, a3 + a4)| (the arm stretched); the flange stands d7 from F6, and F6 a6 from F5.
SHOULDER = np.array([0.0, 0.0, DH[0, 1]])
ARM_REACH = float(np.hypot(DH[2, 1] + DH[4, 1], DH[2, 0] + DH[3, 0]))
# m every link but the fingers, and the hand camera, keep from everything when a real arm
# carries the plan out: its Cartesian tracking bound (drivers/xarm.py CART_TRACK_TOL is this
# number), so an arm that strays no further from its planned sweep than the driver allows
# touches nothing the plan cleared. The fingers close on the block they grasp and the held block
# has its own tolerances (motion.py). The twin's arm follows its plan in simulation: no pad.
LINK_PAD = 0.003
IK_POS_TOL = 2e-3
IK_ANG_TOL = math.radians(2.0)


def finger_touch(width: float) -> float:
    """Finger joint value at which the pads touch an object `width` wide."""
    return min(FINGER_CLOSED, max(FINGER_OPEN, (FINGER_OPEN_GAP - width) / 2))


@dataclass(frozen=True)
class Limits:
    """Joint limits the trajectories must respect. Velocity, acceleration and jerk default to
    conservative values well inside the arm's 3.14 rad/s (180 deg/s); scalars apply to all
    seven joints."""
    vel: float | tuple = 1.0          # rad/s
    acc: float | tuple = 2.0          # rad/s^2
    jerk: float | tuple = 10.0        # rad/s^3

    @property
    def lower(self) -> np.ndarray:
        return JOINT_LIMITS[0]

    @property
    def upper(self) -> np.ndarray:
        return JOINT_LIMITS[1]

    def _arr(self, v) -> np.ndarray:
        return np.broadcast_to(np.asarray(v, float), (DOF,)).copy()

    @property
    def max_vel(self) -> np.ndarray:
        return self._arr(self.vel)

    @property
    def max_acc(self) -> np.ndarray:
        return self._arr(self.acc)

    @property
    def max_jerk(self) -> np.ndarray:
        return self._arr(self.jerk)


class Robot:
    """Kinematics and IK of the arm on a planning world (created when not given)."""

    def __init__(self, world: World | None = None, limits: Limits = Limits(), seed: int = 0,
                 ik_iterations: int = 100, ik_refine: int = 4, link_pad: float = 0.0):
        self.world = world or World(None, REFERENCE, full=True, seed=seed, link_pad=link_pad)
        if self.world.robot is None:
            raise ValueError("the planning world has no robot (build it with full=True)")
        self.p = self.world.p
        self.body = self.world.robot
        info = [self.p.getJointInfo(self.body, j) for j in range(self.p.getNumJoints(self.body))]
        self.link = {i[12].decode(): i[0] for i in info}        # link name -> link index
        self.joint = {i[1].decode(): i[0] for i in info}
        self.parent = {i[0]: i[16] for i in info}
        self.flange = self.link["link7"]
        self.tcp = self.link["tcp"]
        self.fingers = [self.joint["left_finger_joint"], self.joint["right_finger_joint"]]
        self.arm_joints = list(self.world.arm_joints)
        self.limits = limits
        self.seed = seed
        self.ik_iterations = ik_iterations
        self.ik_refine = ik_refine
        self.base = np.asarray(ROBOT_BASE, float)
        self._home = None

    # -- kinematics ----------------------------------------------------------------------
    def fk(self, q) -> np.ndarray:
        """World pose (4x4) of the flange."""
        T = fk_dh(q).copy()
        T[:3, 3] += self.base                # the base stands upright: a pure translation
        return T

    def tcp_pose(self, q) -> np.ndarray:
        return self.fk(q) @ trans(z=TCP_OFFSET)

    def within_limits(self, q, tol: float = 1e-9) -> bool:
        q = np.asarray(q, float)
        return bool(np.all(q >= self.limits.lower - tol) and np.all(q <= self.limits.upper + tol))

    def set(self, q):
        self.world.set_arm(q)

    # -- inverse kinematics ----------------------------------------------------------------
    def reachable(self, target: np.ndarray, slack: float = 1e-3) -> bool:
        """A necessary condition: the F5 origin, on a circle of radius a6 about the F6 origin
        (d7 behind the flange, in the plane normal to the flange z), can be within the arm's
        stretch of the shoulder. Rejects out-of-reach poses before any IK iteration."""
        z = target[:3, 2]
        c = target[:3, 3] - self.base - DH[6, 1] * z
        v = SHOULDER - c
        along = float(v @ z)
        across = float(np.linalg.norm(v - along * z))
        return math.hypot(along, across - DH[5, 0]) <= ARM_REACH + slack

    def ik(self, target: np.ndarray, seeds=(), restarts: int = 16,
           rng: np.random.Generator | None = None, accept=None) -> np.ndarray | None:
        """Joints putting the flange at `target` (4x4, world), or None. Seeds are tried first
        (the answer is wrapped next to the first one), then `restarts` random starts.
        `accept(q)`: a solution it refuses (one in collision) sends the search on to the next start."""
        if not self.reachable(target):
            return None
        pos = [float(x) for x in target[:3, 3]]
        quat = [float(x) for x in matrix_to_quat(target)]
        seeds = [np.asarray(s, float) for s in seeds]
        ref = seeds[0] if seeds else None
        rng = rng or np.random.default_rng(self.seed)
        lo = np.where(CONTINUOUS, -math.pi, self.limits.lower)
        hi = np.where(CONTINUOUS, math.pi, self.limits.upper)
        for k in range(len(seeds) + restarts):
            q = seeds[k] if k < len(seeds) else rng.uniform(lo, hi)
            for _ in range(self.ik_refine):          # PyBullet's IK starts from the set state
                self.world.set_arm(q)
                q = np.asarray(self.p.calculateInverseKinematics(
                    self.body, self.flange, pos, quat, maxNumIterations=self.ik_iterations,
                    residualThreshold=1e-5)[:DOF])
                q = self._into_limits(q, ref)
                if q is None:
                    break
                dp, da = pose_error(self.fk(q), target)
                if dp < IK_POS_TOL and da < IK_ANG_TOL:
                    if accept is None or accept(q):
                        return q
                    break
        return None

    def _into_limits(self, q, ref) -> np.ndarray | None:
        """Wrap the continuous joints next to ref (or to within +-pi); None outside limits."""
        q = q.copy()
        centre = ref if ref is not None else np.zeros(DOF)
        wrapped = centre + (q - centre + math.pi) % (2 * math.pi) - math.pi
        q[CONTINUOUS] = wrapped[CONTINUOUS]
        for j in np.flatnonzero(CONTINUOUS):        # the +-2 pi range leaves room to shift back
            if q[j] > self.limits.upper[j]:
                q[j] -= 2 * math.pi
            elif q[j] < self.limits.lower[j]:
                q[j] += 2 * math.pi
        q = np.where(np.abs(q - self.limits.lower) < 1e-6, self.limits.lower, q)
        q = np.where(np.abs(q - self.limits.upper) < 1e-6, self.limits.upper, q)
        return q if self.within_limits(q) else None

    # -- the home configuration --------------------------------------------------------------
    def home_pose(self) -> np.ndarray:
        """Flange top-down at HOME_FLANGE, fingers closing along world y."""
        return trans(*HOME_FLANGE) @ rot("x", math.pi)

    def home_q(self) -> np.ndarray:
        """The reference's home: from j1 = -pi/2 (HOME_JOINTS, folded into the table) the hand
        moved by IK top-down to HOME_FLANGE. Computed once, deterministic."""
        if self._home is None:
            q = self.ik(self.home_pose(), seeds=[np.asarray(HOME_JOINTS, float)], restarts=32,
                        rng=np.random.default_rng(0))
            if q is None:
                raise RuntimeError("no IK for the home pose")
            self._home = q
        return self._home.copy()


_default_home = None


def home_q() -> np.ndarray:
    """The home configuration of the default model (one planning world, built on first use)."""
    global _default_home
    if _default_home is None:
        robot = Robot()
        _default_home = robot.home_q()
        robot.world.close()
    return _default_home.copy()
