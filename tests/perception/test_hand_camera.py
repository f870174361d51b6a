"""The camera on the arm's hand: its pose from FK(measured joints) · mount, and what a scan keeps
of a block whose marker it cannot see."""
import math

import numpy as np
import pytest

from cell.core.config import HandEyeConfig
from cell.core.geometry import inv
from cell.core.tasks import task_from_seed
from cell.core.xarm7 import camera_pose, mount_matrix
from cell.perception import PerceptionConfig
from cell.perception.blocks import scan_detailed
from cell.perception.camera import D435_COLOUR, Frame
from cell.perception.config import PerceptionError
from cell.perception.markers import make_detector, observe
from cell.planner.service import MotionPlanner
from cell.planner.viewpoints import block_view, plan_view, table_views
from cell.sim_twin.camera import Noise, TwinCamera
from cell.sim_twin.world import TWIN, World

MOUNT = mount_matrix(HandEyeConfig())


@pytest.fixture(scope="module")
def cell():
    scene = task_from_seed(4)
    world = World(scene, TWIN, full=True, seed=0)
    cam = TwinCamera(world, D435_COLOUR, noise=Noise.none(), seed=0)
    planner = MotionPlanner(seed=0).planner
    yield scene, world, cam, planner
    cam.close()
    world.close()


def view_q(planner, scene, T):
    r = plan_view(planner, scene, T, MOUNT)
    assert r.ok, r.detail
    return r.segments[0].trajectory.q[-1]


def test_the_camera_pose_from_fk_and_the_mount_sees_each_marker_where_the_twin_put_it(cell):
    """The arm stands at a scan viewpoint; the twin renders its hand camera there, arm in the
    picture. Each marker found, taken to the table frame with FK(joints) · mount, lies within
    2 mm of the twin's own marker pose; with the mount rotated 2 degrees it does not."""
    scene, world, cam, planner = cell
    q = view_q(planner, scene, table_views()[1][1])
    world.set_arm(q)
    T = camera_pose(world.arm(), MOUNT)                  # the joints read back, not the commanded
    rgb, depth = cam.render(T, hide_arm=False)
    cfg = PerceptionConfig()
    obs = observe(Frame(rgb, depth, D435_COLOUR), make_detector(cfg), cfg)
    truth = dict(cam.markers())
    assert len(obs) >= 2
    for o in obs:
        assert np.linalg.norm((T @ o.T_cam_marker)[:3, 3] - truth[o.marker_id][:3, 3]) < 0.002
    off = MOUNT.copy()
    c, s = math.cos(math.radians(2)), math.sin(math.radians(2))
    off[:3, :3] = off[:3, :3] @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    T_off = camera_pose(world.arm(), off)
    worst = max(np.linalg.norm((T_off @ o.T_cam_marker)[:3, 3] - truth[o.marker_id][:3, 3]) for o in obs)
    assert worst > 0.005


def test_the_arm_in_the_picture_hides_what_it_covers(cell):
    """hide_arm=False draws the arm and gripper: a view of the arm's own flange from a camera
    behind it shows the arm (depth nearer than the table), hide_arm=True does not."""
    scene, world, cam, planner = cell
    world.set_arm(planner.robot.home_q())
    flange = planner.robot.fk(world.arm())[:3, 3]
    from cell.core.geometry import look_at
    T = look_at(flange + np.array([0.0, -0.5, 0.3]), flange, up=(0, 0, 1))
    _, d_arm = cam.render(T, hide_arm=False)
    _, d_none = cam.render(T, hide_arm=True)
    c = d_arm[230:250, 310:330]
    assert np.median(c) < np.median(d_none[230:250, 310:330]) - 0.1


def _shots(world, cam, planner, scene, views):
    out = []
    for name, T_view in views:
        q = view_q(planner, scene, T_view)
        world.set_arm(q)
        T = camera_pose(world.arm(), MOUNT)
        rgb, depth = cam.render(T, hide_arm=False)
        out.append((Frame(rgb, depth, D435_COLOUR), T))
    return out


