"""Scan viewpoints: where the eye-in-hand camera looks from, as arm configurations, and the
motions that take it there (planned like any pick-and-place: OMPL RRT-Connect, Ruckig, every
sample checked against the planning world and the fence).

The first scan of a build covers the whole table in four views (the camera 62 cm above the table
behind the slot rows, pitched ~30 degrees towards the cliffs: each view spans the slot rows and
the cliff tops, two per side of the valley). A later scan looks
at what changed: one view centred on the placed block along y, from the same height, which the
arm reaches from its retreat pose in one short move. A viewpoint the arm cannot reach, or reaches
only in collision, is refused here by name, before anything moves.
"""
from __future__ import annotations

import numpy as np

from cell.core.geometry import inv, look_at
from cell.planner.failures import Failure
from cell.planner.pick_place import PickPlacePlanner, PlanResult, Segment, _Fail

VIEW_EYE_X, VIEW_EYE_Z = 0.80, 0.62          # the camera: behind the slot rows, above the table
VIEW_TARGET_X = 1.15                         # it looks at the cliff line's near side


# the first scan's views: (eye y, target y). The outer views turn outwards for the ends of the
# blocks in the y = 0 / 1.2 slots; the y = 0 side sits 5 cm further in than its mirror image,
# where the arm reaches it with the camera's 7 cm mount offset on that side of the flange.
TABLE_VIEWS = ((0.12, -0.03), (0.36, 0.36), (0.84, 0.84), (1.13, 1.18))


def table_views() -> list:
    """(name, T_table_cam) of the first scan's viewpoints."""
    return [(f"table view {k}", look_at((VIEW_EYE_X, y, VIEW_EYE_Z), (VIEW_TARGET_X, ty, 0.0), up=(0, 1, 0)))
            for k, (y, ty) in enumerate(TABLE_VIEWS)]


def block_view(y: float) -> tuple:
    """(name, T_table_cam) of a viewpoint centred on y (a block just placed, and its neighbours)."""
    eye = float(np.clip(y, TABLE_VIEWS[0][0], TABLE_VIEWS[-1][0]))      # within the arm's reach
    target = float(np.clip(y, TABLE_VIEWS[0][1], TABLE_VIEWS[-1][1]))   # turned outwards at the ends
    return (f"view at y {y:.2f}", look_at((VIEW_EYE_X, eye, VIEW_EYE_Z), (VIEW_TARGET_X, target, 0.0), up=(0, 1, 0)))


def plan_view(planner: PickPlacePlanner, scene, T_table_cam, T_flange_cam, q_start=None,
              name: str = "view") -> PlanResult:
    """The arm's motion from q_start (default: the scene's joints) to the configuration that puts
    the camera at T_table_cam; a failed PlanResult (phase "view") names what stopped it."""
    q0 = np.asarray(q_start if q_start is not None else
                    (scene.joints if scene.joints is not None else planner.robot.home_q()), float)
    planner.checker.sync(scene)
    stats = {}
    T_flange = np.asarray(T_table_cam, float) @ inv(np.asarray(T_flange_cam, float))
    try:
        q = _free_ik(planner, T_flange, q0, name, T_flange_cam=T_flange_cam)
        traj = planner._phase("view", [q0, q], stats)
    except _Fail as f:
        return PlanResult(False, f.failure, "view", stats=stats, detail=f.detail)
    if not np.all(np.isfinite(traj.q)):
        return PlanResult(False, Failure.BAD_INSTRUCTION, "view", stats=stats, detail=f"{name}: non-finite path")
    stats["duration"] = traj.duration
    return PlanResult(True, None, None, [Segment(name, traj, None)], stats)


def arm_in_view(planner: PickPlacePlanner, q, T_flange_cam, half_fov=(0.52, 0.40), grid=(16, 12)) -> float:
    """The share of the camera's view the arm itself covers at q: a grid of rays through the
    field of view (half_fov: tangents, the D435 colour stream's rounded up) cast in the planning
    world, counting those whose first hit is the arm. The arm may hide the table from its own
    camera, as on the real cell."""
    from cell.core.xarm7 import camera_pose
    w = planner.robot.world
    planner.robot.set(q)
    T = camera_pose(q, T_flange_cam)
    o = T[:3, 3]
    us, vs = np.linspace(-half_fov[0], half_fov[0], grid[0]), np.linspace(-half_fov[1], half_fov[1], grid[1])
    ends = [(o + T[:3, :3] @ (np.array([u, v, 1.0]) * 1.5)).tolist() for u in us for v in vs]
    hits = w.p.rayTestBatch([o.tolist()] * len(ends), ends)
    return sum(h[0] == planner.robot.body for h in hits) / len(ends)


def _free_ik(planner: PickPlacePlanner, T_flange, q0, name: str, tries: int = 8, T_flange_cam=None):
    """A collision-free configuration for the flange pose: IK from the arm's joints first, then
    from other starts (a 7-joint arm has many). Of the first free ones, the one whose own links
    stay out of the camera's view (they would hide what it looks at), then the nearest to q0."""
    fail = None
    found, hit = [], []

    def free(q) -> bool:             # a colliding solution sends the IK on to its next start
        why = planner.checker.collision(q)
        if why is not None:
            hit.append(why)
        return why is None

    for k in range(tries):
        q = planner.robot.ik(T_flange, seeds=[q0] if k == 0 else [], restarts=16,
                             rng=np.random.default_rng([planner.seed, k]), accept=free)
        if q is not None:
            found.append(q)
            if len(found) >= 4:
                break
        elif hit:
            fail = _Fail("view", Failure.GOAL_IN_COLLISION, f"{name}: {hit[-1]}")
        else:
            fail = fail or _Fail("view", Failure.NO_IK, f"{name}: no IK")
    if found:
        occl = (lambda q: round(arm_in_view(planner, q, T_flange_cam), 2)) if T_flange_cam is not None else (lambda q: 0)
        return min(found, key=lambda q: (occl(q), float(np.abs(np.asarray(q) - q0).max())))
    raise fail
