"""The hand camera is in the planner's collision model and its fence."""
import numpy as np

from cell.core.config import HandEyeConfig
from cell.core.scene import make_scene
from cell.core.xarm7 import camera_pose, mount_matrix
from cell.planner.service import MotionPlanner


def test_a_block_where_the_camera_is_collides_and_the_camera_leaving_the_fence_is_refused():
    mp = MotionPlanner(seed=0)
    checker, robot = mp.planner.checker, mp.planner.robot
    q = robot.home_q()
    scene = make_scene([0.2, 0.2, 0.2], gap=0.3)
    checker.sync(scene)
    assert checker.collision(q) is None
    cam = camera_pose(q, mount_matrix(HandEyeConfig()))[:3, 3]
    b = scene.blocks[0]
    b.pos = tuple(cam + np.array([0.0, 0.0, 0.045]))     # just above the camera body, clear of the hand
    checker.sync(scene)
    why = checker.collision(q)
    assert why is not None and "camera" in why
    checker.sync(make_scene([0.2, 0.2, 0.2], gap=0.3))
    lo, hi = checker.fence
    checker.fence = (lo, np.array([hi[0], hi[1], cam[2] - 0.001]))    # the TCP inside, the camera above
    try:
        why = checker.collision(q)          # the camera, or a link above it: every part is fenced
        assert why.startswith("fence: ") and ("camera" in why or "link" in why)
    finally:
        checker.fence = (lo, hi)


def test_every_link_and_the_held_block_stay_inside_the_fence():
    """A fence that holds the TCP but not the elbow, or not the block in the hand, refuses."""
    from cell.planner.frames import trans
    mp = MotionPlanner(seed=0)
    checker, robot = mp.planner.checker, mp.planner.robot
    q = robot.home_q()
    scene = make_scene([0.2, 0.2, 0.2], gap=0.3)
    checker.sync(scene)
    lo, hi = checker.fence
    tcp = checker.tcp_position()
    try:
        tops = {link: robot.p.getAABB(robot.body, link)[1][2] for link in checker.links if link >= 0}
        top = max(tops, key=tops.get)
        assert tops[top] > tcp[2] + 0.05                          # some link rises above the TCP at home
        checker.fence = (lo, np.array([hi[0], hi[1], tops[top] - 0.02]))
        why = checker.collision(q)
        assert why is not None and why.startswith("fence: link")
        checker.fence = (lo, hi)
        # a long block held across the hand: its far end outside a fence that holds the arm
        checker.attach(0, trans(0.0, 0.0, 0.12))
        assert checker.collision(q) is None or "fence" not in checker.collision(q)
        blo, bhi = map(np.asarray, robot.p.getAABB(checker.w.blocks[0]))
        boxes = [robot.p.getAABB(robot.body, link) for link in checker.links if link >= 0]
        boxes.append(robot.p.getAABB(checker.camera))
        alo = np.min([b[0] for b in boxes], axis=0)
        ahi = np.max([b[1] for b in boxes], axis=0)
        new_lo, new_hi = lo.copy(), hi.copy()
        if (alo - blo).max() > (bhi - ahi).max():             # the block pokes out lowest along j
            j = int(np.argmax(alo - blo))
            assert alo[j] - blo[j] > 0.03
            new_lo[j] = alo[j] - 0.01
        else:
            j = int(np.argmax(bhi - ahi))
            assert bhi[j] - ahi[j] > 0.03
            new_hi[j] = ahi[j] + 0.01
        checker.fence = (new_lo, new_hi)
        why = checker.collision(q)
        assert why is not None and "held block" in why
    finally:
        checker.fence = (lo, hi)
        checker.detach()
