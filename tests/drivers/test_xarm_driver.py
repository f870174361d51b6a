"""XArmDriver through the real xarm-python-sdk against the emulated controller: a trajectory
arrives in radians at the trajectory's rate within the limits; every injected fault (a
controller error, a warning, a dropped connection, a stall) ends with the arm stopped and one
clear XArmError line; nothing listening fails within 10 s; nothing is ever resumed."""
import ast
import socket
import time

import numpy as np
import pytest

from cell.core.config import load_config
from cell.drivers.base import DriverError, ErrorCode, WarningCode
from cell.drivers.xarm import TCP_OFFSET_MM, XArmDriver, XArmError, payload_for
from cell.emulator import parse_fault
from cell.emulator.testing import emulator, free_loopback  # noqa: F401  (fixtures)
from cell.planner.robot import Limits
from cell.planner.timing import time_path

MOVE = np.array([0.25, -0.15, 0.1, 0.2, 0.0, -0.2, 0.3])


@pytest.fixture
def rig(emulator):
    """(driver, emulator): a connected driver with the default cell config."""
    made = []

    def make(**emu_kw):
        emu = emulator(**emu_kw)
        d = XArmDriver(emu.host, fence=load_config().fence, collision_sensitivity=4)   # above the 3 found
        d.connect()
        made.append(d)
        return d, emu
    yield make
    for d in made:
        d.close()


def _move(d, scale=1.0, limits=Limits()):
    q = d.state().joints
    return time_path(np.stack([q, q + MOVE * scale]), limits)


def _stopped(emu, within=0.6):
    """The twin arm has (come to) a stop."""
    t_end = time.monotonic() + within
    while time.monotonic() < t_end:
        if np.max(np.abs(emu.controller.joints()[1])) < 0.02:
            return True
        time.sleep(0.02)
    return False


def _one_line(e):
    text = str(e)
    assert "\n" not in text and len(text) < 400, text
    return text


def test_trajectory_arrives_in_radians_at_its_rate_within_the_limits(rig):
    d, emu = rig()
    traj = _move(d)
    d.execute(traj)
    np.testing.assert_allclose(d.state().joints, traj.q[-1], atol=0.01)
    s = emu.recording.summary()
    assert s["units"] == "rad" and not s["violations"] and not s["unknown"], s
    (stream,) = s["streams"]
    assert stream["samples"] == len(traj)
    sent = np.array([q for _, q in emu.recording.servo])
    np.testing.assert_allclose(sent, traj.q, atol=2e-6)             # every sample, as planned, in rad (float32)
    assert 9.0 < stream["interval_ms"]["median"] < 11.0             # 100 Hz, the trajectory's rate
    assert stream["max_joint_speed_50ms"] < np.pi                   # within the arm's 180 deg/s
    assert np.abs(traj.qd).max() <= Limits().vel * (1 + 1e-6)       # (the plan's own 1 rad/s)
    assert d.last_stats["min_interval"] >= 0.005 - 1e-4             # late samples are never bunched
    settings = emu.recording.settings
    assert settings["tcp_offset"][2] == TCP_OFFSET_MM and settings["collision_sensitivity"] == 4
    assert settings["fence_mode"] == 1 and settings["tcp_boundary"] == [1000, -299, 799, -800, 895, -5]
    assert settings["tcp_load"][0] == pytest.approx(payload_for(None)[0])
    assert emu.controller.mode == 1                                  # servo mode


