"""The planner node: rpc/plan (a pick-and-place) and rpc/plan_view (the camera to a scan
viewpoint) with the motion generator on its own planning world."""
from __future__ import annotations

import threading

from cell.core.errors import Fault
from cell.core.messages import RPC_PLAN_VIEW, SCENE, Instruction, TrajectoryMsg, ViewRequest
from cell.core.scene import Scene
from cell.runtime.rpc import RPC_PLAN, placement_of


class PlannerService:
    """Serves rpc/plan: the motion generator on its own planning world, synced from the
    latest scene on the bus; `low_level='teleport'` plans nothing (the twin teleports)."""

    def __init__(self, bus, low_level: str = "motion", seed: int = 0, mount=None, link_pad: float | None = None):
        from cell.planner.robot import LINK_PAD
        from cell.planner.service import MotionPlanner
        self.bus = bus
        # a served planner may plan for a real arm: padded unless told it plans for the twin
        self.link_pad = LINK_PAD if link_pad is None else link_pad
        self.low_level = low_level
        self.scene: Scene | None = None
        self._lock = threading.Lock()
        self.planner = MotionPlanner(seed=seed, link_pad=self.link_pad) if low_level == "motion" else None
        self._views = None                  # its own planning world for the camera's moves
        self.seed = seed
        self.mount = mount                  # T_flange_cam (None: the config's)
        bus.subscribe(SCENE, self._on_scene)
        bus.serve(RPC_PLAN, self.plan)
        bus.serve(RPC_PLAN_VIEW, self.plan_view)
        bus.declare_alive("planner")

    def _on_scene(self, msg, key):
        with self._lock:
            self.scene = msg.to_scene()

    def plan(self, ins: Instruction) -> TrajectoryMsg:
        with self._lock:
            scene = self.scene
        if scene is None:
            raise Fault("planner: no scene heard on the bus yet")
        if self.planner is None:
            return TrajectoryMsg(t=[], q=[], rate=0.0, step=ins.step, mode="teleport",
                                 target=[ins.index, ins.y, ins.z, ins.theta])
        return self.planner.plan(scene, placement_of(ins), ins.step)

    def plan_view(self, req: ViewRequest) -> TrajectoryMsg:
        import time

        import numpy as np

        from cell.planner.service import MotionPlanner, patient, plan_to_msg
        from cell.planner.viewpoints import plan_view
        if self._views is None:
            self._views = self.planner or MotionPlanner(seed=self.seed, link_pad=self.link_pad)
            if self.mount is None:
                from cell.core.config import load_config
                from cell.core.xarm7 import mount_matrix
                self.mount = mount_matrix(load_config().camera.hand_eye)
        scene = Scene.from_dict(req.scene) if req.scene else Scene(cliffs=[], blocks=[])
        T = np.asarray(req.T_table_cam, float).reshape(4, 4)
        t0 = time.perf_counter()
        from cell.planner.failures import Failure
        with self._lock:
            result = plan_view(self._views.planner, scene, T, self.mount, req.q_start, req.name)
            if not result.ok and result.failure == Failure.NO_PATH_IN_TIME:
                # RRT out of its time (a loaded host): one more, longer draw, as a pick-and-place gets,
                # before a scan's viewpoint counts as refused (which ends the build)
                with patient(self._views.planner):
                    result = plan_view(self._views.planner, scene, T, self.mount, req.q_start, req.name)
        return plan_to_msg(result, req.step, time.perf_counter() - t0)
