"""The gate's checks on the samples themselves (MoveIt's ValidateSolution as the anchor): each
test corrupts one thing in a valid timed trajectory and expects the refusal by that rule's
name; a valid plan, through a TrajectoryMsg and back, passes every rule."""
import numpy as np
import pytest

from cell.core.messages import TrajectoryMsg
from cell.drivers.safety import SafetyGate, sample_derivatives, scale_time
from cell.drivers.xarm import segments_of
from cell.planner.pick_place import PlanResult, Segment
from cell.planner.robot import Limits, home_q
from cell.planner.service import plan_to_msg
from cell.planner.timing import Trajectory, time_path

MOVE = np.array([0.4, 0.2, 0, 0.2, 0, 0, 0])


@pytest.fixture(scope="module")
def gate():
    g = SafetyGate(yes=True, dry_run=False)          # no scene: the sample rules, limits and fence
    yield g
    g.close()


def _traj(dq=MOVE, start=None):
    q0 = home_q() if start is None else start
    return time_path(np.stack([q0, q0 + np.asarray(dq, float)]))


def _copy(tr):
    return Trajectory(tr.t.copy(), tr.q.copy(), tr.qd.copy(), tr.qdd.copy())


def _refused(res, rule):
    assert not res.ok and res.reason.startswith(f"{rule}: "), res.reason
    assert res.trajectory is None and rule in res.checks
    return res.reason


def test_a_valid_plan_through_a_message_passes(gate):
    q0 = home_q()
    fetch, transfer = _traj(MOVE, q0), _traj(-MOVE, q0 + MOVE)
    home = _traj(np.zeros(7) + [0, 0, 0, 0, 0.2, 0, 0], q0)
    segs = [Segment("fetch", fetch, None), Segment("close", None, "close"), Segment("transfer", transfer, None),
            Segment("release", None, "open"), Segment("home", home, None)]
    msg = plan_to_msg(PlanResult(True, segments=segs), step=0, planning_s=0.0)
    # no qd / qdd: the driver derives them, slice by slice (a multi-segment message repeats
    # the joint sample at each join)
    bare = TrajectoryMsg(t=list(fetch.t), q=fetch.q.tolist(), rate=100.0)
    bare_segments = TrajectoryMsg(t=msg.t, q=msg.q, rate=msg.rate, segments=msg.segments)
    for m in (msg, bare, bare_segments):
        played = segments_of(m, gate.limits)
        assert gate.check_segments(played).ok
        for seg in played:
            if seg.trajectory is not None:
                res = gate.check(seg.trajectory)
                assert res.ok, f"{seg.name}: {res.reason}"
                assert set(res.checks) == {"limits", "fence", "collision", "dry run", "operator"}


def test_declared_velocity_zero_with_moving_samples(gate):
    tr = _copy(_traj())
    tr.qd[:] = 0.0
    why = _refused(gate.check(tr), "derivatives")
    assert "declared velocity" in why


def test_declared_acceleration_zero_with_accelerating_samples(gate):
    tr = _copy(_traj())
    tr.qdd[:] = 0.0
    assert "declared acceleration" in _refused(gate.check(tr), "derivatives")


def test_t_not_increasing(gate):
    tr = _copy(_traj())
    k = len(tr) // 2
    tr.t[k + 1] = tr.t[k]
    assert "not strictly increasing" in _refused(gate.check(tr), "time")
    tr.t[k + 1] = tr.t[k] - 0.005
    assert "not strictly increasing" in _refused(gate.check(tr), "time")


def test_all_zero_t_is_one_reason_not_a_division_by_zero(gate):
    tr = _copy(_traj())
    tr.t[:] = 0.0
    with np.errstate(all="raise"):
        why = _refused(gate.check(tr), "time")
    assert "does not increase" in why and "no timing" in why
    with pytest.raises(ValueError, match="not increasing"):
        scale_time(tr, 0.5)


def test_t_not_starting_at_zero(gate):
    tr = _copy(_traj())
    tr.t += 0.5
    assert "not 0" in _refused(gate.check(tr), "time")


def test_an_interval_longer_than_a_control_period(gate):
    base = _traj()
    keep = np.ones(len(base), bool)
    keep[len(base) // 2] = False                     # one sample dropped: a 20 ms interval
    tr = Trajectory(base.t[keep], base.q[keep], base.qd[keep], base.qdd[keep])
    assert "longer than the control period" in _refused(gate.check(tr), "period")
    slow = SafetyGate(yes=True, dry_run=False, rate=50.0)   # at 50 Hz nothing else is wrong with it
    assert slow.check(tr).ok


def test_a_joint_step_above_vmax_dt():
    # a 1.5 vmax dt jump on a joint at rest; qd, qdd declared as the samples give them, and the
    # acceleration limit raised so that the jump (150 rad/s^2 as a second difference) breaks
    # nothing but the step rule (the central velocities around it stay at 0.75 vmax)
    limits = Limits(vel=1.0, acc=1000.0, jerk=1e5)
    tr = _copy(_traj())
    k = len(tr) // 2
    tr.q[k + 1:, 2] += 1.5 * 1.0 * 0.01
    tr.qd, tr.qdd = sample_derivatives(tr.t, tr.q)
    assert np.abs(tr.qd).max() <= 1.0
    g = SafetyGate(yes=True, dry_run=False, limits=limits)
    why = _refused(g.check(tr), "step")
    assert "joint 3" in why
    tr.q[k + 1:, 2] -= 0.5 * 0.01                     # a 1.0 vmax dt jump: within the limit
    tr.qd, tr.qdd = sample_derivatives(tr.t, tr.q)
    assert g.check(tr).ok


def test_a_nan_sample(gate):
    tr = _copy(_traj())
    tr.q[len(tr) // 3, 3] = np.nan
    assert "non-finite q" in _refused(gate.check(tr), "finite")


def test_a_gripper_close_outside_the_grasp(gate):
    q0 = home_q()
    fetch, transfer = _traj(MOVE, q0), _traj(-MOVE, q0 + MOVE)
    ok = [Segment("fetch", fetch, None), Segment("close", None, "close"), Segment("transfer", transfer, None),
          Segment("release", None, "open")]
    assert gate.check_segments(ok).ok
    bad = [Segment("fetch", fetch, None), Segment("close", None, "close"), Segment("transfer", transfer, "close"),
           Segment("release", None, "open")]
    res = gate.check_segments(bad)
    assert not res.ok and res.reason.startswith("gripper: segment 2 ('transfer')") and "'close'" in res.reason
    assert not gate.check_segments([Segment("home", None, "close")]).ok
    assert not gate.check_segments([Segment("close", None, "open")]).ok      # an open in the grasp
    for seg in bad:                                                         # the motions themselves are fine
        if seg.trajectory is not None:
            assert gate.check(seg.trajectory).ok
