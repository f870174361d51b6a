"""The safety gate before hardware motion: refuses a trajectory outside the fence, one over the
velocity limit, one that collides, one the twin cannot follow, and one the operator does not
confirm; a good one comes back slowed to the configured speed. With the gate in the driver a
refused trajectory sends nothing to the controller."""
import dataclasses

import numpy as np
import pytest

from cell.core.scene import make_scene
from cell.drivers.base import DriverError, ErrorCode
from cell.drivers.safety import SafetyGate, scale_time, tcp_positions
from cell.drivers.twin import TwinArm
from cell.emulator.testing import emulator  # noqa: F401  (fixture)
from cell.planner.robot import Limits, home_q
from cell.planner.timing import limit_violation, time_path


@pytest.fixture(scope="module")
def home():
    return home_q()


@pytest.fixture
def scene():
    return make_scene([0.2, 0.2, 0.2], gap=0.6)


def _path(home, dq):
    return time_path(np.stack([home, home + np.asarray(dq, float)]))


SWING = [1.5, 0, 0, 0, 0, 0, 0]           # J1: the TCP sweeps from (1.00, 0.30) to (1.12, 0.88), z 0.43


def test_accepts_a_good_trajectory_slowed_to_the_configured_speed(home, scene):
    gate = SafetyGate(yes=True, scene=scene)
    traj = _path(home, SWING)
    res = gate.check(traj, current_q=home)
    assert res.ok, res.reason
    assert res.checks == {"limits": "ok", "start": "ok", "fence": "ok", "collision": "ok", "dry run": "ok",
                          "operator": "yes"}
    slow = res.trajectory
    assert slow.duration == pytest.approx(traj.duration / 0.3, abs=0.011)
    assert np.allclose(np.diff(slow.t[:-1]), 0.01)                   # still 100 Hz
    assert np.abs(slow.qd).max() == pytest.approx(0.3 * np.abs(traj.qd).max(), rel=0.02)
    assert limit_violation(slow, Limits(vel=0.3 * 1.001, acc=0.09 * 2.001)) is None
    np.testing.assert_allclose(slow.q[-1], traj.q[-1])
    gate.close()


def test_refuses_a_trajectory_outside_the_fence(home, scene):
    gate = SafetyGate(yes=True, scene=scene)
    traj = _path(home, [-2.0, 0, 0, 0, 0, 0, 0])                    # the TCP swings behind the base
    assert tcp_positions(traj.q)[:, 0].min() < 0.40
    res = gate.check(traj)
    assert not res.ok and res.reason.startswith("fence: the TCP leaves the fence") and "x below 0.40" in res.reason
    assert res.trajectory is None


def test_refuses_a_trajectory_whose_elbow_leaves_the_fence_with_the_tcp_inside(home, scene):
    """Every link is fenced, not only the TCP: a ceiling below the highest link at home, above
    the TCP and the camera all along the path, is refused naming the link."""
    import copy

    from cell.core.config import load_config
    from cell.core.xarm7 import mount_matrix
    from cell.drivers.safety import camera_positions
    from cell.planner.motion import CollisionChecker
    from cell.planner.robot import Robot
    traj = _path(home, SWING)
    cfg = copy.deepcopy(load_config())
    top = max(tcp_positions(traj.q)[:, 2].max(), camera_positions(traj.q, mount_matrix(cfg.camera.hand_eye))[:, 2].max())
    robot = Robot()
    ck = CollisionChecker(robot)
    ck.collision(home)
    link_top = max(robot.p.getAABB(robot.body, link)[1][2] for link in ck.links if link >= 0)
    robot.world.close()
    assert link_top > top + 0.05
    cfg.fence.max = [cfg.fence.max[0], cfg.fence.max[1], top + 0.02]
    gate = SafetyGate(cfg, yes=True, scene=scene)
    res = gate.check(traj)
    assert not res.ok and res.reason.startswith("fence: link") and "above" in res.reason, res.reason
    gate.close()


