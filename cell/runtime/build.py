"""A build, assembled: bus, recorder, the components (all in this process unless they are
served elsewhere), the controller, and what the operator gets back."""
from __future__ import annotations

import dataclasses
import sys
import time
from dataclasses import dataclass, field

from cell.core.options import flag
from cell.core.scene import Scene
from cell.runtime.controller import Controller, Report

# what `cell build` designs with unless told otherwise: the search with K proposals per step and
# this budget per bridge (docs/search.md measures it as the "build default" row)
DEFAULT_SEARCH_K = 16
DEFAULT_BUDGET_S = 30.0


@dataclass
class BuildResult:
    report: Report
    recording: str | None
    render: object = None          # rgb array of the finished build
    recorder_cpu_s: float | None = None   # CPU the recorder itself spent (cell bench bus)
    recorded_messages: int = 0             # messages the recorder wrote

    @property
    def verified(self) -> bool:
        return self.report.verified

    def summary(self) -> str:
        r = self.report
        head = ("bridge built and verified" if r.verified else
                f"fault: {r.fault}" if r.fault else
                "stopped by the operator, bridge not verified" if r.stopped else
                "finished, bridge not verified: the designer has nothing left to place" if r.nothing_left else
                "finished, bridge not verified")
        out = (f"{head}: {r.steps} design steps, {r.moves} moves, {r.plan_failures} failed plans, "
               f"{r.elapsed:.1f} s")
        if r.sources:
            import collections

            from cell.runtime.replay import designer_of
            counts = collections.Counter(designer_of(s) for s in r.sources)
            out += " (moves by designer: " + ", ".join(f"{d} {n}" for d, n in counts.items()) + ")"
        if self.recording:
            out += f"\nrecording: {self.recording}"
        return out

    def save_render(self, path):
        if self.render is None:
            return
        import cv2
        cv2.imwrite(str(path), self.render[..., ::-1])


def live_display(stage, step, elapsed, detail):
    if sys.stderr.isatty():
        print(f"\r\x1b[K[{elapsed:6.1f} s] step {step:2d}  {stage:8s} {detail[:60]}", end="", file=sys.stderr,
              flush=True)
    else:
        print(f"[{elapsed:6.1f} s] step {step:2d}  {stage:8s} {detail}", file=sys.stderr, flush=True)


def _connect_xarm(ip, low_level, serve_local, config, speed, yes):
    """The real arm behind the safety gate, connected (its codes read) before any camera opens."""
    from cell.core.config import load_config
    from cell.core.errors import Fault, UsageError
    from cell.drivers.safety import SafetyGate
    from cell.drivers.xarm import XArmDriver, XArmError
    if low_level != "motion":
        raise UsageError("--arm xarm: only --low-level motion moves a real arm")
    if "twin" not in serve_local:
        raise UsageError("--arm xarm: the twin component runs with the arm (no --remote twin)")
    cfg = config if config is not None else load_config()
    hw = XArmDriver.from_config(cfg, ip=ip, speed=speed, gate=SafetyGate(cfg, speed=speed, yes=yes))
    try:
        hw.connect()
    except XArmError as e:
        raise Fault(f"xarm {ip}: {e.detail or e}") from None
    return hw


def camera_choice(camera: str | None, arm: str, ip: str | None, config) -> str:
    """The camera a build reads: --camera, else the twin's (twin builds), else the emulator's
    camera port at --ip when it serves one, else the config's (a RealSense)."""
    if camera:
        return camera
    if arm != "xarm":
        return "twin"
    from cell.emulator.camera import CAMERA_PORT, emulator_has_camera
    if emulator_has_camera(ip or config.arm.ip, CAMERA_PORT):
        return "emulator"
    return config.camera.source if config.camera.source != "twin" else "realsense"


def camera_source(choice: str, twin, hw, ip: str | None, config, mount):
    """The camera node's source for a choice (twin | emulator | realsense[:SERIAL] | FILE)."""
    from cell.runtime.camera_node import EmulatorCameraSource, RealSenseCameraSource, TwinCameraSource
    if choice == "twin":
        return TwinCameraSource(twin, mount)
    if choice == "emulator":
        return EmulatorCameraSource(ip or config.arm.ip)
    joints = (lambda: list(map(float, hw.state().joints))) if hw is not None else (lambda: [0.0] * 7)
    if choice.startswith("realsense"):
        serial = choice.split(":", 1)[1] if ":" in choice else None
        return RealSenseCameraSource(joints, serial=serial, expect=config.camera.hand_eye.intrinsics)
    return RealSenseCameraSource(joints, file=choice, expect=config.camera.hand_eye.intrinsics)


