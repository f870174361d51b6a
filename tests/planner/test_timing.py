"""Ruckig timing respects the limits at every sample; a bad sample gets the trajectory rejected."""
import numpy as np
import pytest

from cell.planner.failures import Failure, PlanFailure
from cell.planner.robot import Limits
from cell.planner.timing import Trajectory, limit_violation, time_path, validate


def _path(seed=0, n=4):
    rng = np.random.default_rng(seed)
    lim = Limits()
    return rng.uniform(lim.lower * 0.3, lim.upper * 0.3, (n, 7))


@pytest.mark.parametrize("limits", [Limits(), Limits(vel=0.5, acc=1.0, jerk=5.0),
                                    Limits(vel=(1.0, 0.8, 1.0, 0.8, 1.2, 1.2, 1.5), acc=3.0, jerk=20.0)])
@pytest.mark.parametrize("rate", [100.0, 250.0])
def test_ruckig_respects_limits_at_every_sample(limits, rate):
    for seed in range(3):
        path = _path(seed)
        traj = time_path(path, limits, rate)
        assert limit_violation(traj, limits) is None
        assert np.all(np.abs(traj.qd) <= limits.max_vel * (1 + 1e-6) + 1e-9)
        assert np.all(np.abs(traj.qdd) <= limits.max_acc * (1 + 1e-6) + 1e-9)
        jerk = np.diff(traj.qdd[:-1], axis=0) * rate         # finite differences (last step may be short)
        assert np.all(np.abs(jerk) <= limits.max_jerk * 1.05 + 1e-6)
        np.testing.assert_allclose(traj.q[0], path[0], atol=1e-9)
        np.testing.assert_allclose(traj.q[-1], path[-1], atol=1e-9)
        assert np.allclose(traj.qd[[0, -1]], 0, atol=1e-9)
        dt = np.diff(traj.t)
        assert np.all(dt <= 1 / rate + 1e-9) and np.all(dt > 0)


def test_segments_stay_on_the_straight_line():
    path = _path(4, 2)
    traj = time_path(path)
    u = (path[1] - path[0]) / np.linalg.norm(path[1] - path[0])
    d = traj.q - path[0]
    assert np.max(np.abs(d - np.outer(d @ u, u))) < 1e-9      # phase synchronisation


@pytest.mark.parametrize("field,joint,value", [("qd", 2, 5.0), ("qdd", 5, -50.0), ("q", 3, 10.0)])
def test_one_bad_sample_rejects_the_trajectory(field, joint, value):
    traj = time_path(_path(1))
    validate(traj)                                   # fine as Ruckig made it
    k = len(traj) // 2
    getattr(traj, field)[k, joint] = value
    with pytest.raises(PlanFailure) as e:
        validate(traj)
    assert e.value.failure == Failure.TIMING_FAILED


def test_one_colliding_sample_rejects_the_trajectory(planner, simple_scene):
    ck = planner.checker
    ck.sync(simple_scene)
    home = planner.robot.home_q()
    traj = time_path(np.stack([home, home + 0.2]), planner.limits)
    validate(traj, planner.limits, ck)               # free
    bad = home.copy()
    bad[1], bad[3] = 1.6, 0.9                        # shoulder forward, elbow open: the hand in the table
    assert not ck.valid(bad)
    traj.q[len(traj) // 2] = bad
    with pytest.raises(PlanFailure) as e:
        validate(traj, planner.limits, ck)
    assert e.value.failure == Failure.TIMING_FAILED and "collision" in e.value.detail


def test_concat_and_interpolation():
    a = time_path(_path(2, 2))
    b = time_path(np.stack([a.q[-1], a.q[-1] + 0.1]))
    c = Trajectory.concat([a, b])
    assert abs(c.duration - a.duration - b.duration) < 1e-9
    q, qd = c.at(a.duration)
    np.testing.assert_allclose(q, a.q[-1], atol=1e-9)
