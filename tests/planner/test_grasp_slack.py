"""The planner keeps a held block GRASP_SLACK from everything off its rests; the safety gate,
which checks the block where the twin grasped it (a millimetre or so from the scanned pose the
plan assumed), refuses only a touch. A plan made to the gate's own figure is refused for that."""
from cell.core.scene import make_scene
from cell.planner.frames import pos_quat, pose, trans
from cell.planner.motion import GRASP_SLACK


def test_a_held_block_nearer_than_the_slack_is_refused_by_the_planner_and_passed_by_the_gate():
    from cell.drivers.safety import SafetyGate
    from cell.planner.pick_place import PickPlacePlanner
    planner = PickPlacePlanner()
    ck = planner.checker
    assert ck.held_clearance == GRASP_SLACK
    gate = SafetyGate(yes=True)
    assert gate._fence_checker().held_clearance == 0.0
    gate.close()

    ck.fence = None
    ck.sync(make_scene([0.2, 0.2], 0.3, 0.6))
    q = planner.robot.home_q()
    ck.attach(0, trans(0.0, 0.0, 0.35), rest_at=[(0.0, 0.0, -5.0)])     # resting nowhere
    assert ck.collision(q) is None
    held = pose(*ck.block_pose(0))

    def beside(axis, face, gap):
        """Block 1 beside the held block, `gap` from its face across local `axis`."""
        ck.set_block_pose(1, held[:3, 3] + held[:3, axis] * (face + gap), pos_quat(held)[1])
        return ck.collision(q)

    for axis, face in ((0, 0.05), (1, 0.2), (2, 0.05)):       # its sides and its end
        assert beside(axis, face, GRASP_SLACK + 0.002) is None
        why = beside(axis, face, GRASP_SLACK / 2)
        assert why is not None and why.startswith("held block within 3.0 mm of body"), why
        assert beside(axis, face, -0.001).startswith("held block vs body")      # a touch
        ck.held_clearance = 0.0                      # the gate's figure passes what only nears it
        assert beside(axis, face, GRASP_SLACK / 2) is None
        assert beside(axis, face, -0.001) is not None
        ck.held_clearance = GRASP_SLACK
    ck.detach()
    planner.robot.world.close()


def test_within_its_rest_radius_a_held_block_may_sit_closer_than_the_slack():
    from cell.planner.pick_place import PickPlacePlanner
    planner = PickPlacePlanner()
    ck = planner.checker
    ck.fence = None
    ck.sync(make_scene([0.2, 0.2], 0.3, 0.6))
    q = planner.robot.home_q()
    ck.attach(0, trans(0.0, 0.0, 0.35), rest_at=[(0.0, 0.0, -5.0)])
    ck.collision(q)
    held = pose(*ck.block_pose(0))
    ck.attach(0, trans(0.0, 0.0, 0.35), rest_at=[held[:3, 3]])          # resting right here
    ck.set_block_pose(1, held[:3, 3] + held[:3, 0] * (0.05 + GRASP_SLACK / 2), pos_quat(held)[1])
    assert ck.collision(q) is None
    ck.detach()
    planner.robot.world.close()
