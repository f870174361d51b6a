"""The arm node: rpc/execute -> Status, a trajectory carried out by the twin's arm, or by a real
arm behind the safety gate with the twin as its mirror.

Twin: the trajectory plays in the twin; a refused or reverted one leaves the twin restored
(the step is a no-op). Real arm: the whole pick-and-place first plays in the twin and is put
back (refused there: a failed plan, nothing moved), then goes to the arm segment by segment,
each through the gate, the twin following (`drivers.safety.TwinMirror`). Either stops within
one control period of an e-stop.

An abort of the build (the controller's status "failed": a timeout, a component lost, an
e-stop) is a controlled stop of a real arm: set_state(4) at once (the driver's stop(); it
stands, so no later segment moves), and the twin, in the executing thread, is put where the arm
stopped before the fault is reported.
"""
from __future__ import annotations

import math
import time

from cell.core.errors import Fault
from cell.core.messages import SCENE, STATUS, SceneMsg, Status, TrajectoryMsg
from cell.runtime.rpc import RPC_DRY_RUN, RPC_EXECUTE


class ArmNode:
    def __init__(self, bus, twin, hw=None):
        self.twin = twin
        self.mirror = None
        if hw is not None:
            from cell.drivers.safety import TwinMirror
            self.mirror = TwinMirror(hw, twin.arm)
            self.mirror.sync()
            bus.subscribe(SCENE, self._on_scene)     # the twin takes each scene the camera saw
            bus.subscribe(STATUS, self._on_status)   # the build's abort: a controlled stop
        bus.serve(RPC_EXECUTE, self.execute)
        bus.serve(RPC_DRY_RUN, self.dry_run)

    def _on_scene(self, msg: SceneMsg, key):
        """With a real arm the twin (the gate's dry run) holds the scene as last scanned."""
        if msg.stage != "scan":
            return
        with self.twin.lock:
            scene = msg.to_scene()
            scene.joints = list(map(float, self.mirror.state().joints))
            self.twin.world.load_scene(scene, redraw_restitution=False)
            self.mirror.sync()

    def _on_status(self, msg, key):
        if getattr(msg, "stage", "") == "failed":
            self.abort(getattr(msg, "detail", ""))

    def abort(self, why: str = "") -> None:
        """A controlled stop of the real arm (zenoh's thread or any other): the driver's stop()
        sends set_state(4) at once and waits (bounded) for the motion's thread to let go; the
        stop stands, so the executing thread's next command is refused and it puts the twin
        where the arm stopped (TwinMirror) before its fault is reported."""
        import contextlib
        import logging
        logging.getLogger(__name__).info("controlled stop of the arm: %s", why or "the build ended")
        with contextlib.suppress(Exception):
            self.mirror.hw.stop()

    def execute(self, traj: TrajectoryMsg) -> Status:
        if self.mirror is not None:
            return self._execute_hw(traj)
        twin = self.twin
        if twin.estopped.is_set():
            raise Fault("twin: e-stopped; nothing executed")
        with twin.lock:
            t0 = time.monotonic()
            if twin.arm is None and traj.mode != "teleport" and traj.q:
                # the teleport low level has no arm that streams: a camera move puts it there
                twin.world.set_arm(traj.q[-1])
            elif traj.mode == "teleport":
                i, y, z, theta = traj.target
                twin.world.teleport(int(i), (1.3, y, z), (math.sin(theta / 2), 0, 0, math.cos(theta / 2)))
                twin.world.settle()
                twin.frame()
            else:
                from cell.drivers.base import execute_plan
                from cell.planner.service import ExecutablePlan
                twin.arm.on_step = twin.publish_state
                res = execute_plan(twin.arm, ExecutablePlan(traj))
                if twin.estopped.is_set():
                    raise Fault("twin: e-stop during execution; the arm stopped")
                if not res.ok:    # the twin was restored: the step is a no-op
                    return Status(stage="execute_failed", step=traj.step, elapsed=time.monotonic() - t0,
                                  detail=res.why)
            return Status(stage="executed", step=traj.step, elapsed=time.monotonic() - t0)

    def dry_run(self, traj: TrajectoryMsg) -> Status:
        """The whole pick-and-place played in the twin and put back, for an operator to judge
        before it runs (`cell build --step`): stage "dry_run", detail "ok" or why it fails."""
        twin = self.twin
        if twin.arm is None or traj.mode == "teleport":
            return Status(stage="dry_run", step=traj.step, detail="n/a (the teleport low level has no arm to play it)")
        with twin.lock:
            t0 = time.monotonic()
            why = self._dry_run_whole(traj)
        return Status(stage="dry_run", step=traj.step, elapsed=time.monotonic() - t0,
                      detail="ok" if why is None else f"fails: {why}")

    def _execute_hw(self, traj: TrajectoryMsg) -> Status:
        from cell.drivers.base import DriverError
        twin = self.twin
        if traj.mode == "teleport":
            raise Fault("xarm: --low-level teleport cannot move a real arm")
        if twin.estopped.is_set():
            raise Fault("xarm: e-stopped; nothing executed")
        with twin.lock:
            t0 = time.monotonic()
            why = self._dry_run_whole(traj)
            if why:               # nothing has moved: a failed plan, the designer is asked again
                return Status(stage="execute_failed", step=traj.step, elapsed=time.monotonic() - t0,
                              detail=f"twin dry run of the whole pick-and-place: {why}")
            self.mirror.on_step = twin.publish_state
            try:
                self.mirror.execute_msg(traj, stop=twin.estopped)
            except DriverError as e:          # a real arm cannot undo: a fault, the arm stopped
                raise Fault(f"xarm: {e}") from None
            return Status(stage="executed", step=traj.step, elapsed=time.monotonic() - t0)

    def _dry_run_whole(self, traj: TrajectoryMsg) -> str | None:
        """Play the whole pick-and-place in the twin, then put the twin back. The gate dry-runs
        each segment again before it reaches the arm, but a segment refused half-way (after the
        grasp) would leave a block in the gripper; refused here, nothing moved."""
        from cell.drivers.base import execute_plan
        from cell.planner.service import ExecutablePlan
        arm = self.twin.arm
        snap = arm.save()
        on_step, arm.on_step = arm.on_step, None
        try:
            res = execute_plan(arm, ExecutablePlan(traj))
        finally:
            arm.on_step = on_step
            arm.restore(snap)
            arm.discard(snap)
        return None if res.ok else res.why
