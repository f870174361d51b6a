"""Collision checking and joint-space paths: a straight line first, then OMPL RRT-Connect.

The collision world is the planning `World(full=True)` of a `Robot`, synced from a `Scene`.
Collision filter groups keep PyBullet's broadphase to the pairs that matter (robot and held
block against the table, plane, cliffs and blocks; never obstacle against obstacle), so one
`performCollisionDetection` + `getContactPoints` answers the environment part of a check.
Self-collision (the world loads the arm without PyBullet's self-collision flag) is checked
pair by pair with `getClosestPoints`, only for the pairs whose bounding boxes overlap.
A held block is the block's own body, moved to the hand (a fixed transform) at every check.
"""
from __future__ import annotations

import atexit
import math
import os
import sys
import time
from dataclasses import dataclass, field

import numpy as np

from cell.core.scene import Scene
from cell.core.xarm7 import TCP_OFFSET
from cell.planner.failures import Failure, PlanFailure
from cell.planner.frames import pos_quat
from cell.planner.robot import DOF, Robot
from cell.sim_twin.world import UNPADDED

# where a held block rests (pick and place) it may sink this far into its support or a
# neighbour: designer targets are binned (DesignEnv's "clearance" low level reads it too)
HELD_TOL = 0.004
# off its rests the planner keeps a held block this far from everything; the safety gate, which
# checks the block where the twin grasped it, refuses only a touch. The twin grasps a block where
# physics puts it, in twin builds on camera scans up to 1.4 mm and 0.5 deg from the scanned pose
# the plan assumed (1.3 mm more at a 30 cm block's end): a plan that grazes is refused for that
GRASP_SLACK = 0.003

_ompl_quiet = False


def _hide_stderr_at_exit():
    # OMPL's nanobind bindings print "nanobind: leaked ..." at interpreter exit (harmless).
    try:
        sys.stderr.flush()
        os.dup2(os.open(os.devnull, os.O_WRONLY), 2)
    except (OSError, ValueError):
        pass


def _ompl():
    global _ompl_quiet
    import ompl.base as ob
    import ompl.geometric as og
    import ompl.util as ou
    if not _ompl_quiet:
        ou.setLogLevel(ou.LogLevel.LOG_ERROR)
        atexit.register(_hide_stderr_at_exit)
        _ompl_quiet = True
    return ob, og, ou


_ompl_seeded = False


def _seed_ompl(ou, seed):
    """OMPL's RNG takes a seed only before its first use in the process (later calls would
    print an error), so the first planner's seed holds for the whole process."""
    global _ompl_seeded
    if not _ompl_seeded:
        ou.RNG.setSeed(int(seed) + 1)
        _ompl_seeded = True


# Collision groups: obstacles only ever meet the robot and the held block.
ENV, ROBOT, HELD = 1, 2, 4
# Non-adjacent link pairs that can touch within the joint limits (3000 random configurations
# sampled; pairs that never touched, and pairs inside the rigid hand, left out).
_HAND = ("gripper_base", "left_finger", "right_finger")
SELF_PAIRS = ([("link_base", b) for b in ("link4", "link5", "link6", "link7", *_HAND)]
              + [(a, b) for a in ("link1", "link2") for b in ("link5", "link6", "link7", *_HAND)]
              + [(a, b) for a in ("link3", "link4", "link5") for b in _HAND]
              + [("link3", "link7"), ("link5", "link7")])
HAND_LINKS = ("left_finger", "right_finger")     # may touch the held block
# the D435 on the hand: 90 x 25 x 25 mm (Intel's datasheet), its body behind the lens, in the
# camera frame (x along the long side); collision-checked against the scene and kept in the fence
CAMERA_HALF = (0.045, 0.0125, 0.0125)
FENCE_TOL = 0.005          # m: PyBullet's AABBs carry a few mm of collision margin
CAMERA_CENTRE = (0.0, 0.0, -0.0125)