def test_refused_trajectories_send_nothing(rig):
    d, emu = rig()
    q = d.state().joints
    with pytest.raises(XArmError) as e:
        d.execute(time_path(np.stack([q + 0.2, q + 0.3])))           # does not start at the arm
    assert e.value.code == ErrorCode.BAD_TRAJECTORY
    bad = _move(d)
    bad.qd[len(bad) // 2, 0] = 5.0
    with pytest.raises(DriverError) as e:
        d.execute(bad)
    assert e.value.code == ErrorCode.BAD_TRAJECTORY and "velocity" in str(e.value)
    assert emu.recording.commands["MOVE_SERVOJ"] == 0


def test_controller_error_stops_the_arm_and_needs_an_operator(rig):
    d, emu = rig(faults=[parse_fault("C31@0.3")])
    traj = _move(d)
    t = time.monotonic()
    with pytest.raises(XArmError) as e:
        d.execute(traj)
    assert time.monotonic() - t < 1.0                                # within a few samples of the error
    text = _one_line(e.value)
    assert e.value.code == ErrorCode.ESTOP and e.value.controller_error == 31 and e.value.needs_operator
    assert "C31" in text and "Collision" in text and "needs an operator" in text
    assert _stopped(emu) and emu.controller.state == 4
    assert np.max(np.abs(d.state().joints - traj.q[-1])) > 0.1       # it did not carry on
    assert d.state().error_code == ErrorCode.ESTOP
    with pytest.raises(XArmError):
        d.execute(_move(d))                                          # latched
    with pytest.raises(XArmError) as e:
        d.clear_error()                                              # software may not clear a collision
    assert "operator" in str(e.value)
    d.clear_error(operator=True)
    n = emu.recording.commands["MOVE_SERVOJ"]
    time.sleep(0.2)
    assert emu.recording.commands["MOVE_SERVOJ"] == n                # nothing resumed
    d.execute(_move(d, 0.3))                                         # a new plan from where it is


def test_software_clearable_error_and_a_warning(rig):
    d, emu = rig(faults=[parse_fault("C24@0.2")])
    with pytest.raises(XArmError) as e:
        d.execute(_move(d))
    assert e.value.controller_error == 24 and not e.value.needs_operator
    assert "software may clear" in _one_line(e.value)
    d.clear_error()                                                  # clean_error -> enable -> state 0
    assert emu.controller.error == 0 and emu.controller.state == 2
    emu.controller.faults.append(parse_fault("W11@0.0"))
    emu.controller.motion_t0 = None
    with pytest.raises(XArmError) as e:
        d.execute(_move(d, 0.5))
    assert e.value.controller_warn == 11 and "W11" in _one_line(e.value)
    assert _stopped(emu)


def test_dropped_connection_stops_and_reconnects_without_resuming(rig):
    d, emu = rig(drop_after=0.3)
    traj = _move(d)
    t = time.monotonic()
    with pytest.raises(XArmError) as e:
        d.execute(traj)
    assert time.monotonic() - t < 2.5
    assert e.value.code == ErrorCode.NOT_CONNECTED and "connection" in _one_line(e.value)
    assert _stopped(emu)
    assert d.state().error_code == ErrorCode.NOT_CONNECTED
    n = emu.recording.commands["MOVE_SERVOJ"]
    d.clear_error()                                                  # reconnects, does not resume
    assert d.api.connected and emu.connections >= 4
    time.sleep(0.2)
    assert emu.recording.commands["MOVE_SERVOJ"] == n
    assert np.max(np.abs(d.state().joints - traj.q[-1])) > 0.05


def test_stalled_controller_stops_with_one_line(rig):
    d, emu = rig(stall_after=0.3)
    t = time.monotonic()
    with pytest.raises(XArmError) as e:
        d.execute(_move(d))
    assert time.monotonic() - t < 2.5
    assert e.value.code == ErrorCode.NOT_CONNECTED and "stopped answering" in _one_line(e.value)
    assert _stopped(emu)                                             # the controller holds the last sample


def test_connect_with_nothing_listening_fails_within_10_s():
    host = free_loopback()
    t = time.monotonic()
    with pytest.raises(XArmError) as e:
        XArmDriver(host).connect()
    assert time.monotonic() - t < 10
    assert e.value.code == ErrorCode.NOT_CONNECTED and host in _one_line(e.value)


def test_connect_to_a_silent_server_is_bounded():
    host = free_loopback()
    srv = socket.socket()
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind((host, 502))
    srv.listen(4)                                                    # accepts, never answers
    try:
        t = time.monotonic()
        with pytest.raises(XArmError) as e:
            XArmDriver(host, connect_timeout=3).connect()
        assert time.monotonic() - t < 5
        assert "no answer" in _one_line(e.value) or "cannot connect" in str(e.value)
    finally:
        srv.close()


def test_gripper_holds_a_block_and_sets_the_payload(rig):
    d, emu = rig()
    d.gripper_close()                                                # nothing there
    assert not d.state().holding and d.warning == WarningCode.GRASP_EMPTY
    assert d.state().gripper == pytest.approx(0.045, abs=1e-3)      # 450 / 850 * 0.085
    d.gripper_open()
    arm = emu.controller.arm
    with emu.controller.lock:                                        # a block between the pads
        pos, quat = arm.p.getLinkState(arm.body, arm.tcp, computeForwardKinematics=True)[4:6]
        _, quat = arm.p.multiplyTransforms(pos, quat, (0, 0, 0), (0, 0, 0.7071068, 0.7071068))
        arm.world.teleport(0, pos, quat)                             # its length across the pads' y
        arm.p.changeDynamics(arm.world.blocks[0], -1, mass=0.0)     # held up for the test
    d.block_length = 0.2
    d.gripper_close()
    s = d.state()
    assert s.holding and 480 <= s.gripper_counts <= 520               # stopped on the 5 cm block
    assert emu.controller.arm.held == 0
    assert emu.recording.settings["tcp_load"][0] == pytest.approx(payload_for(0.2)[0])
    d.gripper_open()
    assert not d.state().holding and emu.recording.settings["tcp_load"][0] == pytest.approx(payload_for(None)[0])


def test_gripper_close_waits_for_the_grippers_own_status(rig, monkeypatch):
    """A gripper whose fingers look still may not have finished: lifting then drags the block
    (seen in emulated builds on a loaded host). The driver waits for the status register."""
    d, emu = rig()
    assert d.grip_status                                   # the emulated gripper reports firmware 3.4.3
    c = emu.controller
    tick, release = c._grip_tick, time.monotonic() + 0.6

    def late():                                            # status "moving" until 0.6 s from now
        if time.monotonic() > release:
            tick()
    monkeypatch.setattr(c, "_grip_tick", late)
    t0 = time.monotonic()
    d.gripper_close()
    assert time.monotonic() - t0 >= 0.55 and not c.grip["active"]


def test_execute_msg_plays_segments_publishes_state_and_stops_on_the_estop_event(rig):
    import threading

    from cell.core.messages import TrajectoryMsg
    d, emu = rig()
    traj = _move(d)
    states = []
    d.on_step = states.append
    n = len(traj)
    msg = TrajectoryMsg(t=list(traj.t), q=traj.q.tolist(), qd=traj.qd.tolist(), qdd=traj.qdd.tolist(), rate=100.0,
                        segments=[["fetch", 0, n - 1, "close"]])
    with pytest.raises(XArmError) as e:                              # the segment ran, the grasp found nothing
        d.execute_msg(msg)
    assert e.value.code == ErrorCode.GRASP_FAILED and str(e.value) == "GRASP_FAILED: fetch: the gripper closed on nothing"
    assert len(states) >= n // 5 - 1 and states[-1].mode == 1
    np.testing.assert_allclose(d.state().joints, traj.q[-1], atol=0.01)
    d.gripper_open()
    back = time_path(np.stack([traj.q[-1], traj.q[0]]))
    stop = threading.Event()
    threading.Timer(0.3, stop.set).start()
    with pytest.raises(XArmError) as e:                              # no qd/qdd, no segments: one motion
        d.execute_msg(TrajectoryMsg(t=list(back.t), q=back.q.tolist(), rate=100.0), stop=stop)
    assert e.value.code == ErrorCode.ESTOP and _stopped(emu)
    assert d.state().error_code == ErrorCode.ESTOP


@pytest.mark.slow
def test_pick_and_place_through_the_real_sdk_with_the_twin_following(emulator):
    """fetch, close (held: the payload changes), transfer, release, lift, home: each segment
    through the gate (dry run on the twin that did the previous ones), on the emulated arm."""
    from cell.core.scene import make_scene
    from cell.drivers.base import execute_plan
    from cell.drivers.safety import SafetyGate, TwinMirror
    from cell.drivers.twin import TwinArm
    from cell.planner.pick_place import PickPlacePlanner
    cfg = load_config()
    cfg.fence.min, cfg.fence.max = [0.0, -0.5, -0.05], [2.0, 1.7, 1.5]   # a bare PickPlacePlanner has no
    # fence (MotionPlanner sets the config's): its RRT home path can leave the default one
    scene = make_scene([0.2, 0.2, 0.2], gap=0.6)
    from cell.planner.robot import LINK_PAD
    planner = PickPlacePlanner(seed=0, link_pad=LINK_PAD)     # a real arm's plan: the gate checks it padded
    home = planner.robot.home_q()
    emu = emulator(scene=scene, home=home)
    twin = TwinArm(scene=scene, home=home)
    twin.connect()
    arm = TwinMirror(XArmDriver.from_config(cfg, ip=emu.host, gate=SafetyGate(cfg, speed=0.3, yes=True)), twin)   # the arm's default speed:
    # at full speed the emulated arm strays up to ~3 mm off its sweep, the real arm's 3 mm bound
    try:
        arm.connect()
        plan = planner.plan(twin.world.read_scene(), (0, (1.3, 0.6, 0.1), (0.7071068, 0.0, 0.0, 0.7071068)),
                            q_start=arm.state().joints)
        assert plan.ok
        res = execute_plan(arm, plan)
        assert res.ok, res.detail
        real = emu.controller.arm
        pos, _ = real.p.getBasePositionAndOrientation(real.world.blocks[0])
        np.testing.assert_allclose(pos, (1.3, 0.6, 0.1), atol=0.01)          # the pier stands
        loads = [ast.literal_eval(v.split("= ", 1)[1]) for _, v in emu.recording.events if v.startswith("tcp_load")]
        gripper, block = payload_for(None), payload_for(0.2)
        np.testing.assert_allclose(loads[-2:], [[block[0], *block[1]], [gripper[0], *gripper[1]]], atol=1e-3)
        assert not emu.recording.summary()["violations"]
        np.testing.assert_allclose(arm.state().joints, home, atol=0.01)
    finally:
        arm.close()
        twin.close()
        planner.robot.world.close()
