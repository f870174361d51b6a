"""The arm's Cartesian tracking bound and the planner's padding are one number: the planning
world grows every link but the fingers (and the camera) by LINK_PAD, and the driver stops an arm
whose joint frames or TCP stray further than that from the planned sweep."""
import numpy as np
import pytest

from cell.core.scene import make_scene
from cell.core.xarm7 import cartesian_deviation
from cell.drivers.base import ErrorCode
from cell.drivers.xarm import CART_TRACK_TOL, TRACK_TOL, XArmDriver, XArmError
from cell.planner.motion import CollisionChecker
from cell.planner.robot import LINK_PAD, Robot, home_q
from cell.planner.timing import time_path
from cell.sim_twin.world import REFERENCE, World


def test_a_real_arm_is_planned_with_the_pad_and_the_twin_without():
    from cell.runtime.build import BuildOptions, _link_pad
    assert _link_pad(BuildOptions("", arm="xarm")) == LINK_PAD
    assert _link_pad(BuildOptions("")) == 0.0


def test_the_bound_is_the_padding():
    assert CART_TRACK_TOL == LINK_PAD > 0


@pytest.fixture(scope="module")
def worlds():
    padded = Robot(link_pad=LINK_PAD)            # what a real arm's plans are checked on
    true = Robot(world=World(None, REFERENCE, full=True))
    yield padded, true
    padded.world.close()
    true.world.close()


def _aabb(robot, link):
    robot.set(home_q())
    lo, hi = robot.p.getAABB(robot.body, robot.link[link])
    return np.subtract(hi, lo)


def test_links_are_grown_by_the_pad_and_the_fingers_are_not(worlds):
    padded, true = worlds
    for link in ("link3", "link5", "gripper_base"):
        grown = _aabb(padded, link) - _aabb(true, link)      # a tilted cylinder's box grows more
        assert np.all(grown > 2 * LINK_PAD - 5e-4) and np.all(grown < 4 * LINK_PAD), grown
    assert _aabb(padded, "left_finger") == pytest.approx(_aabb(true, "left_finger"), abs=1e-6)


def _beside_the_palm(checker, robot, gap, side=1):
    """A scene whose block 0 stands `gap` m beside the gripper's palm (true shapes) at home,
    along the palm's narrow side (the fingers open along the other); side -1: the far side from
    the camera's mount."""
    scene = make_scene([0.2, 0.2], gap=0.4)
    q = home_q()
    robot.set(q)
    lo, hi = np.array(robot.p.getAABB(robot.body, robot.link["gripper_base"]))
    axis = int(np.argmin((hi - lo)[:2]))
    centre = (lo + hi) / 2
    pos = centre.copy()
    pos[axis] = hi[axis] + 0.03 + gap if side > 0 else lo[axis] - 0.03 - gap
    scene.blocks[0].pos = tuple(pos)
    for _ in range(3):                 # the true distance, measured, set to `gap` along the axis
        checker.sync(scene)
        robot.set(q)
        d = min(c[8] for c in robot.p.getClosestPoints(robot.body, checker.w.blocks[0], 0.2))
        pos[axis] += side * (gap - d)
        scene.blocks[0].pos = tuple(pos)
    checker.sync(scene)
    robot.set(q)
    near = min(robot.p.getClosestPoints(robot.body, checker.w.blocks[0], 0.2), key=lambda c: c[8])
    assert near[8] == pytest.approx(gap, abs=2e-4) and near[3] == robot.link["gripper_base"]
    return scene, q


def test_a_block_within_the_pad_of_a_link_is_a_collision_and_one_beyond_it_is_not(worlds):
    padded, true = worlds
    ck_pad, ck_true = CollisionChecker(padded), CollisionChecker(true)
    near, q = _beside_the_palm(ck_true, true, LINK_PAD / 2)
    far, _ = _beside_the_palm(ck_true, true, 1.5 * LINK_PAD)
    ck_true.sync(near)
    assert ck_true.collision(q) is None            # the true shapes do not touch
    ck_pad.sync(near)
    assert ck_pad.collision(q) is not None
    ck_pad.sync(far)
    assert ck_pad.collision(q) is None


class FakeArmAPI:
    """The xArm SDK's joint read-back, and nothing else: the arm measured at `q`."""
    connected = True

    def __init__(self, q):
        self.q, self.states = list(q), []

    def get_servo_angle(self, is_radian=True):
        return 0, list(self.q)

    def set_state(self, state):
        self.states.append(state)
        return 0


def _driver_reading(offset):
    traj = time_path(np.stack([home_q(), home_q() + np.array([0.3, 0, 0, 0, 0, 0, 0])]))
    k = len(traj) // 2
    drv = XArmDriver("127.0.0.1")
    drv.api = FakeArmAPI(traj.q[k] + offset)
    drv._track_errs, drv._track_cart = [], []
    return drv, traj, k


def test_an_arm_off_its_sweep_by_more_than_the_bound_stops_though_its_joints_are_within_tolerance():
    # 0.012 rad on the base joint: within the joint tolerance, ~7 mm at the hand
    offset = np.array([0.012, 0, 0, 0, 0, 0, 0])
    assert offset.max() < TRACK_TOL
    drv, traj, k = _driver_reading(offset)
    window = traj.q[max(0, k - 15): k + 1]
    assert cartesian_deviation(traj.q[k] + offset, window) > CART_TRACK_TOL
    with pytest.raises(XArmError) as e:
        drv._track(traj, k)
    assert e.value.code == ErrorCode.TRACKING and "off its planned sweep" in str(e.value)
    assert drv.api.states == [4]                   # halted


def test_an_arm_within_the_bound_goes_on():
    drv, traj, k = _driver_reading(np.array([0.002, 0, 0, 0, 0, 0, 0]))
    drv._track(traj, k)
    assert drv.api.states == [] and 0 < drv._track_cart[0] < CART_TRACK_TOL


def test_the_gate_refuses_a_trajectory_that_only_the_padding_finds_in_collision(worlds):
    """A motion into home with a block half the pad beside the palm there: no true shape touches
    it at any sample (every other rule holds), the gate, which guards a real arm, refuses it by
    its collision rule; the block at 1.5 pads passes."""
    from cell.core.config import HandEyeConfig
    from cell.core.xarm7 import mount_matrix
    from cell.drivers.safety import SafetyGate
    _, true = worlds
    ck_true = CollisionChecker(true)
    ck_true.mount_camera(mount_matrix(HandEyeConfig()))
    near, q = _beside_the_palm(ck_true, true, LINK_PAD / 2, side=-1)
    far, _ = _beside_the_palm(ck_true, true, 1.5 * LINK_PAD, side=-1)
    traj = time_path(np.stack([q + np.array([0.15, 0, 0, 0, 0, 0, 0]), q]))
    ck_true.sync(near)
    assert all(ck_true.collision(s) is None for s in traj.q)
    gate = SafetyGate(yes=True)
    try:
        res = gate.check(traj, scene=near)
        assert not res.ok and res.reason.startswith("collision: "), res.reason
        assert gate.check(traj, scene=far).ok
    finally:
        gate.close()