class CollisionChecker:
    """`valid(q)`: the arm at q (and the held block, if any) is collision-free."""

    def __init__(self, robot: Robot, robot_margin: float = 0.0, held_tol: float = HELD_TOL,
                 held_clearance: float = 0.0, rest_radius: float = 0.015):
        self.robot = robot
        self.w = robot.world
        self.p = robot.p
        self.body = robot.body
        self.robot_margin = robot_margin      # arm vs anything: any penetration is a collision
        # held block vs obstacles: where it rests (pick and place, within rest_radius) it may
        # sink held_tol into its support (designer targets are binned); anywhere else it may
        # not touch (in the twin a welded block that grazes a cliff edge stops the arm) and must
        # keep held_clearance (contact points report touches only: measured by closest points)
        self.held_tol = held_tol
        self.held_clearance = held_clearance
        self.rest_radius = rest_radius
        self._rest_at: list = []
        self.held: int | None = None          # block index
        self._held_pq = None                  # block pose in the flange frame
        self._off_pairs: list = []
        self.checks = 0
        self._clear: dict = {}                # body -> distance the arm keeps from it (see keep_clear)
        index = dict(robot.link, link_base=-1)
        self.self_pairs = [(index[a], index[b]) for a, b in SELF_PAIRS]
        # the planning world's links are grown by its link_pad (not the fingers): between two
        # of the arm's own links that padding is no collision, only a real overlap is
        pad = getattr(self.w, "link_pad", 0.0)
        self._pair_allow = {(index[a], index[b]): pad * ((a not in UNPADDED) + (b not in UNPADDED))
                            for a, b in SELF_PAIRS}
        self.links = [-1] + list(range(self.p.getNumJoints(self.body)))
        for link in self.links:
            self.p.setCollisionFilterGroupMask(self.body, link, ROBOT, ENV | HELD)
        self.p.setCollisionFilterPair(self.body, self.w.table, -1, -1, 0)   # the base stands on it
        self._filter_obstacles()
        self.camera = None                    # the hand camera's box, when a mount is given
        self._camera_pq = None

    def mount_camera(self, T_flange_cam: np.ndarray):
        """Carry the hand camera's box at T_flange_cam (the mount; cell calibrate's hand-eye)."""
        from cell.planner.frames import trans
        T = np.asarray(T_flange_cam, float) @ trans(*CAMERA_CENTRE)
        if self.camera is None:
            from cell.sim_twin.world import p as pybullet
            pad = getattr(self.w, "link_pad", 0.0)     # the camera keeps the links' margin too
            shape = self.p.createCollisionShape(pybullet.GEOM_BOX, halfExtents=[h + pad for h in CAMERA_HALF])
            self.camera = self.p.createMultiBody(0, shape, -1, (0, 0, -5), (0, 0, 0, 1))
            self.p.setCollisionFilterGroupMask(self.camera, -1, ROBOT, ENV | HELD)
        self._camera_pq = pos_quat(T)

    # -- scene -----------------------------------------------------------------------------
    def sync(self, scene: Scene):
        """Make the planning world hold the scene's cliffs and blocks (poses only)."""
        self.detach()
        self.release_clear()
        self.w.load_scene(scene, redraw_restitution=False, recreate=False)
        self._filter_obstacles()

    def _filter_obstacles(self):
        for body in [self.w.plane, self.w.table, *self.w.cliffs, *self.w.blocks]:
            self.p.setCollisionFilterGroupMask(body, -1, ENV, ROBOT | HELD)

    def block_pose(self, i: int):
        return self.p.getBasePositionAndOrientation(self.w.blocks[i])

    def set_block_pose(self, i: int, pos, quat):
        self.p.resetBasePositionAndOrientation(self.w.blocks[i], pos, quat)

    # -- the held block --------------------------------------------------------------------
    def attach(self, i: int, T_flange_block: np.ndarray, rest_at=None):
        """Carry block i at a fixed pose in the flange frame. `rest_at`: positions where it may
        rest on things (default: where it lies now, the pick)."""
        self.detach()
        body = self.w.blocks[i]
        if rest_at is None:
            rest_at = [self.p.getBasePositionAndOrientation(body)[0]]
        self._rest_at = [np.asarray(x, float) for x in rest_at]
        self.held = i
        self._held_pq = pos_quat(T_flange_block)
        self.p.setCollisionFilterGroupMask(body, -1, HELD, ENV | ROBOT)
        for name in HAND_LINKS:
            self.p.setCollisionFilterPair(self.body, body, self.robot.link[name], -1, 0)
            self._off_pairs.append((body, self.robot.link[name]))

    def detach(self, pos=None, quat=None):
        """Drop the held block (at pos/quat if given: where it was placed)."""
        if self.held is None:
            return
        body = self.w.blocks[self.held]
        for b, link in self._off_pairs:
            self.p.setCollisionFilterPair(self.body, b, link, -1, 1)
        self._off_pairs.clear()
        self.p.setCollisionFilterGroupMask(body, -1, ENV, ROBOT | HELD)
        if pos is not None:
            self.p.resetBasePositionAndOrientation(body, pos, quat)
        self.held = None

    # -- the check -------------------------------------------------------------------------
    def valid(self, q) -> bool:
        return self.collision(q) is None

    fence = None                              # (min xyz, max xyz) the TCP must stay in, table frame
    _fence_key = _fence_tol = None            # the fence as floats, widened by FENCE_TOL

    def collision(self, q) -> str | None:
        """None when collision-free, else a short description of the first contact found
        (leaving the workspace fence counts: a path the safety gate would refuse is no path)."""
        self.checks += 1
        p, body = self.p, self.body
        p.resetJointStatesMultiDof(body, self.robot.arm_joints, [[float(v)] for v in q])  # 1 call, ~9 us
        boxes = {link: p.getAABB(body, link) for link in self.links}     # the fence and self-collision
        if self.fence is not None:
            # PyBullet's forward kinematics (~3 us) rather than robot.tcp_pose (~40 us, numpy);
            # the two agree to 1e-6 m (test_fence_check_uses_the_same_tcp_as_the_robot_model)
            tcp = self.tcp_position()
            if np.any(tcp < self.fence[0]) or np.any(tcp > self.fence[1]):
                return "fence: the TCP at " + str(np.round(tcp, 3).tolist())
            for link, box in boxes.items():      # every link whole, not only the TCP
                if link >= 0 and self._outside(box):
                    return f"fence: link {link} reaches {self._outside(box)}"
        if self.camera is not None or self.held is not None:      # the flange once for both
            fpos, fquat = p.getLinkState(body, self.robot.flange, computeForwardKinematics=True)[4:6]
        if self.camera is not None:
            cpos, cquat = p.multiplyTransforms(fpos, fquat, *self._camera_pq)
            p.resetBasePositionAndOrientation(self.camera, cpos, cquat)
            if self.fence is not None and self._outside(p.getAABB(self.camera)):
                return f"fence: the camera reaches {self._outside(p.getAABB(self.camera))}"
        held = None
        if self.held is not None:
            held = self.w.blocks[self.held]
            bpos, bquat = p.multiplyTransforms(fpos, fquat, *self._held_pq)
            p.resetBasePositionAndOrientation(held, bpos, bquat)
            resting = any(np.linalg.norm(np.subtract(bpos, r)) < self.rest_radius for r in self._rest_at)
            limit = -self.held_tol if resting else 0.0
            if self.fence is not None and self._outside(p.getAABB(held)):
                return f"fence: the held block reaches {self._outside(p.getAABB(held))}"
        p.performCollisionDetection()
        for c in p.getContactPoints(bodyA=body):
            if c[8] < -self.robot_margin:
                return f"link {c[3]} vs body {c[2]}"
        if held is not None:
            for c in p.getContactPoints(bodyA=held):
                if c[2] not in (body, self.camera) and c[8] < limit:
                    return f"held block vs body {c[2]}"
            if not resting and self.held_clearance > 0:
                near = self._near_held(held, self.held_clearance)
                if near is not None:
                    return f"held block within {self.held_clearance * 1000:.1f} mm of body {near}"
        if self.camera is not None:
            for c in p.getContactPoints(bodyA=self.camera):
                if c[2] != body and c[8] < -self.robot_margin:
                    return f"camera vs body {c[2]}"
        for b, d in self._clear.items():
            for part in (body, self.camera):
                if part is not None and p.getClosestPoints(part, b, d):
                    return f"{'camera' if part == self.camera else 'arm'} within {1000 * d:.1f} mm of body {b}"
        return self._self_collision(boxes)

    def _near_held(self, held: int, d: float):
        """A body (not the arm, its camera or the block) within d of the held block, or None:
        closest points only for the bodies whose boxes come within d (usually none)."""
        p = self.p
        lo, hi = p.getAABB(held)
        for b, _ in p.getOverlappingObjects([v - d for v in lo], [v + d for v in hi]) or ():
            if b not in (held, self.body, self.camera) and p.getClosestPoints(held, b, d):
                return b
        return None

    def keep_clear(self, q_start, clearance: float):
        """From q_start on, the arm and camera keep `clearance` from every block, or the distance
        they have at q_start where that is less: a motion away from blocks that rest where the cell
        only expects them (a released block settles a millimetre off) never comes closer."""
        self.release_clear()
        p, body = self.p, self.body
        p.resetJointStatesMultiDof(body, self.robot.arm_joints, [[float(v)] for v in q_start])
        if self.camera is not None:
            fpos, fquat = p.getLinkState(body, self.robot.flange, computeForwardKinematics=True)[4:6]
            p.resetBasePositionAndOrientation(self.camera, *p.multiplyTransforms(fpos, fquat, *self._camera_pq))
        for b in self.w.blocks:
            if b == (None if self.held is None else self.w.blocks[self.held]):
                continue
            near = [c[8] for part in (body, self.camera) if part is not None
                    for c in p.getClosestPoints(part, b, clearance)]
            d = min([clearance, *near])
            if d > 1e-4:
                self._clear[b] = d - 1e-4

    def release_clear(self):
        self._clear = {}

    def outside_fence(self, q) -> str | None:
        """Which part of the arm at q (a link, the camera, the held block) leaves the fence,
        else None: the fence half of `collision`, for the safety gate."""
        p, body = self.p, self.body
        p.resetJointStatesMultiDof(body, self.robot.arm_joints, [[float(v)] for v in q])
        for link in self.links:
            if link >= 0 and self._outside(p.getAABB(body, link)):
                return f"link {link} reaches {self._outside(p.getAABB(body, link))}"
        fpos, fquat = p.getLinkState(body, self.robot.flange, computeForwardKinematics=True)[4:6]
        for name, thing, pq in (("the camera", self.camera, self._camera_pq),
                                ("the held block", None if self.held is None else self.w.blocks[self.held], self._held_pq)):
            if thing is not None:
                p.resetBasePositionAndOrientation(thing, *p.multiplyTransforms(fpos, fquat, *pq))
                if self._outside(p.getAABB(thing)):
                    return f"{name} reaches {self._outside(p.getAABB(thing))}"
        return None

    def _outside(self, box) -> str | None:
        """Where an axis-aligned box (lo, hi) leaves the fence, else None. The fence's floor is
        the table: a box may touch it (fingers at a grasp, a block set down) but not go through."""
        lo, hi = box
        if self._fence_key is not self.fence:     # plain floats: this runs for every link of every sample
            self._fence_key = self.fence
            self._fence_tol = ([float(v) - FENCE_TOL for v in self.fence[0]],
                               [float(v) + FENCE_TOL for v in self.fence[1]])
        f_lo, f_hi = self._fence_tol
        for j in range(3):
            if lo[j] < f_lo[j]:
                return f"{'xyz'[j]} {lo[j]:.3f} m, below {self.fence[0][j]:.2f}"
            if hi[j] > f_hi[j]:
                return f"{'xyz'[j]} {hi[j]:.3f} m, above {self.fence[1][j]:.2f}"
        return None

    def tcp_position(self) -> np.ndarray:
        """World TCP position of the arm as last set in the planning world."""
        (fx, fy, fz), (x, y, z, w) = self.p.getLinkState(self.body, self.robot.flange,
                                                         computeForwardKinematics=True)[4:6]
        d = TCP_OFFSET                       # along the flange's z axis
        return np.array([fx + d * 2 * (x * z + w * y), fy + d * 2 * (y * z - w * x), fz + d * (1 - 2 * (x * x + y * y))])

    def _self_collision(self, boxes) -> str | None:
        p, body = self.p, self.body
        for a, b in self.self_pairs:
            (alo, ahi), (blo, bhi) = boxes[a], boxes[b]
            if (alo[0] > bhi[0] or blo[0] > ahi[0] or alo[1] > bhi[1] or blo[1] > ahi[1]
                    or alo[2] > bhi[2] or blo[2] > ahi[2]):
                continue
            for c in p.getClosestPoints(body, body, 0.0, linkIndexA=a, linkIndexB=b):
                if c[8] < -self.robot_margin - self._pair_allow[a, b]:
                    return f"self: link {a} vs link {b}"
        return None


