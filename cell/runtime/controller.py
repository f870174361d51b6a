"""The cell controller: an explicit state machine over the bus.

    idle -> scan -> design -> plan -> execute -> verify -> next (back to scan) | done | failed

Every stage has a timeout; the execute stage's follows the trajectory (`execute_timeout`: its
duration at the arm's speed, x1.5, + 30 s, counted from the arm's first state, so the gate's
checks and the operator's prompt before the motion do not count). A plan that fails asks the designer again (the paper's no-op: the
step counts, nothing moves). An e-stop or a component whose liveliness token disappears
ends the build as a fault: no further arm command is sent. The verifier judges the scanned
Scene by the skyline test (a world built from the scene, no physics step).
"""
from __future__ import annotations

import enum
import threading
import time
from dataclasses import dataclass, field

from cell.core.errors import Fault
from cell.core.messages import (
    ARM_STATE,
    ESTOP,
    INSTRUCTION,
    SCENE,
    STATUS,
    TRAJECTORY,
    VERDICT,
    EStop,
    LogMsg,
    SceneMsg,
    Status,
    Verdict,
)
from cell.core.scene import Scene

MAX_STEPS = 30
# A scanned bridge whose deck has a hole this close to a success-test ray is standing as
# measured, but a block a few millimetres from its estimate (the scans' p95 on deck blocks is
# about 2-3 mm) would put the ray into the hole: a spare block is laid over such a hole before
# the bridge is called verified, at most COVER_TRIES times.
COVER_MARGIN = 0.0025
COVER_TRIES = 3


class Stage(str, enum.Enum):
    IDLE = "idle"
    SCAN = "scan"
    DESIGN = "design"
    PLAN = "plan"
    EXECUTE = "execute"
    VERIFY = "verify"
    NEXT = "next"
    DONE = "done"
    FAILED = "failed"


# the design search's own budget is 30 s of proposals per bridge, then it finishes its best branch
# and the planner checks what it keeps: the stage waits for that with room to spare
TIMEOUTS = {Stage.SCAN: 20.0, Stage.DESIGN: 120.0, Stage.PLAN: 60.0, Stage.EXECUTE: 120.0}
EXECUTE_FACTOR, EXECUTE_MARGIN = 1.5, 30.0   # the execute budget: duration / speed x 1.5 + 30 s
PRE_MOTION = 600.0     # s from rpc/execute to the arm's first state: the gate's checks, the operator's prompt
MOVING_GAP = 10.0      # s: arm states this recent mean the arm still moves (speed unknown: the budget waits)
BUS_WAIT = 24 * 3600.0  # s: the bus request itself; the budget above decides


def execute_timeout(traj, speed: float = 1.0) -> float:
    """The execute stage's budget for one TrajectoryMsg: its own duration (t[-1]) at `speed`
    (the safety gate's time scale on hardware; 1 for the twin), x EXECUTE_FACTOR, + EXECUTE_MARGIN."""
    t = getattr(traj, "t", None) or [0.0]
    return max(0.0, float(t[-1])) / speed * EXECUTE_FACTOR + EXECUTE_MARGIN


@dataclass
class Report:
    verified: bool = False
    steps: int = 0
    moves: int = 0
    plan_failures: int = 0
    fault: str | None = None
    stages: list = field(default_factory=list)      # (stage, step, seconds)
    elapsed: float = 0.0
    final_scene: Scene | None = None
    final_verdict: Verdict | None = None           # the verifier's last word on final_scene
    truth_verified: bool | None = None             # the same test on the truth, where one exists
    scans: list = field(default_factory=list)      # per scan: step, views, seconds, perception error
    nothing_left: bool = False                     # ended on the designer's no-op, the bridge not standing
    answers: list = field(default_factory=list)    # --step: (step, block id, answer) per planned move
    stopped: bool = False                          # --step: the operator stopped the build
    covers: int = 0                                # spare blocks laid over holes near a ray
    sources: list = field(default_factory=list)    # the source of each executed instruction


