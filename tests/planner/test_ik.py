"""Robot model: IK deterministic under a seed and consistent with the DH forward kinematics."""
import math

import numpy as np
import pytest

from cell.core.xarm7 import JOINT_LIMITS
from cell.planner.frames import pose_error, rot, trans
from cell.planner.robot import HOME_FLANGE, IK_ANG_TOL, IK_POS_TOL, Limits, Robot


@pytest.fixture(scope="module")
def robot():
    r = Robot(seed=3)
    yield r
    r.world.close()


def _targets(robot, n=12, seed=0):
    rng = np.random.default_rng(seed)
    return [robot.fk(rng.uniform(JOINT_LIMITS[0] * 0.6, JOINT_LIMITS[1] * 0.6)) for _ in range(n)]


def test_ik_is_fk_consistent(robot):
    solved = 0
    for T in _targets(robot):
        q = robot.ik(T, restarts=16)
        if q is None:
            continue
        solved += 1
        dp, da = pose_error(robot.fk(q), T)
        assert dp < IK_POS_TOL and da < IK_ANG_TOL
        assert robot.within_limits(q)
        robot.set(q)   # PyBullet's link7 frame is the DH flange
        s = robot.p.getLinkState(robot.body, robot.flange, computeForwardKinematics=True)
        np.testing.assert_allclose(s[4], robot.fk(q)[:3, 3], atol=1e-5)
    assert solved >= 10


def test_ik_deterministic_under_a_seed(robot):
    other = Robot(seed=3)
    try:
        for T in _targets(robot, 6, seed=1):
            a = robot.ik(T, restarts=8)
            b = robot.ik(T, restarts=8)          # call history does not matter
            c = other.ik(T, restarts=8)          # nor the instance
            assert (a is None) == (b is None) == (c is None)
            if a is not None:
                assert np.array_equal(a, b) and np.array_equal(a, c)
    finally:
        other.world.close()


def test_unreachable_pose_is_rejected_fast(robot):
    far = trans(2.5, 0.6, 0.3) @ rot("x", math.pi)
    assert not robot.reachable(far)
    assert robot.ik(far) is None


def test_reach_test_never_rejects_a_reachable_pose(robot):
    rng = np.random.default_rng(2)
    for q in rng.uniform(JOINT_LIMITS[0], JOINT_LIMITS[1], (500, 7)):
        assert robot.reachable(robot.fk(q))


def test_home_is_top_down_at_the_reference_point(robot):
    q = robot.home_q()
    T = robot.fk(q)
    np.testing.assert_allclose(T[:3, 3], HOME_FLANGE, atol=2e-3)
    assert T[2, 2] < -0.999                      # flange z points down
    from cell.planner.motion import CollisionChecker
    assert CollisionChecker(robot).valid(q)
    assert T[2, 3] - 0.18 > 0.3                  # the finger tips are well above the table


def test_limits_defaults_are_conservative():
    lim = Limits()
    assert np.all(lim.max_vel <= math.pi) and np.all(lim.max_vel > 0)
    assert lim.max_acc.shape == (7,) and lim.max_jerk.shape == (7,)
    assert np.array_equal(lim.lower, JOINT_LIMITS[0])


def test_a_refused_solution_sends_the_search_to_another_branch(robot):
    """accept(q) False (a branch in collision) -> the next start: the answer is another
    solution of the same pose, or None when every one is refused."""
    moved = 0
    for T in _targets(robot, 8, seed=2):
        first = robot.ik(T, restarts=16)
        if first is None:
            continue
        asked = []

        def not_first(q, first=first):
            asked.append(q)
            return np.linalg.norm(q - first) > 0.3
        other = robot.ik(T, restarts=16, accept=not_first)
        assert asked and np.allclose(asked[0], first)
        if other is not None:
            moved += 1
            dp, da = pose_error(robot.fk(other), T)
            assert dp < IK_POS_TOL and da < IK_ANG_TOL and np.linalg.norm(other - first) > 0.3
        assert robot.ik(T, restarts=4, accept=lambda q: False) is None
    assert moved >= 3
