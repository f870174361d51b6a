"""The cell's components. Each one meets the others only through the bus: it declares a
liveliness token and serves request/response queryables or publishes topics.

* designer  — rpc/design: SceneMsg -> Instruction (policy, or the scripted baseline)
* planner   — rpc/plan:   Instruction (+ the latest SceneMsg it heard) -> TrajectoryMsg
* twin      — rpc/scan:   -> SceneMsg (ground truth of the twin, or perception of its camera)
              rpc/execute: TrajectoryMsg -> Status; publishes arm/state at the driver rate and
              stops within one control period when an EStop arrives.

`cell serve COMPONENT` runs one of them alone; `cell build` runs all of them in one process.
"""
from __future__ import annotations

import math
import threading
import time

from .designer.env import Placement
from .errors import Fault
from .messages import ARM_STATE, ESTOP, SCENE, ArmState, EStop, Instruction, LogMsg, SceneMsg, Status, TrajectoryMsg
from .scene import Scene

RPC_SCAN, RPC_EXECUTE = "rpc/scan", "rpc/execute"
RPC_DESIGN, RPC_PLAN = "rpc/design", "rpc/plan"
COMPONENTS = ("designer", "planner", "twin")
STATE_HZ = 100.0                     # arm states on the bus, wall clock


def instruction_of(p: Placement | None, scene: Scene, step: int, source: str, final: bool = False) -> Instruction:
    if p is None:
        return Instruction(block_id=-1, index=-1, y=0.0, z=0.0, theta=0.0, step=step, source=source, done=True,
                           final=final)
    return Instruction(block_id=scene.blocks[p.index].id, index=p.index, y=p.y, z=p.z, theta=p.theta,
                       step=step, source=source)


def placement_of(ins: Instruction) -> Placement:
    return Placement(ins.index, ins.y, ins.z, ins.theta)


class DesignerService:
    """Serves rpc/design with a learned policy (`policy` folder) or the scripted baseline."""

    def __init__(self, bus, policy: str | None = None, scripted: bool = False, search_k: int = 1,
                 search_budget: float = 30.0, seed: int = 0, feasible=None, scripted_anchor=False):
        from .designer.designer import Designer
        self.bus = bus
        self.scripted = scripted
        self.designer = None if scripted else Designer(policy)
        self.search = None
        if not scripted and search_k > 1:
            from .designer.search import Search
            self.search = Search(self.designer.model, k=search_k, budget_s=search_budget, seed=seed,
                                 feasible=feasible, scripted=scripted_anchor)
        self._loop = None
        bus.serve(RPC_DESIGN, self.design)
        bus.declare_alive("designer")

    def close(self):
        if self.search is not None:
            self.search.close()

    def _log(self, level: str, text: str):
        self.bus.publish("log", LogMsg(level=level, text=text, source="designer"))

    def design(self, msg: SceneMsg) -> Instruction:
        scene = msg.to_scene()
        if msg.source == "perception":      # refuse to design from a scene we are unsure of
            from .perception import check_confidence
            check_confidence(scene)
        step = int(scene.meta.get("step", 0))
        if self.scripted:
            from .designer.scripted import ClosedLoop
            if step == 0 or self._loop is None:
                self._loop = ClosedLoop(scene)
            p, note = self._loop.next(scene)
            if note:   # the recording marks every step that departs from the step-0 plan
                level = "warning" if p is None else "info"
                self._log(level, f"re-design at step {step}: {note}")
            # The scripted designer's no-op is its last word (all placed, or it gave up): the
            # scene will not change by itself, so asking again until the step limit is idle time.
            return instruction_of(p, scene, step, "scripted", final=p is None)
        if self.search is not None:
            from .designer.search import as_placement
            a, info = self.search.step(scene, step)
            if step and info.get("replanned"):
                self._log("info", f"re-design at step {step}: the scene is not the one predicted, "
                                  f"searched afresh ({info.get('sims', 0)} simulations)")
            tag = f"search-k{self.search.k}" + ("+scripted" if self.search.scripted else "")
            return instruction_of(as_placement(a), scene, step, f"{tag} ({info.get('source')})")
        # the controller lists the blocks whose moves were refused since the scene last changed
        refused_ids = set(scene.meta.get("refused", ()))
        refused = {i for i, b in enumerate(scene.blocks) if b.id in refused_ids}
        return instruction_of(self.designer.propose(scene, refused), scene, step, "policy")