@dataclass(frozen=True)
class PlannerSettings:
    """How hard to look for a path. `time_limit` per RRT-Connect attempt, CPU seconds of the
    planning thread (None: none);
    `iterations` caps an attempt's iterations (None: none); `resolution` is the largest joint
    step (rad) between collision checks along a motion."""
    name: str = "ours"
    time_limit: float | None = 1.0
    attempts: int = 2
    iterations: int | None = None
    resolution: float = 0.02
    simplify: bool = True


# docs/reference.md §7: straight line, then up to 3 RRT-Connect attempts of 20 iterations, 0.05 rad, no
# time limit.
REFERENCE_SETTINGS = PlannerSettings("reference", time_limit=None, attempts=3, iterations=20, resolution=0.05)


@dataclass
class PathResult:
    path: np.ndarray                  # (n, 7) waypoints, start first
    method: str                       # straight | rrt
    time: float
    checks: int
    attempts: int = 0
    info: dict = field(default_factory=dict)


class MotionPlanner:
    """Joint-space paths for the arm under a `CollisionChecker` (held block included)."""

    def __init__(self, checker: CollisionChecker, settings: PlannerSettings = PlannerSettings(),
                 seed: int = 0):
        ob, og, ou = _ompl()
        self.ob, self.og = ob, og
        self.checker = checker
        self.settings = settings
        self.robot = checker.robot
        _seed_ompl(ou, seed)
        lim = self.robot.limits
        self.space = ob.RealVectorStateSpace(DOF)
        bounds = ob.RealVectorBounds(DOF)
        for j in range(DOF):
            bounds.setLow(j, float(lim.lower[j]))
            bounds.setHigh(j, float(lim.upper[j]))
        self.space.setBounds(bounds)
        self.ss = og.SimpleSetup(self.space)
        self.ss.setStateValidityChecker(self._valid_state)
        self.si = self.ss.getSpaceInformation()
        self.si.setStateValidityCheckingResolution(settings.resolution / self.space.getMaximumExtent())
        self.ss.setPlanner(og.RRTConnect(self.si))
        self.simplifier = og.PathSimplifier(self.si)

    def _valid_state(self, s) -> bool:
        return self.checker.valid([s[i] for i in range(DOF)])

    # -- straight lines --------------------------------------------------------------------
    def motion_valid(self, a, b, resolution: float | None = None) -> bool:
        """Every state on the joint-space segment a-b, at most `resolution` rad apart, is free
        (the end points are assumed checked)."""
        a, b = np.asarray(a, float), np.asarray(b, float)
        n = int(math.ceil(np.max(np.abs(b - a)) / (resolution or self.settings.resolution)))
        return all(self.checker.valid(a + (b - a) * k / n) for k in range(1, n))

    # -- the query -------------------------------------------------------------------------
    def plan(self, start, goal) -> PathResult:
        """A collision-free path start -> goal, or PlanFailure (START_IN_COLLISION,
        GOAL_IN_COLLISION, NO_PATH_IN_TIME)."""
        t0, c0 = time.perf_counter(), self.checker.checks
        start, goal = np.asarray(start, float), np.asarray(goal, float)
        why = self.checker.collision(start)
        if why:
            raise PlanFailure(Failure.START_IN_COLLISION, why)
        why = self.checker.collision(goal)
        if why:
            raise PlanFailure(Failure.GOAL_IN_COLLISION, why)
        if self.motion_valid(start, goal):
            return PathResult(np.stack([start, goal]), "straight", time.perf_counter() - t0,
                              self.checker.checks - c0)
        st = self.settings
        for attempt in range(1, st.attempts + 1):
            path = self._rrt(start, goal)
            if path is not None:
                return PathResult(path, "rrt", time.perf_counter() - t0, self.checker.checks - c0, attempt)
        raise PlanFailure(Failure.NO_PATH_IN_TIME,
                          f"{st.attempts} RRT-Connect attempts ({st.time_limit} s, {st.iterations} iterations)")

    def _rrt(self, start, goal) -> np.ndarray | None:
        st = self.settings
        self.ss.clear()
        a, g = self.space.allocState(), self.space.allocState()
        for j in range(DOF):
            a[j], g[j] = float(start[j]), float(goal[j])
        self.ss.setStartAndGoalStates(a, g)
        ptc = self._termination()
        status = self.ss.solve(ptc)
        if not self.ss.haveExactSolutionPath() or "Exact" not in str(status):
            return None
        path = self.ss.getSolutionPath()
        if st.simplify:   # OMPL's simplification minus its B-spline (it adds many vertices)
            self.simplifier.reduceVertices(path)
            self.simplifier.partialShortcutPath(path)
            self.simplifier.reduceVertices(path)
        q = np.array([[s[j] for j in range(DOF)] for s in path.getStates()])
        q[0], q[-1] = start, goal
        return self._shortcut(q)

    def _termination(self):
        # the limit is the planning thread's CPU time: a host loaded by other work stretches the
        # wall time of a search, not the search itself (an emulated real path next to a bench
        # ran out of 3 wall-clock seconds on a move that plans in one)
        ob, st = self.ob, self.settings
        deadline = None if st.time_limit is None else time.thread_time() + st.time_limit
        cap = st.iterations
        count = [0]

        def stop() -> bool:   # called once per RRT-Connect iteration
            count[0] += 1
            if cap is not None and count[0] > cap:
                return True
            return deadline is not None and time.thread_time() > deadline
        return ob.PlannerTerminationCondition(stop)

    def _shortcut(self, q: np.ndarray) -> np.ndarray:
        """Greedy: from each kept waypoint jump to the farthest one reachable in a line."""
        out, i = [q[0]], 0
        while i < len(q) - 1:
            j = len(q) - 1
            while j > i + 1 and not self.motion_valid(q[i], q[j]):
                j -= 1
            out.append(q[j])
            i = j
        return np.stack(out)
