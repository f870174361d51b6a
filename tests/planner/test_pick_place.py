"""Pick-and-place plans: phases, named failures, and the block landing on target in the twin."""
import math

import numpy as np
import pytest

from cell.designer.spec import Placement
from cell.drivers.base import execute_plan
from cell.drivers.twin import TwinArm
from cell.planner.failures import Failure
from cell.planner.pick_place import PHASES, Instruction
from cell.planner.timing import limit_violation

PIER = (0, (1.3, 0.6, 0.1), (math.sin(math.pi / 4), 0.0, 0.0, math.cos(math.pi / 4)))  # standing in the valley


def _errors(pos, quat, target):
    """(m, rad) from the target, the angle up to the block's symmetries (the same box)."""
    from cell.bench.plan import pose_error
    return pose_error(pos, quat, target[1], target[2])


def test_simple_pick_and_place_lands_on_target_in_the_twin(planner, simple_scene):
    r = planner.plan(simple_scene, PIER)
    assert r.ok, (r.failure, r.phase, r.detail)
    assert [s.name for s in r.segments] == list(PHASES)
    assert [s.gripper for s in r.segments] == [None, "close", None, "open", None, None]
    for s in r.segments:
        if s.trajectory is not None:
            assert limit_violation(s.trajectory, planner.limits) is None
    np.testing.assert_allclose(r.segments[-1].trajectory.q[-1], planner.robot.home_q(), atol=1e-9)
    assert r.stats["time"] < 5.0
    arm = TwinArm(scene=simple_scene, home=planner.robot.home_q())
    try:
        arm.connect()
        ex = execute_plan(arm, r)
        assert ex.ok, ex
        pos, quat = arm.p.getBasePositionAndOrientation(arm.world.blocks[0])
        dp, da = _errors(pos, quat, PIER)
        assert dp < 0.01 and da < math.radians(3)
        # the block went where the plan said: the target box, maybe under a symmetry
        np.testing.assert_allclose(r.placed[0], PIER[1], atol=1e-9)
        assert _errors(*r.placed, PIER)[1] < 1e-6
        assert not arm.state().holding
        np.testing.assert_allclose(arm.state().joints, planner.robot.home_q(), atol=0.01)
    finally:
        arm.close()


def test_designer_placement_is_an_instruction(simple_scene):
    pl = Placement(1, 0.6, 0.2, 0.3)
    ins = Instruction.make(pl)
    assert ins.index == 1 and ins.pos == pl.pos and ins.quat == pl.quat


def test_target_inside_a_cliff_is_goal_in_collision(planner, simple_scene):
    lo, _ = simple_scene.faces
    r = planner.plan(simple_scene, (0, (1.3, lo + 0.06, 0.15), (0, 0, 0, 1)))   # 4 cm into cliff 0
    assert not r.ok and r.failure == Failure.GOAL_IN_COLLISION and r.phase == "transfer"
    assert r.segments == []


def test_out_of_reach_target_is_no_ik(planner, simple_scene):
    r = planner.plan(simple_scene, (0, (1.3, 1.4, 0.3), (0, 0, 0, 1)))
    assert not r.ok and r.failure == Failure.NO_IK


def test_bad_index_and_low_target(planner, simple_scene):
    r = planner.plan(simple_scene, (9, (1.3, 0.6, 0.1), (0, 0, 0, 1)))
    assert not r.ok and r.failure == Failure.BAD_INSTRUCTION
    r = planner.plan(simple_scene, (1, (1.3, 0.6, 0.0), (0, 0, 0, 1)))
    assert r.instruction.pos[2] == pytest.approx(0.045) and r.stats.get("z_raised") == pytest.approx(0.045)


def test_planning_world_is_left_as_the_scene(planner, simple_scene):
    before = planner.robot.world.get_state()
    planner.plan(simple_scene, PIER)
    np.testing.assert_allclose(planner.robot.world.get_state(), before)