def _error_summary(report: dict | None) -> dict | None:
    """Per-scan perception error from perception.compare's report: per block, centre mm,
    in-plane angle deg and length mm; and the blocks missing."""
    if not report:
        return None
    errs = [b for b in report.get("blocks", []) if "centre_mm" in b]
    return {"missing": len(report.get("missing", [])),
            **{k: [round(b[k], 4) for b in errs] for k in ("centre_mm", "angle_deg", "length_mm", "length_signed_mm")}}


def verify(scene: Scene) -> Verdict:
    """The skyline verdict of a scene as it is (docs/reference.md §1.5)."""
    return _judge(scene)[0]


def holes_near_rays(scene: Scene, margin: float = COVER_MARGIN) -> list:
    """[(low, high) y] of the deck's holes within `margin` of a ray that still hits."""
    return _judge(scene, margin)[1]


def _judge(scene: Scene, margin: float | None = None):
    """(verdict, holes near rays: only for a bridge that stands, with a margin) from one world."""
    from cell.sim_twin.world import FAST, World
    w = World(scene, FAST, full=False)
    try:
        heights, counts = w.skyline()
        holes = w.holes_near_rays(margin) if margin and counts.all() else []
    finally:
        w.close()
    return Verdict(success=bool(counts.all()), skyline=[round(float(h), 4) for h in heights]), holes


