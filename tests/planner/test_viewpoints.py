"""Scan viewpoints as arm configurations: the IK behind a view looks past solutions that collide."""
import numpy as np
import pytest

from cell.core.config import HandEyeConfig
from cell.core.geometry import inv
from cell.core.scene import make_scene
from cell.core.xarm7 import mount_matrix
from cell.planner.robot import LINK_PAD
from cell.planner.service import MotionPlanner
from cell.planner.viewpoints import _free_ik, block_view


@pytest.mark.parametrize("pad", [0.0, LINK_PAD])
def test_a_view_whose_first_ik_folds_the_arm_into_itself_is_still_found(pad):
    """Past the valley's centre (y 0.68-0.80) the IK from a start near home first lands on
    wrist configurations where link 4 meets link 6; the view takes the next start instead of
    refusing, padded (a real arm) or not."""
    mount = mount_matrix(HandEyeConfig())
    planner = MotionPlanner(seed=0, link_pad=pad).planner
    planner.checker.sync(make_scene([0.2] * 7, gap=0.6))
    rng = np.random.default_rng(1)
    for y in (0.68, 0.72, 0.76, 0.80):
        name, T = block_view(y)
        for _ in range(3):
            q0 = planner.robot.home_q() + rng.normal(0, 0.3, 7)
            q = _free_ik(planner, T @ inv(mount), q0, name, T_flange_cam=mount)
            assert planner.checker.collision(q) is None