def test_refuses_a_trajectory_over_the_velocity_limit(home, scene):
    traj = _path(home, SWING)
    traj.qd[len(traj) // 2, 0] = 2.5
    res = SafetyGate(yes=True, scene=scene).check(traj)
    assert not res.ok and res.reason.startswith("limits: velocity limit broken") and "joint 1" in res.reason


def test_refuses_a_trajectory_that_collides(home, scene):
    gate = SafetyGate(yes=True, scene=scene)
    traj = _path(home, SWING)
    mid = tcp_positions(traj.q[[len(traj) // 2]])[0]
    scene.blocks[0] = dataclasses.replace(scene.blocks[0], pos=tuple(mid))   # a block in the way
    res = gate.check(traj)
    assert not res.ok and res.reason.startswith("collision: collision at t=")
    self_hit = gate.check(_path(home, [0, 0, 0, -1.6, 0, 0, 0]))    # the hand folds into the arm
    assert not self_hit.ok and "self" in self_hit.reason
    gate.close()


def test_dry_run_on_the_live_twin_leaves_it_as_it_was(home, scene):
    twin = TwinArm(scene=scene, home=home)
    twin.connect()
    gate = SafetyGate(yes=True, twin=twin)
    before = twin.state_vector()
    assert gate.check(_path(home, SWING)).ok
    np.testing.assert_allclose(twin.state_vector(), before)          # snapshot restored
    elsewhere = _path(home + 0.1, SWING)                             # the twin is not where this starts
    res = gate.check(elsewhere)
    assert not res.ok and res.reason.startswith("dry run: the twin refused") and "BAD_TRAJECTORY" in res.reason
    twin.close()
    gate.close()


def test_operator_confirmation(home, scene):
    answers = iter(["no", "yes"])
    asked = []

    def ask(prompt):
        asked.append(prompt)
        return next(answers)
    gate = SafetyGate(scene=scene, input_fn=ask, output=open("/dev/null", "w"), dry_run=False)
    traj = _path(home, SWING)
    res = gate.check(traj)
    assert not res.ok and res.reason == "operator: not confirmed (answer 'no')"
    assert gate.check(traj).ok and gate.check(traj).ok                # confirmed once per gate
    assert len(asked) == 2

    def closed(prompt):
        raise EOFError
    res = SafetyGate(scene=scene, input_fn=closed, output=open("/dev/null", "w"), dry_run=False).check(traj)
    assert not res.ok and "pass --yes" in res.reason


def test_scale_time_keeps_the_path():
    q0 = np.zeros(7)
    traj = time_path(np.stack([q0, q0 + 0.5]))
    slow = scale_time(traj, 0.5)
    assert slow.duration == pytest.approx(2 * traj.duration, abs=0.011)
    k = len(slow) // 2
    q, _ = traj.at(slow.t[k] * 0.5)
    np.testing.assert_allclose(slow.q[k], q, atol=1e-9)
    with pytest.raises(ValueError):
        scale_time(traj, 0)


def test_driver_with_the_gate_sends_nothing_it_refuses(emulator, home, scene):
    from cell.drivers.xarm import XArmDriver
    emu = emulator(home=home)
    gate = SafetyGate(yes=True, scene=scene)
    d = XArmDriver(emu.host, gate=gate)
    d.connect()
    try:
        with pytest.raises(DriverError) as e:
            d.execute(_path(home, [-2.0, 0, 0, 0, 0, 0, 0]))
        assert e.value.code == ErrorCode.BAD_TRAJECTORY and str(e.value).startswith("BAD_TRAJECTORY: safety gate: fence")
        assert emu.recording.commands["MOVE_SERVOJ"] == 0
        traj = _path(home, [0.3, 0, 0, 0, 0, 0, 0])
        d.execute(traj)                                              # passes the gate, runs at 30 %
        (stream,) = emu.recording.summary()["streams"]
        # scaled to 30 %: the trajectory is re-timed, so it holds ~1/0.3 as many samples
        # (counted, not timed: wall-clock rates on a shared host are noise)
        assert stream["samples"] == pytest.approx(len(traj) / 0.3, rel=0.05)
        np.testing.assert_allclose(d.state().joints, traj.q[-1], atol=0.01)
    finally:
        d.close()
        gate.close()