class Controller:
    def __init__(self, bus, required=("designer", "planner", "twin"), max_steps: int = MAX_STEPS,
                 display=None, timeouts=None, scanner=None, speed: float | None = None, approve=None,
                 continues=None):
        self.bus = bus
        # a continued build (runtime/continuation.py): the first scan must match its last scene,
        # and the blocks already in place stay there
        self.continues = continues
        # --step: approve(step, instruction, trajectory, dry_run_detail) -> "yes" | "skip" | "stop",
        # asked before each planned move runs
        self.approve = approve
        # the arm's speed scale (the safety gate's; None: unknown, the execute budget assumes 1 and
        # waits while the arm still reports motion); an explicit timeouts[EXECUTE] replaces the budget
        self.speed = speed
        self._fixed_execute = Stage.EXECUTE in (timeouts or {})
        self._arm_seen = 0.0                   # monotonic time of the last arm state
        # perception scans (runtime/scanner.py): the arm moves the camera, the camera node
        # captures; None: rpc/scan answers (the twin's ground truth, --ground-truth)
        self.scanner = scanner
        if scanner is not None:
            scanner.request = lambda suffix, msg: self._request(
                Stage.EXECUTE if suffix == "rpc/execute" else Stage.SCAN, suffix, msg)
        self.required = set(required)
        self.max_steps = max_steps
        self.display = display
        self.timeouts = {**TIMEOUTS, **(timeouts or {})}
        self.stage = Stage.IDLE
        self.alive: set = set()
        self.lost: list = []
        self.estop: str | None = None
        self._changed = threading.Event()
        bus.watch_alive(self._on_alive)
        bus.subscribe(ESTOP, self._on_estop)
        bus.subscribe(ARM_STATE, self._on_arm_state)
        bus.declare_alive("controller")

    def _ask(self, step: int, ins, traj, rep: Report) -> str:
        """The operator's answer to one planned move, after the twin's dry run of it; the answer
        goes into the recording (the log) and the report."""
        from cell.runtime.rpc import RPC_DRY_RUN
        dry = self._request(Stage.PLAN, RPC_DRY_RUN, traj)
        answer = self.approve(step, ins, traj, dry.detail)
        if answer not in ("yes", "skip", "stop"):
            answer = "stop"                        # anything else is no approval
        rep.answers.append((step, ins.block_id, answer))
        self.bus.publish("log", LogMsg(level="info", source="operator",
                                       text=f"step {step}: {answer} (block {ins.block_id} -> y {ins.y:.3f} "
                                            f"z {ins.z:.3f}; the twin's dry run: {dry.detail})"))
        return answer

    # -- events from the bus ---------------------------------------------------------------------
    def _on_alive(self, component, alive):
        if alive:
            self.alive.add(component)
        else:
            self.alive.discard(component)
            if component in self.required:
                self.lost.append((component, time.monotonic()))
        self._changed.set()

    def _on_arm_state(self, msg, key):
        self._arm_seen = time.monotonic()

    def _on_estop(self, msg: EStop, key):
        self.estop = (msg.reason or "").strip() or "e-stop (no reason given)"   # whatever its fields say
        self._changed.set()

    def _check(self):
        if self.estop is not None:
            raise Fault(f"e-stop: {self.estop}")
        if self.lost:
            name = self.lost[0][0]
            raise Fault(f"component '{name}' went away (liveliness lost) during {self.stage.value}; "
                        f"no further arm command sent")

    # -- the state machine -----------------------------------------------------------------------
    def wait_for_components(self, timeout: float = 15.0):
        end = time.monotonic() + timeout
        while not self.required <= self.alive:
            if time.monotonic() > end:
                missing = ", ".join(sorted(self.required - self.alive))
                raise Fault(f"components not on the bus after {timeout:g} s: {missing}")
            self._changed.wait(0.05)
            self._changed.clear()

    def _enter(self, stage: Stage, step: int, t0: float, detail: str = ""):
        self._check()
        self.stage = stage
        self.bus.publish(STATUS, Status(stage=stage.value, step=step, elapsed=time.monotonic() - t0, detail=detail))
        if self.display:
            self.display(stage.value, step, time.monotonic() - t0, detail)

    def _request(self, stage: Stage, suffix: str, msg):
        """A request that also gives up when a required component disappears meanwhile; an
        execute's time follows its trajectory (`_execute_overdue`)."""
        out, err = [], []
        derived = stage == Stage.EXECUTE and not self._fixed_execute
        wait = BUS_WAIT if derived else self.timeouts[stage]

        def call():
            try:
                out.append(self.bus.request(suffix, msg, timeout=wait))
            except Exception as e:
                err.append(e)
        clock = dict(asked=time.monotonic(), moving=None)
        th = threading.Thread(target=call, daemon=True)
        th.start()
        while th.is_alive():
            th.join(0.05)
            self._check()
            if derived:
                self._execute_overdue(msg, clock)
        if err:
            raise err[0] if isinstance(err[0], Fault) else Fault(f"{stage.value}: {err[0]}")
        return out[0]

    def _execute_overdue(self, traj, clock: dict):
        """Fault when an execute outlives its budget (`execute_timeout`), counted from the arm's
        first state after the request (before it: PRE_MOTION for the gate and the prompt)."""
        now, seen = time.monotonic(), self._arm_seen
        if clock["moving"] is None and seen >= clock["asked"]:
            clock["moving"] = seen
        if clock["moving"] is None:
            if now - clock["asked"] > PRE_MOTION:
                raise Fault(f"execute: the arm did not start within {PRE_MOTION:.0f} s of the request")
            return
        budget = execute_timeout(traj, self.speed or 1.0)
        if now - clock["moving"] <= budget:
            return
        if self.speed is None and now - seen < MOVING_GAP:
            return                                  # speed unknown and the arm still moves
        speed = f"{self.speed:.0%}" if self.speed else "an unknown"
        raise Fault(f"execute: not done {budget:.0f} s after the arm started ({traj.t[-1] if traj.t else 0:.1f} s "
                    f"of trajectory at {speed} speed, x{EXECUTE_FACTOR:g} + {EXECUTE_MARGIN:.0f} s)")

    @staticmethod
    def _partial(scene: Scene) -> bool:
        return len(scene.meta.get("scan", {}).get("views", ())) < 4

    def _scan_whole(self, step: int, scene: Scene, refused, rep, margin: float | None) -> tuple:
        """The whole table seen again (the prior for hidden markers) -> (scene, its verdict, its
        holes near rays)."""
        scene = self.scanner.scan(step, prior=scene, full=True)
        scene.meta.update(step=step, refused=list(refused))
        self.bus.publish(SCENE, SceneMsg.of(scene, stage="scan", source="perception"))
        rep.scans.append(dict(step=step, **scene.meta.get("scan", {}),
                              error=_error_summary(scene.meta.get("perception_vs_truth"))))
        return (scene, *_judge(scene, margin))

    def _verdict_on_whole(self, step: int, scene: Scene, refused, rep) -> tuple:
        """The last verdict, on the whole table seen again -> (scene, verdict); published."""
        scene, verdict, _ = self._scan_whole(step, scene, refused, rep, None)
        verdict.step = step
        self.bus.publish(VERDICT, verdict)
        rep.final_scene, rep.final_verdict = scene, verdict
        return scene, verdict

    def run(self) -> Report:
        """scan -> design -> plan -> execute -> verify, step after step, to a verdict or a fault.

        Long: the state machine reads top to bottom, one stage after the other, as the
        recording shows them; split, its stages would pass the step's state around."""
        rep = Report()
        t0 = time.monotonic()
        try:
            self.wait_for_components()
            refused: list[int] = []
            expected, focus_y = None, None        # what the next scan expects, and where it looks
            if self.continues is not None:
                # the recording's last scene: a standing pier's length cannot be measured from
                # above, and a marker a deck now covers is kept where depth agrees with it
                expected = self.continues.start
            for step in range(self.max_steps + 1):   # step: the design step being carried out
                rep.steps = step
                self._enter(Stage.SCAN, step, t0)
                ts = time.monotonic()
                if self.scanner is not None:
                    scene = self.scanner.scan(step, prior=expected, focus_y=focus_y,
                                              full=step == 0 and expected is not None)
                    scan = SceneMsg.of(scene, stage="scan", source="perception")
                    rep.scans.append(dict(step=step, **scene.meta.get("scan", {}),
                                          error=_error_summary(scene.meta.get("perception_vs_truth"))))
                else:
                    scan = self._request(Stage.SCAN, "rpc/scan", None)
                    scene = scan.to_scene()
                focus_y = None
                if self.continues is not None:
                    if step == 0:             # the table as it stands: the recording's, and what is in place
                        from cell.runtime.continuation import check_matches, placed_in
                        c = self.continues
                        check_matches(c.last, scene, c.pending)
                        c.placed = placed_in(c.task, scene)
                        self.bus.publish("log", LogMsg(level="info", source="controller", text=(
                            f"continuing {c.path}: block(s) {', '.join(map(str, c.placed)) or 'none'} in place stay")))
                    scene.meta["placed"] = list(self.continues.placed)
                scene.meta["step"] = step
                # blocks whose moves the planner or the twin refused since the last move: a
                # refusal leaves the scene as it was, and the designer would repeat itself
                scene.meta["refused"] = list(refused)
                self.bus.publish(SCENE, SceneMsg.of(scene, stage="scan", source=scan.source))
                rep.stages.append((Stage.SCAN.value, step, time.monotonic() - ts))
                margin = COVER_MARGIN if self.scanner is not None and rep.covers < COVER_TRIES else None
                verdict, holes = _judge(scene, margin)
                if verdict.success and not holes and self.scanner is not None and self._partial(scene):
                    # standing in a partial scan: judged on the whole table, seen again
                    scene, verdict, holes = self._scan_whole(step, scene, refused, rep, margin)
                verdict.step = step
                self.bus.publish(VERDICT, verdict)
                rep.final_scene, rep.final_verdict = scene, verdict
                expected = scene
                truth = getattr(self.scanner, "truth", None)
                if truth is not None:              # judged on the estimate; the truth's beside it
                    tv = verify(Scene.from_dict(truth))
                    tv.step, tv.judged_on = step, "truth"
                    self.bus.publish(VERDICT, tv)
                    rep.truth_verified = tv.success
                if holes:         # a cover first; the whole table is scanned for the verdict after it
                    scene.meta["cover"] = [list(h) for h in holes]
                    self.bus.publish("log", LogMsg(level="info", source="controller", text=(
                        "standing as scanned, but the deck's hole at y " + ", ".join(
                            f"{(a + b) / 2:.3f}" for a, b in holes) + f" m lies within "
                        f"{COVER_MARGIN * 1000:.1f} mm of a ray of the success test: laying a cover")))
                if verdict.success and not scene.meta.get("cover"):
                    rep.verified = True
                    self._enter(Stage.DONE, step, t0, "bridge verified")
                    break
                if step == self.max_steps:
                    self._enter(Stage.FAILED, step, t0, f"no bridge after {step} design steps")
                    break
                self._enter(Stage.DESIGN, step, t0, "re-design from the scene as it is" if step else "")
                ts = time.monotonic()
                ins = self._request(Stage.DESIGN, "rpc/design", SceneMsg.of(scene, stage="design",
                                                                             source=scan.source))
                rep.stages.append((Stage.DESIGN.value, step, time.monotonic() - ts))
                self.bus.publish(INSTRUCTION, ins)
                if ins.done and scene.meta.get("cover"):
                    # nothing to cover it with: the verdict as it stands, on the whole table
                    if self._partial(scene):
                        scene, verdict = self._verdict_on_whole(step, scene, refused, rep)
                    rep.verified = verdict.success
                    self._enter(Stage.DONE if verdict.success else Stage.FAILED, step, t0,
                                "bridge verified (a hole near a ray left uncovered: no spare block can be laid "
                                "over it)" if verdict.success else "no bridge in the whole scan, nothing left to place")
                    break
                if ins.done and self.scanner is not None and self._partial(scene):
                    # nothing left to place on a partial scan: the whole table judged before giving
                    # up (a ray in a joint's hole may be a millimetre of one view's estimate)
                    scene, verdict = self._verdict_on_whole(step, scene, refused, rep)
                    if verdict.success:
                        rep.verified = True
                        self._enter(Stage.DONE, step, t0, "bridge verified (the whole table seen again)")
                        break
                if ins.done:
                    # the designer's no-op on a bridge that does not stand: nothing moves, so the
                    # scene it would be asked about next is this one, and so would its answer
                    rep.nothing_left = True
                    self._enter(Stage.FAILED, step, t0, f"no bridge: the designer has nothing left to place "
                                                        f"after {step} design steps")
                    break
                self._enter(Stage.PLAN, step, t0, f"block {ins.block_id} -> y {ins.y:.3f} z {ins.z:.3f}")
                ts = time.monotonic()
                traj = self._request(Stage.PLAN, "rpc/plan", ins)
                rep.stages.append((Stage.PLAN.value, step, time.monotonic() - ts))
                if not traj.ok:
                    rep.plan_failures += 1
                    refused.append(ins.block_id)
                    self.bus.publish("log", LogMsg(level="warning", text=f"plan failed: {traj.failure}; "
                                                   f"asking the designer again", source="controller"))
                    continue
                self.bus.publish(TRAJECTORY, traj)
                if self.approve is not None:
                    answer = self._ask(step, ins, traj, rep)
                    if answer == "skip":            # the designer is asked again, this block aside
                        refused.append(ins.block_id)
                        continue
                    if answer == "stop":
                        rep.stopped = True
                        self._enter(Stage.FAILED, step, t0, f"stopped by the operator at step {step}")
                        break
                self._enter(Stage.EXECUTE, step, t0)
                ts = time.monotonic()
                done = self._request(Stage.EXECUTE, "rpc/execute", traj)
                rep.stages.append((Stage.EXECUTE.value, step, time.monotonic() - ts))
                if done.stage == "execute_failed":      # the twin reverted: a no-op step
                    rep.plan_failures += 1
                    refused.append(ins.block_id)
                    self.bus.publish("log", LogMsg(level="warning", text=f"execution failed: {done.detail}; "
                                                   f"the twin reverted, asking the designer again",
                                                   source="controller"))
                    continue
                rep.moves += 1
                rep.covers += bool(scene.meta.get("cover"))
                rep.sources.append(ins.source)
                refused = []
                if self.scanner is not None:       # the next scan looks where this one moved
                    expected, focus_y = self.scanner.expect(scene, ins), ins.y
                self._enter(Stage.VERIFY, step, t0)
                self._enter(Stage.NEXT, step, t0)
        except Fault as e:
            rep.fault = str(e)
            self.stage = Stage.FAILED
            try:
                self.bus.publish("log", LogMsg(level="fatal", text=str(e), source="controller"))
                self.bus.publish(STATUS, Status(stage="failed", step=rep.steps, elapsed=time.monotonic() - t0,
                                                detail=str(e)))
            except Exception:
                pass
        rep.elapsed = time.monotonic() - t0
        return rep
