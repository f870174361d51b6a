"""The design search's plan check reuses an answer only for a scene and a placement within a
few millimetres of one it planned, from the same start joints."""
import math

import numpy as np

from cell.core.scene import make_scene
from cell.designer.spec import Placement
from cell.planner.service import PlanCheck


class _Counting:
    """Stands in for the pick-and-place planner: counts the plans asked of it."""

    def __init__(self):
        self.calls = 0

    def plan(self, scene, placement, q_start=None):
        self.calls += 1
        return type("R", (), {"ok": placement.y < 0.7})()


def _check():
    pc = PlanCheck.__new__(PlanCheck)          # no planning world: the planner is counted instead
    pc.checks = pc.failed = pc.reused = 0
    pc.seconds, pc._memo, pc.planner = 0.0, [], _Counting()
    return pc


def _moved(scene, i, dy=0.0, turn=0.0):
    s = type(scene).from_dict(scene.to_dict())
    b = s.blocks[i]
    b.pos = (b.pos[0], b.pos[1] + dy, b.pos[2])
    b.quat = (math.sin(turn / 2), 0.0, 0.0, math.cos(turn / 2))
    return s


def test_a_millimetre_reuses_the_answer_and_five_plan_again():
    scene = make_scene([0.2, 0.3, 0.4], gap=0.6)
    pl = Placement(0, 0.45, 0.1, 0.0)
    pc = _check()
    assert pc(scene, pl) is True and pc.planner.calls == 1
    assert pc(_moved(scene, 1, dy=0.001), Placement(0, 0.451, 0.1, 0.0)) is True
    assert pc.planner.calls == 1 and pc.reused == 1
    pc(_moved(scene, 1, dy=0.005), pl)
    assert pc.planner.calls == 2
    pc(_moved(scene, 1, turn=math.radians(5)), pl)
    assert pc.planner.calls == 3


def test_other_start_joints_or_another_block_plan_again():
    scene = make_scene([0.2, 0.3, 0.4], gap=0.6)
    pc = _check()
    pc(scene, Placement(0, 0.45, 0.1, 0.0))
    pc(scene, Placement(1, 0.45, 0.1, 0.0))
    assert pc.planner.calls == 2
    s = type(scene).from_dict(scene.to_dict())
    s.joints = [0.0] * 7
    pc(s, Placement(0, 0.45, 0.1, 0.0))
    assert pc.planner.calls == 3
    s2 = type(scene).from_dict(s.to_dict())
    s2.joints = list(np.array(s.joints) + 0.02)
    pc(s2, Placement(0, 0.45, 0.1, 0.0))
    assert pc.planner.calls == 4
    assert pc(scene, Placement(0, 0.8, 0.1, 0.0)) is False and pc.planner.calls == 5