@dataclass
class BuildOptions:
    """How one build runs: what designs, what moves, what is recorded. The `flag(...)` fields are
    `cell build`'s flags (cell/core/options.py), with these defaults."""
    policy: str                            # policy folder (unused by the scripted designer)
    designer: str = "policy"               # policy | search | scripted
    search: int = field(default=DEFAULT_SEARCH_K, metadata=flag(
        "--search", type=int, metavar="K",
        help="simulate K candidate instructions per step in the twin and keep the best "
             f"(default {DEFAULT_SEARCH_K}; 1 = the paper's open-loop designer)"))
    budget: float = field(default=DEFAULT_BUDGET_S, metadata=flag(
        "--budget", type=float, metavar="S", help=f"design search budget per bridge, s (default {DEFAULT_BUDGET_S:g})"))
    refine: int = field(default=0, metadata=flag(
        "--refine", type=int, metavar="N",
        help="try each binned instruction at up to N poses inside its bin in the twin and send the best "
             "(designer/refine.py; default 0: the paper's grid)"))
    scripted_anchor: bool | str | None = None   # the search's scripted plan (None: by designer and low level)
    plan_check: bool = True                # the search asks the planner for every placement it keeps
    low_level: str = field(default="motion", metadata=flag(
        "--low-level", choices=["teleport", "motion"],
        help="carry instructions out by motion planning (default) or by teleport"))
    arm: str = "twin"                      # twin | xarm
    ip: str | None = field(default=None, metadata=flag("--ip", help="the arm's controller address (with --arm xarm)"))
    yes: bool = field(default=False, metadata=flag(
        "--yes", action="store_true", help="do not ask the operator to confirm motion on hardware"))
    speed: float = field(default=0.3, metadata=flag("--speed", type=float, help="speed scale on hardware (0-1]"))
    step: bool = field(default=False, metadata=flag(
        "--step", action="store_true", help="show each planned move (with the twin's dry run of it) and wait "
        "for the operator: yes, skip it (the designer is asked again) or stop"))
    approve: object = None                 # --step's prompt: (step, ins, traj, dry run) -> yes | skip | stop
    live: int | None = field(default=None, metadata=flag(
        "--live", type=int, nargs="?", const=8765, metavar="PORT",
        help="serve the build's channels live to the Foxglove app (WebSocket, default port 8765; "
             "docs/foxglove-layout.json)"))
    continues: object = None               # a runtime.continuation.Continuation (cell build --continue)
    live_host: str = field(default="127.0.0.1", metadata=flag(
        "--live-host", metavar="ADDR", help="the address --live listens on (default: loopback only)"))
    config: object = None                  # CellConfig (None: the packaged one)
    config_file: str = ""                  # where it was read from (the recording names it)
    serve_local: tuple = ("designer", "planner", "twin")   # the rest are served elsewhere on the bus
    camera: str | None = field(default=None, metadata=flag(
        "--camera", metavar="SOURCE",
        help="twin (the twin's default), emulator (the camera port of `cell emulate xarm`), "
             "realsense[:SERIAL] or a recorded .bag/.db3; with --arm xarm the default is the "
             "controller's camera port when it serves one, else the config's camera"))
    scan: str = field(default="perception", metadata=flag(
        "--ground-truth", action="store_true", convert=lambda gt: "ground_truth" if gt else "perception",
        help="(twin only) skip the camera: every scan reads the twin's state (fast dry runs; the "
             "recording says so)"))
    seed: int = 0
    max_steps: int = 30
    gui: bool = field(default=False, metadata=flag("--gui", action="store_true"))
    record: bool = True
    out: str | None = field(default=None, metadata=flag("--out", help="recording file (.mcap)"))
    video: str | None = field(default=None, metadata=flag(
        "--video", metavar="FILE.mp4", help="render the build from a twin camera into an MP4"))
    display: object = live_display         # progress callback (None: quiet)


def _designer_node(bus, o: BuildOptions):
    """With the motion generator the search asks the planner for every placement it keeps (a
    placement that stands in simulation may not plan), and tries the scripted plan first."""
    from cell.runtime.designer_node import DesignerService
    anchor = o.scripted_anchor
    if anchor is None:
        anchor = (o.designer == "search") and ("first" if o.low_level == "motion" else True)
    feasible = None
    if o.low_level == "motion" and o.designer != "scripted" and (o.search > 1 or o.refine) and o.plan_check:
        from cell.planner.service import PlanCheck
        feasible = PlanCheck(seed=o.seed, link_pad=_link_pad(o))
    return DesignerService(bus, o.policy, scripted=(o.designer == "scripted"), search_k=o.search,
                           search_budget=o.budget, seed=o.seed, feasible=feasible, scripted_anchor=anchor,
                           refine=o.refine)