def test_a_target_into_a_neighbour_is_repaired_or_refused(planner, simple_scene):
    """Strict (the reference's way), a deck set 8 mm down into the pier it rests on fails as
    transfer: GOAL_IN_COLLISION. With repair the plan puts it at the nearest clear pose, within
    1 cm of the instruction and clear of the pier; 40 mm in is beyond repair and fails."""
    import copy

    from cell.planner.motion import HELD_TOL
    from cell.planner.pick_place import PickPlacePlanner
    scene = copy.deepcopy(simple_scene)
    scene.blocks[0].pos, scene.blocks[0].quat = PIER[1], PIER[2]      # top face at z = 0.2
    into = (1, (1.3, 0.6, 0.225 - 0.008), (0, 0, 0, 1))
    r = planner.plan(scene, into)
    assert not r.ok and r.failure == Failure.GOAL_IN_COLLISION and r.phase == "transfer"
    fixer = PickPlacePlanner(seed=0, repair=True)
    try:
        r = fixer.plan(scene, into)
        assert r.ok, (r.failure, r.phase, r.detail)
        moved = np.subtract(r.placed[0], into[1])
        assert 0 < r.stats["repaired"] <= 0.0103 and np.linalg.norm(moved) == pytest.approx(r.stats["repaired"])
        assert r.placed[0][2] - 0.225 >= -HELD_TOL - 1e-9
        r = fixer.plan(scene, (1, (1.3, 0.6, 0.225 - 0.04), (0, 0, 0, 1)))
        assert not r.ok and r.failure == Failure.GOAL_IN_COLLISION
    finally:
        fixer.robot.world.close()


def test_bench_plan_takes_its_instructions_from_the_shipped_designer():
    """`cell bench plan --source policy`: the designer's own asks on headline tasks, each with
    the scene it was asked in and a stability mark, reproducible from the seed."""
    from cell.bench.plan import policy_instructions
    from cell.core.paths import DEFAULT_POLICY
    a = policy_instructions(DEFAULT_POLICY, 12, seed=0)
    b = policy_instructions(DEFAULT_POLICY, 12, seed=0)
    assert len(a) == 12
    assert {k for _, _, k in a} <= {"policy", "policy_unstable", "policy_refused"}
    assert "policy" in {k for _, _, k in a}
    for (sa, ia, ka), (sb, ib, kb) in zip(a, b):
        assert ia == ib and ka == kb and len(sa.blocks) == 7
        assert 0 <= ia[0] < 7 and np.isfinite(ia[1]).all()


def test_a_fetch_that_fails_from_a_scan_pose_goes_by_way_of_home(planner, simple_scene, monkeypatch):
    """From a scan pose the straight way to a grasp can fail where the way from home (the one
    the design search checked) does not: the fetch then passes through home."""
    from cell.planner import pick_place
    home = planner.robot.home_q()
    view = home + np.array([0.4, 0.2, 0.0, -0.2, 0.0, 0.1, 0.0])
    real_phase = pick_place.PickPlacePlanner._phase
    legs = []

    def phase(self, name, goals, stats):
        if name == "fetch":
            legs.append(len(goals))
            if not any(np.allclose(g, home) for g in goals[1:]):      # only a way through home works
                raise pick_place._Fail("fetch", Failure.TIMING_FAILED, "collision at t=2.2 s")
        return real_phase(self, name, goals, stats)

    monkeypatch.setattr(pick_place.PickPlacePlanner, "_phase", phase)
    r = planner.plan(simple_scene, Placement(0, 0.45, 0.1, math.pi / 2), q_start=view)
    assert r.ok and r.stats.get("fetch_via_home") and 4 in legs
    fetch = next(s for s in r.segments if s.name == "fetch").trajectory
    assert np.allclose(fetch.q[0], view) and np.min(np.abs(fetch.q - home).max(axis=1)) < 1e-6
    r = planner.plan(simple_scene, Placement(0, 0.45, 0.1, math.pi / 2), q_start=home)
    assert not r.ok and r.phase == "fetch"              # from home itself there is no other way
