"""Collision checking (arm, held block, self) and joint-space paths."""
import numpy as np
import pytest

from cell.core.xarm7 import JOINT_LIMITS
from cell.planner.failures import Failure, PlanFailure
from cell.planner.frames import pose
from cell.planner.grasps import SYMMETRIES, feasible_grasps


def test_checker_sees_table_self_and_held_block(planner, simple_scene):
    ck, robot = planner.checker, planner.robot
    ck.sync(simple_scene)
    home = robot.home_q()
    assert ck.collision(home) is None
    into_table = home.copy()
    into_table[1], into_table[3] = 1.6, 0.9
    assert ck.collision(into_table) is not None
    folded = np.zeros(7)
    folded[3], folded[5] = 0.0, 3.0                  # wrist folded back onto the forearm
    hit = ck.collision(folded)
    assert hit is not None
    # a block held 0.6 m below the flange goes through the table at home
    ck.attach(0, np.eye(4) @ pose((0, 0, 0.6)))
    try:
        assert "held block" in (ck.collision(home) or "")
    finally:
        ck.sync(simple_scene)
    assert ck.collision(home) is None


def test_symmetries_map_the_block_onto_itself():
    half = np.array([0.025, 0.1, 0.025])
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half
    for S in SYMMETRIES:
        moved = corners @ S[:3, :3].T
        assert all(np.min(np.linalg.norm(corners - m, axis=1)) < 1e-9 for m in moved)


def test_grasps_of_a_block_on_the_table_are_top_down_and_sorted(planner, simple_scene):
    ck, robot = planner.checker, planner.robot
    ck.sync(simple_scene)
    b = simple_scene.blocks[0]
    T_block = pose(b.pos, b.quat)
    grasps = feasible_grasps(robot, ck, T_block, robot.home_q())
    assert {g.name for g in grasps} <= {"0", "0-flip"} and grasps
    assert [g.cost for g in grasps] == sorted(g.cost for g in grasps)
    for g in grasps:
        assert g.grasp[2, 2] < -0.999                                 # approach straight down
        T = robot.fk(g.q_grasp) @ g.block_in_hand                     # the block where it lies
        np.testing.assert_allclose(T[:3, 3], b.pos, atol=2e-3)
        d = robot.fk(g.q_pre)[:3, 3] - robot.fk(g.q_grasp)[:3, 3]
        np.testing.assert_allclose(d, [0, 0, 0.032], atol=3e-3)       # 0.192 - 0.16 back along the approach


def test_straight_line_first_then_rrt(planner, simple_scene):
    ck, mp, robot = planner.checker, planner.motion, planner.robot
    ck.sync(simple_scene)
    home = robot.home_q()
    near = home + np.array([0.3, 0, 0, 0, 0, 0, 0.3])
    r = mp.plan(home, near)
    assert r.method == "straight" and len(r.path) == 2
    # over the cliff: home -> a pose on the far side of cliff 0 needs to go around or over
    rng = np.random.default_rng(0)
    goal = None
    for q in rng.uniform(JOINT_LIMITS[0] * 0.5, JOINT_LIMITS[1] * 0.5, (2000, 7)):
        if ck.valid(q) and not mp.motion_valid(home, q):
            goal = q
            break
    assert goal is not None
    r = mp.plan(home, goal)
    assert r.method == "rrt"
    for a, b in zip(r.path[:-1], r.path[1:]):
        assert mp.motion_valid(a, b)
    np.testing.assert_allclose(r.path[0], home)
    np.testing.assert_allclose(r.path[-1], goal)


def test_named_failures_for_start_and_goal(planner, simple_scene):
    ck, mp, robot = planner.checker, planner.motion, planner.robot
    ck.sync(simple_scene)
    home = robot.home_q()
    bad = home.copy()
    bad[1], bad[3] = 1.6, 0.9
    with pytest.raises(PlanFailure) as e:
        mp.plan(bad, home)
    assert e.value.failure == Failure.START_IN_COLLISION
    with pytest.raises(PlanFailure) as e:
        mp.plan(home, bad)
    assert e.value.failure == Failure.GOAL_IN_COLLISION


def test_fence_check_uses_the_same_tcp_as_the_robot_model(planner, simple_scene):
    """The fence is checked on PyBullet's forward kinematics; it must be the robot model's TCP,
    and a configuration whose TCP leaves the fence is refused, one wholly inside it is not."""
    ck, robot = planner.checker, planner.robot
    ck.sync(simple_scene)
    rng = np.random.default_rng(3)
    for _ in range(50):
        q = robot.limits.lower + rng.random(7) * (robot.limits.upper - robot.limits.lower)
        ck.collision(q)
        assert np.allclose(ck.tcp_position(), robot.tcp_pose(q)[:3, 3], atol=1e-5)
    home = robot.home_q()
    tcp = robot.tcp_pose(home)[:3, 3]
    old = ck.fence
    try:
        ck.collision(home)                    # a fence just around the whole arm (every link is fenced)
        boxes = [robot.p.getAABB(robot.body, link) for link in ck.links if link >= 0]
        if ck.camera is not None:
            boxes.append(robot.p.getAABB(ck.camera))
        lo = np.minimum(np.min([b[0] for b in boxes], axis=0), tcp) - 0.01
        hi = np.maximum(np.max([b[1] for b in boxes], axis=0), tcp) + 0.01
        ck.fence = (lo, hi)
        assert ck.collision(home) is None
        ck.fence = (tcp + 0.01, tcp + 0.5)
        assert (ck.collision(home) or "").startswith("fence")
    finally:
        ck.fence = old
