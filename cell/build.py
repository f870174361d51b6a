"""A build, assembled: bus, recorder, the components (all in this process unless they are
served elsewhere), the controller, and what the operator gets back."""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass

from .controller import Controller, Report
from .scene import Scene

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
                f"fault: {r.fault}" if r.fault else "finished, bridge not verified")
        out = (f"{head}: {r.steps} design steps, {r.moves} moves, {r.plan_failures} failed plans, "
               f"{r.elapsed:.1f} s")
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
    """The real arm behind the safety gate; the scene comes from the world the arm acts in
    (today: an emulator's scene port; a live camera scan once the scan poses are reachable)."""
    from .config import load_config
    from .drivers.safety import SafetyGate
    from .drivers.xarm import XArmDriver, XArmError
    from .emulator import fetch_scene
    from .errors import Fault, UsageError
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
    try:
        fetch_scene(ip or cfg.arm.ip, timeout=1.0)
    except OSError:
        hw.close()
        raise UsageError("--arm xarm: no scene source: a live camera scan is not wired to the arm yet "
                         "(an emulator serves its world on its scene port)") from None
    return hw, (lambda: fetch_scene(ip or cfg.arm.ip))


def run_build(scene: Scene, policy: str, arm: str = "twin", ip: str | None = None, low_level: str = "motion",
              out: str | None = None, gui: bool = False, seed: int = 0, yes: bool = False, speed: float = 0.3,
              designer: str = "policy", config=None, serve_local=("designer", "planner", "twin"),
              display=live_display, bus=None, record: bool = True, max_steps: int = 30,
              scan: str = "perception", search: int = 1, budget: float = 30.0,
              video: str | None = None, plan_check: bool = True,
              scripted_anchor: bool | str | None = None) -> BuildResult:
    from .bus import Bus
    from .components import DesignerService, PlannerService, TwinService
    from .designer.policy_file import load_policy
    from .recorder import Recorder
    # validated in full before anything is recorded or moved
    if designer not in ("policy", "search", "scripted"):
        raise ValueError(f"designer: policy, search or scripted, got {designer!r}")
    card = load_policy(policy)[1] if designer != "scripted" else {"name": "scripted"}
    hw = scene_source = None
    if arm == "xarm":
        hw, scene_source = _connect_xarm(ip, low_level, serve_local, config, speed, yes)
    bus = bus or Bus.open(config)
    rec = None
    services = []
    try:
        if record:
            rec = Recorder(bus, out, run=dict(task=scene.to_dict(), policy=card, seed=seed, low_level=low_level,
                                              arm=arm, scan=("perception (the twin's camera) for the first scan, then the twin's state"
                                                                if scan == "perception" else "ground truth of the twin"),
                                              designer=designer, physics="twin")).start()
        if "twin" in serve_local:
            twin = TwinService(bus, scene, low_level=low_level, gui=gui, seed=seed, scan=scan, hw=hw,
                               scene_source=scene_source)
            services.append(twin)
        if "planner" in serve_local:
            services.append(PlannerService(bus, low_level=low_level, seed=seed))
        if "designer" in serve_local:
            # with the motion generator the search asks the planner for every placement it keeps
            # (a placement that stands in simulation may not plan), and tries the scripted plan first
            if scripted_anchor is None:
                scripted_anchor = (designer == "search") and ("first" if low_level == "motion" else True)
            feasible = None
            if low_level == "motion" and designer != "scripted" and search > 1 and plan_check:
                from .planner.service import PlanCheck
                feasible = PlanCheck(seed=seed)
            services.append(DesignerService(bus, policy, scripted=(designer == "scripted"), search_k=search,
                                            search_budget=budget, seed=seed, feasible=feasible,
                                            scripted_anchor=scripted_anchor))
        if video and "twin" in serve_local:
            twin.start_video(video)
        ctl = Controller(bus, display=display, max_steps=max_steps)
        report = ctl.run()
        if video and "twin" in serve_local:
            twin.stop_video()
        if display and sys.stderr.isatty():
            print(file=sys.stderr)
        render = None
        if "twin" in serve_local:
            from .sim_twin.world import Camera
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
        bus.close()
