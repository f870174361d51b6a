"""The planner node draws once more when RRT ran out of time (a loaded host), and only then."""
from cell.core.scene import make_scene
from cell.designer.spec import Placement
from cell.planner.failures import Failure
from cell.planner.pick_place import PlanResult
from cell.planner.service import MotionPlanner


class _Answers:
    """Stands in for the pick-and-place planner: gives the results it holds, in order."""

    def __init__(self, *results):
        self.results, self.calls = list(results), 0

    def plan(self, scene, placement, q_start=None):
        self.calls += 1
        return self.results.pop(0)


def _node(*results):
    mp = MotionPlanner.__new__(MotionPlanner)      # no planning world: the answers are given
    mp.planner = _Answers(*results)
    return mp


def test_a_plan_out_of_time_is_drawn_again_once():
    scene, pl = make_scene([0.2], gap=0.3), Placement(0, 0.5, 0.1, 0.0)
    mp = _node(PlanResult(False, Failure.NO_PATH_IN_TIME, "fetch"), PlanResult(True))
    assert mp.plan(scene, pl, 0).ok and mp.planner.calls == 2
    mp = _node(PlanResult(False, Failure.NO_PATH_IN_TIME, "fetch"), PlanResult(False, Failure.NO_PATH_IN_TIME, "fetch"))
    msg = mp.plan(scene, pl, 0)
    assert not msg.ok and "NO_PATH_IN_TIME" in msg.failure and mp.planner.calls == 2


def test_other_refusals_are_not_drawn_again():
    scene, pl = make_scene([0.2], gap=0.3), Placement(0, 0.5, 0.1, 0.0)
    mp = _node(PlanResult(False, Failure.GOAL_IN_COLLISION, "transfer"), PlanResult(True))
    assert not mp.plan(scene, pl, 0).ok and mp.planner.calls == 1


def test_a_scan_viewpoint_out_of_time_is_drawn_again_once(monkeypatch):
    import threading

    import numpy as np

    import cell.planner.viewpoints as viewpoints
    from cell.core.messages import ViewRequest
    from cell.runtime.planner_node import PlannerService
    answers = [PlanResult(False, Failure.NO_PATH_IN_TIME, "view"), PlanResult(False, Failure.NO_PATH_IN_TIME, "view")]
    calls = []
    monkeypatch.setattr(viewpoints, "plan_view", lambda *a, **k: calls.append(1) or answers.pop(0))
    node = PlannerService.__new__(PlannerService)     # no bus, no planning world: the answers are given
    node._views, node.mount, node._lock, node.seed = _node(), np.eye(4), threading.Lock(), 0
    req = ViewRequest(name="table view 2", T_table_cam=np.eye(4).ravel().tolist(), q_start=[0.0] * 7, scene=None, step=0)
    msg = node.plan_view(req)
    assert not msg.ok and len(calls) == 2
    answers[:] = [PlanResult(False, Failure.GOAL_IN_COLLISION, "view")]
    calls.clear()
    assert not node.plan_view(req).ok and len(calls) == 1


def test_the_second_draw_gets_more_time_and_the_planner_its_own_back():
    from types import SimpleNamespace

    from cell.planner.motion import PlannerSettings
    from cell.planner.service import RETRY_TIME, patient
    st = PlannerSettings()
    planner = SimpleNamespace(motion=SimpleNamespace(settings=st))
    with patient(planner):
        assert planner.motion.settings.time_limit == st.time_limit * RETRY_TIME
        assert planner.motion.settings.attempts == st.attempts
    assert planner.motion.settings is st