def _link_pad(o: BuildOptions) -> float:
    """The planner's margin round every link: the real arm's Cartesian tracking bound; the
    twin's arm follows its plan."""
    from cell.planner.robot import LINK_PAD
    return LINK_PAD if o.arm == "xarm" else 0.0


def run_build(scene: Scene, opts: BuildOptions, bus=None) -> BuildResult:
    """Build `scene` as `opts` says; `bus`: an open Bus to use (default: one opened from the config).

    Long: it starts the build's parts in the order they depend on each other (arm, live view,
    recorder, twin, camera, planner, designer, controller) and closes them in reverse in one
    `finally`; split, the half-started state would pass between functions."""
    o = opts
    from cell.designer.policy_file import load_policy
    from cell.runtime.bus import Bus
    from cell.runtime.planner_node import PlannerService
    from cell.runtime.recorder import Recorder
    from cell.runtime.twin_node import serve_twin
    # validated in full before anything is recorded or moved
    if o.designer not in ("policy", "search", "scripted"):
        raise ValueError(f"designer: policy, search or scripted, got {o.designer!r}")
    card = load_policy(o.policy)[1] if o.designer != "scripted" else {"name": "scripted"}
    from cell.core.config import load_config
    from cell.core.xarm7 import mount_matrix
    cfg = o.config if o.config is not None else load_config()
    mount = mount_matrix(cfg.camera.hand_eye)
    if o.scan == "ground_truth" and o.arm == "xarm":
        raise ValueError("ground-truth scans are the twin's alone")
    hw = None
    if o.arm == "xarm":
        from cell.core.config import require_secure
        # a bus that listens beyond loopback with a real arm: mTLS and access control, or no start
        require_secure(getattr(bus, "bus_config", None) or cfg, real_arm=True)
        hw = _connect_xarm(o.ip, o.low_level, o.serve_local, o.config, o.speed, o.yes)
    bus = bus or Bus.open(o.config)
    rec = live = None
    services = []
    scanner = None
    try:
        camera = camera_choice(o.camera, o.arm, o.ip, cfg) if o.scan == "perception" else None
        if o.live is not None:          # the recorder's channels, served live as they are written
            from cell.runtime.live import LiveView
            live = LiveView(o.live, o.live_host).advertise(bus.cell_id)
        if o.record or live is not None:
            rec = Recorder(bus, o.out, sinks=[live] if live else (), run=dict(
                task=scene.to_dict(), policy=card, seed=o.seed, low_level=o.low_level, arm=o.arm,
                scan=(f"perception: every scan through the hand camera ({camera})" if camera else
                      "ground truth: every scan reads the twin's state (--ground-truth), no camera"),
                camera=camera, hand_eye=dict(source=cfg.camera.hand_eye.source, mount=mount.tolist()),
                designer=o.designer, policy_path=str(o.policy or ""), physics="twin",
                cell_config=dict(file=o.config_file, tasks=dataclasses.asdict(cfg.tasks)),
                continues=o.continues.path if o.continues else "")).start()
        if "twin" in o.serve_local:
            twin, _ = serve_twin(bus, scene, low_level=o.low_level, gui=o.gui, seed=o.seed, hw=hw)
            services.append(twin)
            from cell.runtime.camera_node import CameraNode
            source = camera_source(camera, twin, hw, o.ip, cfg, mount) if camera else None
            services.append(CameraNode(bus, source, twin=twin if hw is None else None))
        if camera:
            from cell.runtime.scanner import Scanner
            scanner = Scanner(None, mount)
        if "planner" in o.serve_local:
            services.append(PlannerService(bus, low_level=o.low_level, seed=o.seed, link_pad=_link_pad(o)))
        if "designer" in o.serve_local:
            services.append(_designer_node(bus, o))
        if o.video and "twin" in o.serve_local:
            twin.start_video(o.video)
        ctl = Controller(bus, display=o.display, max_steps=o.max_steps, scanner=scanner,
                         speed=o.speed if o.arm == "xarm" else None, approve=o.approve, continues=o.continues)
        report = ctl.run()
        if o.video and "twin" in o.serve_local:
            twin.stop_video()
        if o.display and sys.stderr.isatty():
            print(file=sys.stderr)
        render = None
        if "twin" in o.serve_local:
            from cell.sim_twin.world import Camera
            v = scene.valley_y
            render = twin.world.render(Camera(eye=(2.1, v - 0.6, 0.75), target=(1.3, v, 0.15)))[0]
        return BuildResult(report, str(rec.path) if rec else None, render, rec.cpu_s if rec else None,
                           rec.count if rec else 0)
    finally:
        if hw is not None:
            hw.close()
        for svc in services:
            if hasattr(svc, "close"):
                svc.close()
        if rec:
            time.sleep(0.2)        # let the last messages arrive
            rec.close()
        if live is not None:
            live.close()
        bus.close()
