"""A scan is a motion: the arm takes the hand camera to each viewpoint (planned by the planner
node like any pick-and-place, executed by the arm node through the same gate), the camera node
captures, and perception turns the frames into the scene the cell designs from and judges.

The first scan covers the whole table (four viewpoints), and so does the scan a verdict is
judged on: a bridge that stands in a partial scan is scanned whole before the cell says so (a
placement may push a block out of the partial view's sight). After a placement one viewpoint
looks at the placed block and its neighbours, and a second one at the bridge's blocks out of
its sight (a block laid against a deck can push them along it); blocks whose markers it cannot
see keep the pose the cell expects of them (the last estimate, with the executed placement
applied) where depth agrees (perception/blocks.py), and a disagreement or a block below the
confidence threshold is looked at again from the nearest table viewpoint before the scan gives
up, naming the block. After a step that moved nothing the scene is as last scanned, and no
motion is spent on it.
"""
from __future__ import annotations

import math
import time

import numpy as np

from cell.core.errors import Fault
from cell.core.messages import CaptureRequest, TrajectoryMsg, ViewRequest
from cell.core.scene import CLIFF_X, Scene
from cell.core.xarm7 import camera_pose


class Scanner:
    """`request(suffix, msg)`: the controller's bus request (it gives up on a lost component or
    an e-stop); `mount`: T_flange_cam; `config`: PerceptionConfig."""

    def __init__(self, request, mount, config=None, threshold: float | None = None):
        from cell.perception.blocks import DEFAULT_THRESHOLD
        from cell.perception.config import PerceptionConfig
        self.request = request
        self.mount = np.asarray(mount, float)
        self.config = config or PerceptionConfig()
        self.threshold = DEFAULT_THRESHOLD if threshold is None else threshold
        self.q = None                       # the arm's joints at the last capture
        self.truth = None                   # the scene a twin or emulator reported at the last capture

    # -- what the cell expects ---------------------------------------------------------------------
    @staticmethod
    def expect(scene: Scene, ins) -> Scene:
        """`scene` with block ins.index where the executed instruction put it."""
        out = Scene.from_dict(scene.to_dict())
        b = out.blocks[ins.index]
        b.pos = (CLIFF_X, float(ins.y), float(ins.z))
        b.quat = (math.sin(ins.theta / 2), 0.0, 0.0, math.cos(ins.theta / 2))
        return out

    # -- one scan ---------------------------------------------------------------------------------
    def scan(self, step: int, prior: Scene | None = None, focus_y: float | None = None, full: bool = False) -> Scene:
        """The scene as the camera sees it. prior None: the first scan (the whole table); a prior
        and focus_y: after a placement at y; a prior alone: nothing moved since it; full: the
        whole table again, with the prior for hidden markers (the check before a verdict)."""
        from cell.perception.config import PerceptionError
        from cell.planner.viewpoints import block_view, table_views
        t0 = time.monotonic()
        if prior is not None and focus_y is None and not full:
            scene = Scene.from_dict(prior.to_dict())
            scene.joints, scene.source = list(self.q), "perception"
            scene.meta.update(scan={"views": [], "seconds": 0.0, "note": "nothing moved since the last scan"})
            return scene
        # where the arm is, read back before it moves
        self.q = self.request("rpc/capture", CaptureRequest(frames=0, step=step)).joints
        views = table_views() if prior is None or full else [block_view(focus_y)]
        shots = [self._shoot(step, k, name, T, prior) for k, (name, T) in enumerate(views)]
        try:
            scene = self._estimate(shots, prior)
        except PerceptionError as e:                 # one more look, then give up
            if prior is None:                        # a task's blocks start in their slots
                from cell.core.scene import SLOTS
                ids = [m - self.config.block_marker_base for m in (getattr(e, "missing", None) or [])]
                ys = [SLOTS[i][1] for i in ids if 0 <= i < len(SLOTS)]
                if not ys:
                    raise
                extra = self._another_view(ys[0], None)
            else:
                extra = self._nearest_table_view(e, prior, focus_y)
            shots.append(self._shoot(step, len(shots), *extra, prior))
            scene = self._estimate(shots, prior)
        far = self._unseen_on_bridge(scene) if focus_y is not None else []
        if far:                                      # a placement can push blocks out of this view's sight
            shots.append(self._shoot(step, len(shots), *block_view(float(np.mean([b.pos[1] for b in far]))), prior))
            scene = self._estimate(shots, prior)
        low = self._low(scene)
        if low:
            extra = self._table_view_near(scene, low[0], focus_y)
            shots.append(self._shoot(step, len(shots), *extra, prior))
            scene = self._estimate(shots, prior)
        from cell.perception.blocks import check_confidence
        check_confidence(scene, self.threshold)      # still low after the extra view: stop, naming it
        scene.joints = list(self.q)
        scene.meta["scan"] = {"views": [s[0] for s in shots], "seconds": round(time.monotonic() - t0, 3),
                              "motion_s": round(sum(s[3] for s in shots), 3)}
        if self.truth is not None:
            from cell.perception.compare import compare
            scene.meta["perception_vs_truth"] = compare(scene, Scene.from_dict(self.truth))
        return scene

    # -- pieces -----------------------------------------------------------------------------------
    def _capture(self, step: int, view: int):
        fs = self.request("rpc/capture", CaptureRequest(frames=self.config.median_frames, view=view, step=step))
        self.truth = fs.truth
        return fs

    def _shoot(self, step, k, name, T, prior) -> tuple:
        """Move the camera to the viewpoint, capture there -> (name, frame, T_table_cam, motion s)."""
        from cell.runtime.camera_node import frame_of
        req = ViewRequest(name=name, T_table_cam=np.asarray(T, float).ravel().tolist(), q_start=list(self.q),
                          scene=prior.to_dict() if prior is not None else None, step=step)
        traj: TrajectoryMsg = self.request("rpc/plan_view", req)
        if not traj.ok:
            raise Fault(f"scan viewpoint '{name}' refused at planning time: {traj.failure}")
        t0 = time.monotonic()
        done = self.request("rpc/execute", traj)
        if done.stage == "execute_failed":
            raise Fault(f"scan viewpoint '{name}': the move there failed ({done.detail}); nothing else moved")
        moved = time.monotonic() - t0
        fs = self._capture(step, k)
        self.q = fs.joints
        # the camera pose from the joints read back at capture, not the commanded ones
        return name, frame_of(fs), camera_pose(fs.joints, self.mount), moved

    def _estimate(self, shots, prior) -> Scene:
        """Perception on the captures, each fed through a pyrealsense2 software device (the real
        camera's path from there on: syncer, align, then ArUco and the height map)."""
        import dataclasses

        from cell.perception.blocks import scan_detailed
        from cell.perception.camera import SoftwareDeviceSource
        cfg = dataclasses.replace(self.config, median_frames=1)     # each capture is a median already
        expected = [b.marker_id for b in prior.blocks if b.marker_id is not None] if prior is not None else None
        sources = []
        try:
            for _, frame, T, _ in shots:
                sources.append((SoftwareDeviceSource(frame.intrinsics, lambda f=frame: (f.colour, f.depth)), T))
            return scan_detailed(sources, cfg, expected_blocks=expected, prior=prior).scene
        finally:
            for s, _ in sources:
                s.close()

    @staticmethod
    def _unseen_on_bridge(scene: Scene) -> list:
        """Blocks on the bridge no view of this scan looked at (kept as last scanned): a block laid
        against a deck can shift its neighbours along it, out of the view at the placed block."""
        from cell.perception.blocks import NOT_IN_VIEW
        blocks = scene.meta.get("blocks", {})
        return [b for b in scene.blocks if abs(b.pos[0] - CLIFF_X) < 0.1
                and blocks.get(str(b.id), {}).get("kept") == NOT_IN_VIEW]

    def _low(self, scene: Scene) -> list:
        conf = scene.meta.get("confidence", {})
        return [b for b in scene.blocks if conf.get(str(b.id), 0.0) < self.threshold]

    @staticmethod
    def _another_view(y: float, focus_y: float | None) -> tuple:
        """A second look at y: centred on it when the first view was elsewhere, else the nearest
        table viewpoint (another angle on the same place)."""
        from cell.planner.viewpoints import block_view, table_views
        if focus_y is None or abs(y - focus_y) > 0.05:
            return block_view(y)
        return min(table_views(), key=lambda v: abs(v[1][1, 3] - y))

    def _table_view_near(self, scene: Scene, block, focus_y=None) -> tuple:
        return self._another_view(block.pos[1], focus_y)

    def _nearest_table_view(self, err, prior: Scene, focus_y) -> tuple:
        """Another look at the first block the error names (else at focus_y)."""
        ys = [b.pos[1] for b in prior.blocks if b.marker_id in set(getattr(err, "missing", []) or [])]
        return self._another_view(ys[0] if ys else focus_y, focus_y if ys else None)
