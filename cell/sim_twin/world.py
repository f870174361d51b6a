"""The one twin builder: a PyBullet world built from a `Scene`.

The same class serves every role (training physics, planning collision world, the twin
driver, the verifier, the rendered camera); what differs is the `Profile`:

* `REFERENCE` — the authors' settle schedule (docs/reference.md §1.4): 1/240 s, default solver,
  100 unconditional steps then blocks of 50 until the stacked block speed < 1e-3 m/s.
* `FAST` — the training step: 1/120 s, 10 solver iterations, a settle that ends as soon
  as every moving block has been at rest for two checks in a row, and blocks parked in
  their table slots taken out of the simulation (they cannot touch anything in the valley
  and the observation does not depend on where they lie).
* `TWIN` — REFERENCE, with resting blocks put to sleep: the twin and the emulated arm run
  physics for the whole of a build (≈17 s of contact per pick-and-place), and a standing
  structure otherwise creeps along the gap by solver jitter, 4–20 mm per pick-and-place
  (`python -m cell.bench.creep`). A block whose speed stays under 3 cm/s for 2 s (Bullet's fixed sleep
  time) stops being integrated until something active touches it; a teleport wakes them all.

`full=True` adds the table mesh and the xArm7; training worlds leave both out.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, replace

import numpy as np
import pybullet_data

from cell.core.scene import (
    BLOCK_HALF_W,
    CLIFF_HALF,
    CLIFF_HEIGHT,
    CLIFF_X,
    ROBOT_BASE,
    SLOT_Z,
    SLOTS,
    Block,
    Cliff,
    Scene,
    skyline_ray_ys,
)
from cell.sim_twin import quiet_import

p = quiet_import("pybullet")
ASSETS = os.path.join(os.path.dirname(__file__), "assets")
XARM7_URDF = os.path.join(ASSETS, "xarm7.urdf")
HOME_JOINTS = (-math.pi / 2, 0, 0, 0, 0, 0, 0)        # docs/reference.md §7: j1 = -pi/2, others 0
GRAVITY = -10.0
BLOCK_MASS = 1.0
BLOCK_FRICTION = 0.5
TABLE_FRICTION = 1.0
LINEAR_DAMPING = 0.005
RESTITUTION = (0.35, 0.65)
DECK_Z = CLIFF_HEIGHT + 2 * BLOCK_HALF_W              # success threshold 0.25 m
RAY_HIT_MIN_Z = DECK_Z - 0.01                         # a ray counts above 0.24 m
SKYLINE_LEN = 38                                      # round(0.75 / 0.02)
STATE_BLOCK = 15                                      # length, pos3, quat4, lin3, ang3, restitution


@dataclass(frozen=True)
class Profile:
    name: str
    dt: float
    solver_iterations: int | None     # None: PyBullet's default
    min_steps: int                    # unconditional substeps after a teleport
    check_every: int
    max_steps: int
    lin_eps: float                    # m/s
    ang_eps: float | None             # rad/s; None ignores angular velocity (as the reference)
    rest_checks: int                  # consecutive at-rest checks to stop
    park_static: bool                 # take parked blocks out of the simulation
    stacked_norm: bool = False        # reference: norm of all stacked velocities
    sleep_threshold: float | None = None   # (m/s)^2; None: blocks never sleep


REFERENCE = Profile("reference", 1 / 240, None, 100, 50, 500, 1e-3, None, 1, False, stacked_norm=True)
FAST = Profile("fast", 1 / 120, 10, 6, 3, 250, 4e-3, 4e-2, 2, True)
# 1e-3 (m/s)^2: jitter never reaches 3 cm/s, a block that really falls or tips passes it
# within a few hundredths of a second; measured in cell/bench/creep.py
TWIN = replace(REFERENCE, name="twin", sleep_threshold=1e-3)
PROFILES = {"reference": REFERENCE, "fast": FAST, "twin": TWIN}


@dataclass
class Camera:
    eye: tuple = (0.55, 0.60, 0.95)
    target: tuple = (1.25, 0.60, 0.10)
    up: tuple = (0, 0, 1)
    fov_deg: float = 58.0             # RealSense D435 colour vertical FOV is ~42-58 deg
    width: int = 640
    height: int = 480
    near: float = 0.05
    far: float = 3.0


PUSH_DT = 1 / 240                                     # the reference's release push lasts one such step

UNPADDED = ("left_finger", "right_finger")     # they close on the block they grasp


def padded_urdf(pad: float) -> str:
    """The xArm7's URDF with every collision shape but the fingers' grown by `pad` m on each
    side (a planning world's safety margin; the physics twin keeps the true shapes), written
    once per pad to the temporary folder -> its path."""
    import tempfile
    import xml.etree.ElementTree as ET
    path = os.path.join(tempfile.gettempdir(), f"cell-xarm7-pad{pad * 1000:.2f}mm-{os.getuid()}.urdf")
    if os.path.exists(path) and os.path.getmtime(path) >= os.path.getmtime(XARM7_URDF):
        return path
    tree = ET.parse(XARM7_URDF)
    for link in tree.getroot().iter("link"):
        if link.get("name") in UNPADDED:
            continue
        for geom in link.iterfind("collision/geometry/*"):
            if "radius" in geom.attrib:
                geom.set("radius", f"{float(geom.get('radius')) + pad:.6f}")
            if geom.tag == "cylinder":        # a capsule's caps grow with its radius
                geom.set("length", f"{float(geom.get('length')) + 2 * pad:.6f}")
            if geom.tag == "box":
                geom.set("size", " ".join(f"{float(v) + 2 * pad:.6f}" for v in geom.get("size").split()))
    tmp = f"{path}.{os.getpid()}.tmp"
    tree.write(tmp)
    os.replace(tmp, path)                     # whole or not at all: other processes read it
    return path


class World:
    """A PyBullet client holding cliffs, blocks and (full worlds) table and xArm7."""

    def __init__(self, scene: Scene | None = None, profile: Profile = FAST, full: bool = False,
                 gui: bool = False, seed: int = 0, link_pad: float = 0.0):
        self.profile = profile
        self.full = full
        self.link_pad = link_pad           # planning worlds: the arm's collision shapes grown by this
        self.rng = np.random.default_rng(seed)
        self.cid = p.connect(p.GUI if gui else p.DIRECT)
        self.p = _Client(self.cid)
        self._build_static()
        if scene is not None:
            self.load_scene(scene)

    def _build_static(self):
        """Physics settings, plane, table, cliffs and (full worlds) the robot; no blocks."""
        self._probes = {}                  # block length -> probe shape (overlap); gone with a reset
        profile, full = self.profile, self.full
        self.p.setGravity(0, 0, GRAVITY)
        params = dict(fixedTimeStep=profile.dt, deterministicOverlappingPairs=1)
        if profile.solver_iterations:
            params["numSolverIterations"] = profile.solver_iterations
        self.p.setPhysicsEngineParameter(**params)
        self.p.setAdditionalSearchPath(pybullet_data.getDataPath())
        self.plane = self.p.loadURDF("plane.urdf", [0, 0, -0.795])
        if full:
            self.table = self.p.loadURDF("table/table.urdf", [1.2, 0.6, -0.625],
                                         p.getQuaternionFromEuler([0, 0, math.pi / 2]))
        else:  # the table top as one box: blocks only ever touch the top
            self.table = self._box((0.5, 0.75, 0.02), (1.2, 0.6, -0.02), mass=0)
        self.p.changeDynamics(self.table, -1, lateralFriction=TABLE_FRICTION)
        self.cliff_half = [(CLIFF_HALF,) * 3, (CLIFF_HALF,) * 3]
        self.cliffs = [self._box((CLIFF_HALF,) * 3, (CLIFF_X, y, CLIFF_HALF), mass=0, rgba=(0.55, 0.45, 0.35, 1))
                       for y in (0.2, 1.0)]
        self.robot = None
        if full and os.path.exists(XARM7_URDF):
            urdf = padded_urdf(self.link_pad) if self.link_pad else XARM7_URDF
            self.robot = self.p.loadURDF(urdf, ROBOT_BASE, useFixedBase=True,
                                         flags=p.URDF_USE_SELF_COLLISION_EXCLUDE_PARENT)
            self.arm_joints = [j for j in range(self.p.getNumJoints(self.robot))
                               if self.p.getJointInfo(self.robot, j)[1].decode().startswith("joint")][:7]
            self.set_arm(HOME_JOINTS)
        self.blocks: list[int] = []        # body ids, index = block slot
        self.lengths: list[float] = []
        self.restitution: list[float] = []
        self.parked: list[bool] = []
        self.block_ids: list[int] = []
        self.marker_ids: list = []
        self.cliff_markers = [0, 1]

    def rebuild(self):
        """A fresh simulation (no solver history): the same state then gives the same outcome
        in any world. Cheap for training worlds (boxes only); full worlds reload meshes."""
        self.p.resetSimulation()
        self._build_static()


    # -- construction ---------------------------------------------------------------------------
    def _box(self, half, pos, mass, rgba=(0.8, 0.8, 0.8, 1), quat=(0, 0, 0, 1)):
        col = self.p.createCollisionShape(p.GEOM_BOX, halfExtents=half)
        vis = self.p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=rgba)
        return self.p.createMultiBody(mass, col, vis, pos, quat)

    def close(self):
        if self.cid is not None:
            p.disconnect(self.cid)
            self.cid = None

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass

    def load_scene(self, scene: Scene, redraw_restitution: bool = True, recreate: bool = True):
        """Move the cliffs, (re)create the blocks, set every pose. Recreating the bodies drops
        the solver's cached contacts, so the same scene gives the same outcome in any world."""
        for k, c in enumerate(sorted(scene.cliffs, key=lambda c: c.pos[1])):
            if tuple(c.half) != tuple(self.cliff_half[k]):
                self.p.removeBody(self.cliffs[k])
                self.cliffs[k] = self._box(tuple(c.half), c.pos, 0, (0.55, 0.45, 0.35, 1))
                self.cliff_half[k] = tuple(c.half)
            self.p.resetBasePositionAndOrientation(self.cliffs[k], c.pos, (0, 0, 0, 1))
            self.cliff_markers[k] = c.marker_id
        n = len(scene.blocks)
        for i in range(n, len(self.blocks)):
            self.p.removeBody(self.blocks[i])
        del self.blocks[n:], self.lengths[n:], self.restitution[n:], self.parked[n:]
        for i, b in enumerate(scene.blocks):
            if i < len(self.blocks) and abs(self.lengths[i] - b.length) < 1e-9 and not recreate:
                continue
            if i < len(self.blocks):
                self.p.removeBody(self.blocks[i])
            body = self._box(b.half_extents, b.pos, BLOCK_MASS, _block_colour(b.length))
            if i < len(self.parked):
                self.parked[i] = False
            self.p.changeDynamics(body, -1, lateralFriction=BLOCK_FRICTION, linearDamping=LINEAR_DAMPING)
            if self.profile.sleep_threshold is not None:
                self.p.changeDynamics(body, -1, activationState=p.ACTIVATION_STATE_ENABLE_SLEEPING,
                                      sleepThreshold=self.profile.sleep_threshold)
            if i < len(self.blocks):
                self.blocks[i], self.lengths[i] = body, b.length
            else:
                self.blocks.append(body)
                self.lengths.append(b.length)
                self.restitution.append(0.5)
                self.parked.append(False)
        self.block_ids = [b.id for b in scene.blocks]
        self.marker_ids = [b.marker_id for b in scene.blocks]
        for i, b in enumerate(scene.blocks):
            self.p.resetBasePositionAndOrientation(self.blocks[i], b.pos, b.quat)
            self.p.resetBaseVelocity(self.blocks[i], b.lin_vel, b.ang_vel)
            self._set_parked(i, self.profile.park_static and at_slot(i, b.pos, b.quat))
        if redraw_restitution:
            self.restitution = list(self.rng.uniform(*RESTITUTION, n))
        for i in range(n):
            self.p.changeDynamics(self.blocks[i], -1, restitution=float(self.restitution[i]))
        if scene.joints is not None and self.robot is not None:
            self.set_arm(scene.joints)
        self.wake()

    def _set_parked(self, i: int, parked: bool):
        """A parked block is static and collides with nothing (FAST profile only)."""
        if self.parked[i] == parked:
            return
        body = self.blocks[i]
        self.p.changeDynamics(body, -1, mass=0.0 if parked else BLOCK_MASS)
        self.p.setCollisionFilterGroupMask(body, -1, 0 if parked else 1, 0 if parked else -1)
        self.parked[i] = parked

    # -- reading -------------------------------------------------------------------------------
    def read_scene(self, source: str = "twin") -> Scene:
        cliffs = []
        for k in range(2):
            pos, _ = self.p.getBasePositionAndOrientation(self.cliffs[k])
            cliffs.append(Cliff(k, tuple(pos), self.cliff_half[k], self.cliff_markers[k]))
        blocks = []
        for i, body in enumerate(self.blocks):
            pos, quat = self.p.getBasePositionAndOrientation(body)
            lin, ang = self.p.getBaseVelocity(body)
            blocks.append(Block(self.block_ids[i], self.lengths[i], tuple(pos), tuple(quat), self.marker_ids[i],
                                tuple(lin), tuple(ang)))
        joints = self.arm() if self.robot is not None else None
        return Scene(cliffs, blocks, joints, source=source)

    def poses(self) -> np.ndarray:
        """(n, 7) positions and quaternions of the blocks."""
        out = np.empty((len(self.blocks), 7))
        for i, body in enumerate(self.blocks):
            pos, quat = self.p.getBasePositionAndOrientation(body)
            out[i, :3], out[i, 3:] = pos, quat
        return out

    # -- compact state (PMR restarts, save/restore) ----------------------------------------------
    def get_state(self) -> np.ndarray:
        """Everything physical in one float64 vector: n, both cliff positions, then per block
        length, pose, velocities and restitution."""
        n = len(self.blocks)
        v = [float(n)]
        for k in range(2):
            v += list(self.p.getBasePositionAndOrientation(self.cliffs[k])[0])
        for i, body in enumerate(self.blocks):
            pos, quat = self.p.getBasePositionAndOrientation(body)
            lin, ang = self.p.getBaseVelocity(body)
            v += [self.lengths[i], *pos, *quat, *lin, *ang, self.restitution[i]]
        return np.asarray(v, dtype=np.float64)

    def set_state(self, state: np.ndarray, redraw_restitution: bool = False):
        scene, rest = scene_from_state(state, self.block_ids, self.marker_ids)
        self.load_scene(scene, redraw_restitution=False)
        if redraw_restitution:
            rest = list(self.rng.uniform(*RESTITUTION, len(rest)))
        self.restitution = list(rest)
        for i, body in enumerate(self.blocks):
            self.p.changeDynamics(body, -1, restitution=float(rest[i]))

    # -- acting --------------------------------------------------------------------------------
    def push(self, i: int, force):
        """The release push (docs/reference.md §7: a force held for one 1/240 s step): applied to block i
        for the next stepSimulation, scaled by PUSH_DT / dt so that the impulse, which is what
        moves the block, is the reference's whatever this profile's step (FAST's 1/120 s step
        would otherwise give it twice the reference's)."""
        body = self.blocks[i]
        pos = self.p.getBasePositionAndOrientation(body)[0]
        f = [float(c) * PUSH_DT / self.profile.dt for c in force]
        self.p.applyExternalForce(body, -1, f, pos, p.WORLD_FRAME)

    def teleport(self, i: int, pos, quat):
        self._set_parked(i, self.profile.park_static and at_slot(i, pos, quat))
        self.p.resetBasePositionAndOrientation(self.blocks[i], pos, quat)
        self.p.resetBaseVelocity(self.blocks[i], (0, 0, 0), (0, 0, 0))
        self.wake()

    def wake(self):
        """Wake sleeping blocks (TWIN): a teleport moves a body without a contact event, so
        what it now rests on, or no longer rests on, would not notice. (A velocity set in the
        same step as a wake-up is dropped by PyBullet: poses, not velocities, are what moves.)"""
        if self.profile.sleep_threshold is not None:
            for body in self.blocks:
                self.p.changeDynamics(body, -1, activationState=p.ACTIVATION_STATE_WAKE_UP)

    def step(self, n: int = 1):
        for _ in range(n):
            self.p.stepSimulation()

    def settle(self) -> int:
        """Run the profile's settle schedule; returns the number of substeps taken."""
        pr = self.profile
        self.step(pr.min_steps)
        count, calm = pr.min_steps, 0
        moving = [b for i, b in enumerate(self.blocks) if not self.parked[i]]
        while count < pr.max_steps:
            if self._at_rest(moving):
                calm += 1
                if calm >= pr.rest_checks:
                    break
            else:
                calm = 0
            n = min(pr.check_every, pr.max_steps - count)
            self.step(n)
            count += n
        return count

    def _at_rest(self, bodies) -> bool:
        pr = self.profile
        if pr.stacked_norm:
            s = sum(sum(x * x for x in self.p.getBaseVelocity(b)[0]) for b in bodies)
            return math.sqrt(s) <= pr.lin_eps
        for b in bodies:
            lin, ang = self.p.getBaseVelocity(b)
            if lin[0] ** 2 + lin[1] ** 2 + lin[2] ** 2 > pr.lin_eps ** 2:
                return False
            if pr.ang_eps is not None and ang[0] ** 2 + ang[1] ** 2 + ang[2] ** 2 > pr.ang_eps ** 2:
                return False
        return True

    # -- the success test (docs/reference.md §1.5) ------------------------------------------------------------
    def overlap(self, i: int, pos, quat) -> float:
        """How deep [m] block i would sink into another block or a cliff if it stood at (pos,
        quat); 0 when clear. Nothing moves: a probe shape of the block's size is queried."""
        key = round(self.lengths[i], 9)
        if key not in self._probes:
            self._probes[key] = self.p.createCollisionShape(p.GEOM_BOX, halfExtents=(BLOCK_HALF_W, key / 2, BLOCK_HALF_W))
        deepest = 0.0
        for b in [x for k, x in enumerate(self.blocks) if k != i] + list(self.cliffs):
            for c in self.p.getClosestPoints(bodyA=b, bodyB=-1, distance=0.0, collisionShapeB=self._probes[key],
                                             collisionShapePositionB=pos, collisionShapeOrientationB=quat):
                deepest = max(deepest, -c[8])
        return deepest

    def faces(self) -> tuple:
        """Inner faces of the cliffs along y (low, high)."""
        lo = self.p.getBasePositionAndOrientation(self.cliffs[0])[0][1] + self.cliff_half[0][1]
        hi = self.p.getBasePositionAndOrientation(self.cliffs[1])[0][1] - self.cliff_half[1][1]
        return lo, hi

    def ray_ys(self) -> np.ndarray:
        return skyline_ray_ys(*self.faces())

    def skyline(self, ys=None):
        """(heights, counts): ray hit heights across the valley (or at `ys`) and whether each
        ray hit a block above 0.24 m."""
        ys = self.ray_ys() if ys is None else ys
        hits = self.p.rayTestBatch([(CLIFF_X, y, 1.0) for y in ys], [(CLIFF_X, y, 0.0) for y in ys])
        block_set = set(self.blocks)
        heights = np.zeros(len(ys))
        counts = np.zeros(len(ys), dtype=bool)
        for k, h in enumerate(hits):
            if h[0] >= 0:
                heights[k] = h[3][2]
                counts[k] = h[0] in block_set and h[3][2] > RAY_HIT_MIN_Z
        return heights, counts

    def success(self) -> bool:
        return bool(self.skyline()[1].all())

    def holes_near_rays(self, margin: float, step: float = 0.0005) -> list:
        """[(low, high) y] of each hole in the deck that comes within `margin` of a ray of the
        success test while the ray itself still hits: what an estimate a few millimetres off
        would read as a missing deck."""
        out = []
        for y in self.ray_ys():
            ys = y + np.arange(-margin - 0.01, margin + 0.01 + step / 2, step)
            hit = self.skyline(ys)[1]
            mid = len(ys) // 2
            if not hit[mid]:
                continue                                 # the ray itself fails: no verdict to doubt
            near = np.abs(ys - y) <= margin + 1e-9
            for k in np.flatnonzero(near & ~hit):
                a = b = k                                # the run of misses around this one
                while a > 0 and not hit[a - 1]:
                    a -= 1
                while b < len(ys) - 1 and not hit[b + 1]:
                    b += 1
                hole = (round(float(ys[a]), 4), round(float(ys[b]), 4))
                if hole not in out:
                    out.append(hole)
        return out

    # -- robot ---------------------------------------------------------------------------------
    def set_arm(self, q):
        for j, v in zip(self.arm_joints, q):
            self.p.resetJointState(self.robot, j, float(v))

    def arm(self) -> list:
        return [self.p.getJointState(self.robot, j)[0] for j in self.arm_joints]

    # -- camera --------------------------------------------------------------------------------
    def render(self, cam: Camera = Camera()):
        """(rgb uint8 HxWx3, depth metres HxW) from a pinhole camera."""
        view = self.p.computeViewMatrix(cam.eye, cam.target, cam.up)
        proj = self.p.computeProjectionMatrixFOV(cam.fov_deg, cam.width / cam.height, cam.near, cam.far)
        _, _, rgba, zbuf, _ = self.p.getCameraImage(cam.width, cam.height, view, proj,
                                                    renderer=p.ER_TINY_RENDERER)
        rgb = np.asarray(rgba, np.uint8).reshape(cam.height, cam.width, 4)[..., :3]
        z = np.asarray(zbuf, np.float32).reshape(cam.height, cam.width)
        depth = cam.far * cam.near / (cam.far - (cam.far - cam.near) * z)
        return rgb, depth


class _Client:
    """Binds a physics client id to every pybullet call (several worlds per process)."""

    def __init__(self, cid):
        self._cid = cid

    def __getattr__(self, name):
        fn = getattr(p, name)

        def call(*a, **kw):
            return fn(*a, physicsClientId=self._cid, **kw)
        setattr(self, name, call)
        return call


def at_slot(i: int, pos, quat, tol: float = 1e-6) -> bool:
    sx, sy = SLOTS[i]
    return (abs(pos[0] - sx) < tol and abs(pos[1] - sy) < tol and abs(pos[2] - SLOT_Z) < tol
            and abs(abs(quat[3]) - 1.0) < tol)


def scene_from_state(state: np.ndarray, ids=None, markers=None):
    """Inverse of World.get_state: (Scene, restitution list)."""
    n = int(state[0])
    c = state[1:7]
    cliffs = [Cliff(0, tuple(c[:3]), marker_id=0), Cliff(1, tuple(c[3:6]), marker_id=1)]
    blocks, rest = [], []
    for i in range(n):
        s = state[7 + i * STATE_BLOCK: 7 + (i + 1) * STATE_BLOCK]
        bid = ids[i] if ids and i < len(ids) else i
        mid = markers[i] if markers and i < len(markers) else 10 + i
        blocks.append(Block(bid, float(s[0]), tuple(s[1:4]), tuple(s[4:8]), mid, tuple(s[8:11]), tuple(s[11:14])))
        rest.append(float(s[14]))
    return Scene(cliffs, blocks, source="state"), rest


def _block_colour(length):
    from cell.core.scene import L
    if abs(length - L) < 1e-6:
        return (0.85, 0.75, 0.55, 1)
    return (0.55, 0.75, 0.9, 1) if length < L else (0.9, 0.55, 0.5, 1)