def test_a_hidden_marker_keeps_its_block_where_depth_agrees_and_fails_where_it_does_not(cell):
    """A block whose marker is covered keeps its expected pose when the depth along the rays into
    it stops at it (kept, confidence below a seen block's); expected 12 cm off, the rays go on
    past where it should be and the scan names it instead of accepting it."""
    scene, world, cam, planner = cell
    truth = world.read_scene()
    first = scan_detailed(_shots(world, cam, planner, truth, table_views()), PerceptionConfig(median_frames=1)).scene
    b = truth.blocks[2]
    cam.cover(b.marker_id)
    try:
        shots = _shots(world, cam, planner, truth, [block_view(b.pos[1])])
        res = scan_detailed(shots, PerceptionConfig(median_frames=1), prior=first).scene
        kept = res.meta["blocks"][str(b.id)]
        assert "depth agrees" in kept["kept"] and res.meta["confidence"][str(b.id)] < 0.9
        est = next(x for x in res.blocks if x.id == b.id)
        assert np.linalg.norm(np.subtract(est.pos, b.pos)) < 0.005
        wrong = type(first).from_dict(first.to_dict())
        moved = next(x for x in wrong.blocks if x.id == b.id)
        moved.pos = (moved.pos[0] + 0.12, moved.pos[1], moved.pos[2])
        with pytest.raises(PerceptionError, match=f"marker {b.marker_id} .*hidden, and depth disagrees"):
            scan_detailed(shots, PerceptionConfig(median_frames=1), prior=wrong)
    finally:
        cam.cover(b.marker_id, False)


def test_an_unreachable_viewpoint_is_refused_at_planning_time_by_name(cell):
    scene, world, cam, planner = cell
    from cell.core.geometry import look_at
    far = look_at((0.2, -0.6, 0.62), (0.0, -0.8, 0.0), up=(0, 1, 0))     # out of the arm's reach
    r = plan_view(planner, scene, far, MOUNT, name="a view behind the arm")
    assert not r.ok and r.phase == "view" and "a view behind the arm" in r.detail
    assert np.allclose(inv(inv(MOUNT)), MOUNT)


def test_a_marker_seen_too_poorly_to_design_from_is_kept_where_depth_agrees(cell, monkeypatch):
    """A block whose marker one view sees with its corners 2.2 px off (confidence below the
    threshold from that alone) keeps its expected pose where depth agrees, as a hidden one does;
    expected 12 cm off, the poor detection stands (and its confidence says so)."""
    import dataclasses

    import cell.perception.blocks as blocks
    scene, world, cam, planner = cell
    world.set_arm(planner.robot.home_q())              # however the tests before left it
    truth = world.read_scene()
    first = scan_detailed(_shots(world, cam, planner, truth, table_views()), PerceptionConfig(median_frames=1)).scene
    b = truth.blocks[2]
    real = blocks.observe

    def blurred(frame, detector, cfg):
        return [dataclasses.replace(o, reproj_px=2.2) if o.marker_id == b.marker_id else o
                for o in real(frame, detector, cfg)]
    monkeypatch.setattr(blocks, "observe", blurred)
    shots = _shots(world, cam, planner, truth, [block_view(b.pos[1])])
    res = scan_detailed(shots, PerceptionConfig(median_frames=1), prior=first).scene
    kept = res.meta["blocks"][str(b.id)]
    assert "seen too poorly (reprojection 2.20 px)" in kept["kept"] and "depth agrees" in kept["kept"]
    assert res.meta["confidence"][str(b.id)] >= blocks.DEFAULT_THRESHOLD
    wrong = type(first).from_dict(first.to_dict())
    moved = next(x for x in wrong.blocks if x.id == b.id)
    moved.pos = (moved.pos[0] + 0.12, moved.pos[1], moved.pos[2])
    res = scan_detailed(shots, PerceptionConfig(median_frames=1), prior=wrong).scene
    assert "kept" not in res.meta["blocks"][str(b.id)]
    assert res.meta["confidence"][str(b.id)] < blocks.DEFAULT_THRESHOLD


def test_a_blocks_length_is_the_mean_of_its_clean_footprints_over_scans(cell):
    """A block's length does not change: a later scan that measures its footprint cleanly joins
    the reading to the earlier ones' mean (the height map quantises one reading to ~1 mm)."""
    scene, world, cam, planner = cell
    truth = world.read_scene()
    cfg = PerceptionConfig(median_frames=1)
    first = scan_detailed(_shots(world, cam, planner, truth, table_views()), cfg).scene
    again = _shots(world, cam, planner, truth, table_views()[1:3])
    joined = scan_detailed(again, cfg, prior=first).scene
    b = truth.blocks[2]
    one, both = (next(x for x in s.blocks if x.id == b.id) for s in (first, joined))
    fp = joined.meta["blocks"][str(b.id)]["footprint"]
    assert fp["agrees"] and not fp["truncated"]
    assert first.meta["length_n"][str(b.marker_id)] == 1
    assert joined.meta["length_n"][str(b.marker_id)] == 2
    assert both.length == pytest.approx((one.length + fp["length"]) / 2, abs=1e-4)   # the detail is rounded