class PlannerService:
    """Serves rpc/plan: the motion generator on its own planning world, synced from the
    latest scene on the bus; `low_level='teleport'` plans nothing (the twin teleports)."""

    def __init__(self, bus, low_level: str = "motion", seed: int = 0):
        self.bus = bus
        self.low_level = low_level
        self.scene: Scene | None = None
        self._lock = threading.Lock()
        self.planner = None
        if low_level == "motion":
            from .planner.service import MotionPlanner
            self.planner = MotionPlanner(seed=seed)
        bus.subscribe(SCENE, self._on_scene)
        bus.serve(RPC_PLAN, self.plan)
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


class TwinService:
    """The twin as the arm and the camera: ground-truth scans, trajectory execution with
    arm states on the bus, and e-stop."""

    def __init__(self, bus, scene: Scene, low_level: str = "motion", gui: bool = False, seed: int = 0,
                 rate: float = 100.0, scan: str = "perception", hw=None, scene_source=None):
        from .sim_twin.world import TWIN, World
        self.bus = bus
        self.world = World(scene, TWIN, full=True, gui=gui, seed=seed)
        self.low_level = low_level
        self.rate = rate
        self.scan_mode = scan
        self.seed = seed
        self.scans = 0
        self.estopped = threading.Event()
        self.arm = None
        self._lock = threading.Lock()
        if low_level == "motion":
            from .drivers.twin import TwinArm
            self.arm = TwinArm(self.world, seed=seed)
            self.arm.connect()
        self.video = None                  # (cv2.VideoWriter, Camera) while --video records
        self._last_state = 0.0
        self._frames = 0
        self.hw, self.scene_source = None, scene_source
        if hw is not None:       # a real arm: the gate dry-runs on this twin, the twin follows the arm
            from .drivers.safety import TwinMirror
            self.hw = TwinMirror(hw, self.arm)
            self.hw.sync()
        bus.subscribe(ESTOP, self._on_estop)
        bus.serve(RPC_SCAN, self.scan)
        bus.serve(RPC_EXECUTE, self.execute)
        bus.declare_alive("twin")

    def _on_estop(self, msg: EStop, key):
        # only latch here (zenoh's thread): the stepping thread stops the arm within one period
        self.estopped.set()
        if self.arm is not None:
            from .drivers.base import ErrorCode
            self.arm.error = ErrorCode.ESTOP

    def scan(self, _msg) -> SceneMsg:
        """The first scan goes through perception (the twin's RealSense, ArUco markers); later
        ones read the twin's state: mid-build, placed blocks cover each other's markers, and a
        dry run's closed loop designs from the scene as it really is."""
        if self.hw is not None:
            with self._lock:
                scene = self.scene_source()
                scene.joints = list(map(float, self.hw.state().joints))
                self.world.load_scene(scene, redraw_restitution=False)
                self.hw.sync()
                return SceneMsg.of(scene, stage="scan", source="xarm")
        with self._lock:
            self.scans += 1
            if self.scan_mode == "perception" and self.scans == 1:
                from .perception import scan_twin
                scene, report = scan_twin(self.world, seed=self.seed)
                errs = [b for b in report["blocks"] if "centre_mm" in b]
                scene.meta["perception_vs_truth"] = dict(
                    gap_mm=round(report["gap_mm"], 3),
                    max_centre_mm=round(max((b["centre_mm"] for b in errs), default=0.0), 3),
                    max_length_mm=round(max((b["length_mm"] for b in errs), default=0.0), 3))
                return SceneMsg.of(scene, stage="scan", source="perception")
            return SceneMsg.of(self.world.read_scene(), stage="scan", source="ground_truth")

    def execute(self, traj: TrajectoryMsg) -> Status:
        if self.hw is not None:
            return self._execute_hw(traj)
        if self.estopped.is_set():
            raise Fault("twin: e-stopped; nothing executed")
        with self._lock:
            t0 = time.monotonic()
            if traj.mode == "teleport":
                i, y, z, theta = traj.target
                self.world.teleport(int(i), (1.3, y, z), (math.sin(theta / 2), 0, 0, math.cos(theta / 2)))
                self.world.settle()
                self._frame()
            else:
                from .drivers.base import execute_plan
                from .planner.service import ExecutablePlan
                self.arm.on_step = self._publish_state
                res = execute_plan(self.arm, ExecutablePlan(traj))
                if self.estopped.is_set():
                    raise Fault("twin: e-stop during execution; the arm stopped")
                if not res.ok:    # the twin was restored: the step is a no-op
                    return Status(stage="execute_failed", step=traj.step, elapsed=time.monotonic() - t0,
                                  detail=res.why)
            return Status(stage="executed", step=traj.step, elapsed=time.monotonic() - t0)

    def _execute_hw(self, traj: TrajectoryMsg) -> Status:
        from .drivers.base import DriverError
        if traj.mode == "teleport":
            raise Fault("xarm: --low-level teleport cannot move a real arm")
        if self.estopped.is_set():
            raise Fault("xarm: e-stopped; nothing executed")
        with self._lock:
            t0 = time.monotonic()
            why = self._dry_run_whole(traj)
            if why:               # nothing has moved: a failed plan, the designer is asked again
                return Status(stage="execute_failed", step=traj.step, elapsed=time.monotonic() - t0,
                              detail=f"twin dry run of the whole pick-and-place: {why}")
            self.hw.on_step = self._publish_state
            try:
                self.hw.execute_msg(traj, stop=self.estopped)
            except DriverError as e:          # a real arm cannot undo: a fault, the arm stopped
                raise Fault(f"xarm: {e}") from None
            return Status(stage="executed", step=traj.step, elapsed=time.monotonic() - t0)

    def _dry_run_whole(self, traj: TrajectoryMsg) -> str | None:
        """Play the whole pick-and-place in the twin first, then put the twin back. The gate
        dry-runs each segment again before it reaches the arm, but a segment refused half-way
        (after the grasp) would leave a block in the gripper; refused here, nothing moved."""
        from .drivers.base import execute_plan
        from .planner.service import ExecutablePlan
        arm = self.arm
        snap = arm.save()
        on_step, arm.on_step = arm.on_step, None
        try:
            res = execute_plan(arm, ExecutablePlan(traj))
        finally:
            arm.on_step = on_step
            arm.restore(snap)
            arm.discard(snap)
        return None if res.ok else res.why

    def start_video(self, path: str, fps: float = 10.0):
        """Render the build from a twin camera into an MP4 (every 1/fps s of twin time)."""
        import cv2
        from .sim_twin.world import Camera
        v = self.world.read_scene().valley_y
        cam = Camera(eye=(2.1, v - 0.6, 0.75), target=(1.3, v, 0.15), width=480, height=360)
        writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"mp4v"), fps, (cam.width, cam.height))
        if not writer.isOpened():
            raise Fault(f"--video {path}: OpenCV cannot write an MP4 here")
        self.video = (writer, cam, max(1, int(round(100.0 / fps))))
        self._frame()

    def _frame(self):
        if self.video is not None:
            writer, cam, _ = self.video
            writer.write(self.world.render(cam)[0][..., ::-1].copy())

    def stop_video(self):
        if self.video is not None:
            for _ in range(10):        # hold the last picture for a second
                self._frame()
            self.video[0].release()
            self.video = None

    def _publish_state(self, state):
        if self.video is not None:
            self._frames += 1
            if self._frames % self.video[2] == 0:
                self._frame()
        # at most STATE_HZ on the wall clock: the twin plays faster than real time, and its
        # 100 Hz of twin time would flood the bus and the recorder (a real arm is real time)
        now = time.monotonic()
        if now - self._last_state < 1.0 / STATE_HZ:
            return
        self._last_state = now
        self.bus.publish(ARM_STATE, ArmState(t=time.time(), q=list(map(float, state.joints)),
                                             qd=list(map(float, state.velocities)), gripper=float(state.gripper),
                                             error_code=int(state.error_code), warn_code=int(state.warning_code)))
