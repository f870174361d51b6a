"""The safety gate: the checks a trajectory passes before it moves the real arm.

    gate = SafetyGate(cfg, twin=twin_arm)            # or scene=...; yes=True skips the prompt
    res = gate.check(traj, current_q=driver.state().joints)
    if not res.ok: refuse(res.reason)                 # one line: which check, where, why
    driver.stream(res.trajectory)                     # time-scaled by 1 / speed

In order (cheap first; the first failure refuses):
0. the samples themselves, MoveIt's ValidateSolution as the anchor (recorded under "limits"
   when they pass, under their own name when one refuses):
   finite      — every t, q, qd, qdd sample finite;
   time        — t starts at 0 (within 1e-9 s) and strictly increases (an all-zero t is one
                 reason, never a division by zero);
   period      — no interval longer than one control period, 1/rate (DEFAULT_RATE, 100 Hz)
                 x (1 + PERIOD_SLACK);
1. limits     — `cell.planner.timing.limit_violation` (position, velocity, acceleration);
   step       — no joint moves more than vmax x dt x (1 + STEP_SLACK) (+1e-9 rad) between samples;
   derivatives — velocity and acceleration derived from q and t (`sample_derivatives`) match the
                 declared qd within a_max x h_max + QD_TOL and qdd within
                 QDD_JERK_FACTOR x j_max x h_max + QDD_TOL (h_max the longest interval: the
                 finite-difference error, and `trajectory_from_samples`' clipping, are below it);
2. start      — the first sample is where the arm is (with `current_q`);
3. fence      — every sample's TCP (DH forward kinematics + the 172 mm TCP offset, robot base at
                (0.7, 0.6, 0.005) in the table frame) and hand camera (the config's mount)
                inside the cell config's fence box, then every link, the camera body and a held
                block whole (their boxes in the planning model; in the collision stage for the
                held block, which needs the scene);
4. collision  — every sample collision-free in a planning copy of the twin's scene (arm, held
                block, cliffs, blocks, table), the planner's `validate`;
5. dry run    — the time-scaled trajectory executed by `TwinArm.execute` on a twin copy (the
                live twin is snapshotted and restored, or a fresh twin is built from the scene);
6. operator   — unless yes=True, the operator types "yes" (once per gate, or every trajectory
                with confirm_each=True); no answer (stdin closed) refuses.
`check_segments` is the gripper rule over a plan's segments: "close" only in a grasp phase
(`GRIPPER_PHASES`: "close"/"grasp"), "open" only in a "release" phase, refused elsewhere.
The trajectory sent is the original one slowed to `speed` (default 0.3): t/speed, qd*speed,
qdd*speed^2, resampled at the original rate.
"""
from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field

import numpy as np

from cell.core.scene import ROBOT_BASE
from cell.core.xarm7 import TCP_OFFSET, fk_dh
from cell.planner.robot import Limits
from cell.planner.timing import DEFAULT_RATE, Trajectory, limit_violation

START_TOL = 0.02
DEFAULT_SPEED = 0.3
T0_TOL = 1e-9             # s: the first time stamp is 0
PERIOD_SLACK = 0.01       # an interval may exceed the control period by 1 %
STEP_SLACK = 0.01         # a joint step may exceed vmax x dt by 1 %
QD_TOL = 1e-3             # rad/s, on top of a_max x h_max
QDD_TOL = 1e-3            # rad/s^2, on top of QDD_JERK_FACTOR x j_max x h_max
QDD_JERK_FACTOR = 2.0
# gripper action -> the segment (phase) names where it may happen (cell.planner.pick_place.PHASES)
GRIPPER_PHASES = {"close": ("close", "grasp"), "open": ("release",)}


@dataclass
class GateResult:
    ok: bool
    reason: str = ""
    trajectory: Trajectory | None = None        # what to send: the time-scaled trajectory
    checks: dict = field(default_factory=dict)  # check -> "ok" / "skipped: ..." / the refusal

    def __bool__(self):
        return self.ok


def scale_time(traj: Trajectory, speed: float) -> Trajectory:
    """The same path `1/speed` times slower, sampled at the original rate."""
    if not 0 < speed <= 1:
        raise ValueError(f"speed: within (0, 1], got {speed}")
    if speed == 1 or len(traj) < 2:
        return traj
    dt = float(np.median(np.diff(traj.t)))
    if not (math.isfinite(dt) and dt > 0 and math.isfinite(traj.duration) and traj.duration > 0):
        raise ValueError(f"time stamps: not increasing (median interval {dt}, duration {traj.duration})")
    T = traj.duration / speed
    n = int(math.floor(T / dt + 1e-9))
    ts = np.arange(n + 1) * dt
    if T - ts[-1] > 1e-9:
        ts = np.append(ts, T)
    src = np.minimum(ts * speed, traj.duration)
    q = np.stack([np.interp(src, traj.t, traj.q[:, j]) for j in range(traj.q.shape[1])], axis=1)
    qd = np.stack([np.interp(src, traj.t, traj.qd[:, j]) for j in range(traj.q.shape[1])], axis=1) * speed
    qdd = np.stack([np.interp(src, traj.t, traj.qdd[:, j]) for j in range(traj.q.shape[1])], axis=1) * speed ** 2
    return Trajectory(ts, q, qd, qdd)


def sample_derivatives(t, q) -> tuple:
    """(qd, qdd) from the samples alone (t strictly increasing): second-order differences
    (`np.gradient`, edges included) for qd, the three-point second difference for qdd (the end
    samples take their neighbour's). With fewer than 3 samples qdd is None; with 1, both are."""
    t, q = np.asarray(t, float), np.asarray(q, float)
    if len(t) < 2:
        return None, None
    if len(t) == 2:
        v = (q[1] - q[0]) / (t[1] - t[0])
        return np.stack([v, v]), None
    qd = np.gradient(q, t, axis=0, edge_order=2)
    h0, h1 = (t[1:-1] - t[:-2])[:, None], (t[2:] - t[1:-1])[:, None]
    qdd = np.empty_like(q)
    qdd[1:-1] = 2 * ((q[2:] - q[1:-1]) / h1 - (q[1:-1] - q[:-2]) / h0) / (h0 + h1)
    qdd[0], qdd[-1] = qdd[1], qdd[-2]
    return qd, qdd


def sample_violation(traj: Trajectory, limits: Limits = Limits(), rate: float = DEFAULT_RATE,
                     after_limits=None) -> tuple | None:
    """(rule, why) for the first rule the samples break, else None: finite, time, period, then
    (`after_limits(traj)` -> why, the limits check, in between) step and derivatives."""
    t, q = np.asarray(traj.t, float), np.asarray(traj.q, float)
    qd, qdd = np.asarray(traj.qd, float), np.asarray(traj.qdd, float)
    n = len(t)
    if q.shape[0] != n or qd.shape != q.shape or qdd.shape != q.shape:
        return "finite", f"t, q, qd, qdd disagree in shape: {t.shape}, {q.shape}, {qd.shape}, {qdd.shape}"
    for name, a in (("t", t), ("q", q), ("qd", qd), ("qdd", qdd)):
        bad = ~np.isfinite(a.reshape(n, -1)).all(axis=1)
        if bad.any():
            i = int(np.argmax(bad))
            return "finite", f"non-finite {name} at sample {i}"
    if abs(t[0]) > T0_TOL:
        return "time", f"t starts at {t[0]:.6g} s, not 0"
    dt = np.diff(t)
    if n > 1 and not (dt > 0).any():
        return "time", f"t does not increase (all {n} time stamps {t[0]:g} s): no timing"
    if (dt <= 0).any():
        i = int(np.argmax(dt <= 0))
        return "time", f"t not strictly increasing at sample {i + 1}: {t[i + 1]:.6g} s after {t[i]:.6g} s"
    period = 1.0 / rate
    if (dt > period * (1 + PERIOD_SLACK)).any():
        i = int(np.argmax(dt > period * (1 + PERIOD_SLACK)))
        return "period", (f"interval {dt[i] * 1e3:.2f} ms at t={t[i]:.3f} s is longer than the control "
                          f"period {period * 1e3:.2f} ms (+{PERIOD_SLACK:.0%})")
    if after_limits is not None:
        why = after_limits(traj)
        if why:
            return "limits", why
    if n < 2:
        return None
    step = np.abs(np.diff(q, axis=0))
    bad = step > limits.max_vel * dt[:, None] * (1 + STEP_SLACK) + 1e-9
    if bad.any():
        i, j = np.argwhere(bad)[0]
        return "step", (f"joint {j + 1} steps {step[i, j]:.4f} rad in {dt[i] * 1e3:.2f} ms at t={t[i]:.3f} s, "
                        f"over vmax x dt = {limits.max_vel[j] * dt[i]:.4f} rad (+{STEP_SLACK:.0%})")
    h = float(dt.max())
    dqd, dqdd = sample_derivatives(t, q)
    for what, declared, derived, tol in (
            ("velocity", qd, dqd, limits.max_acc * h + QD_TOL),
            ("acceleration", qdd, dqdd, QDD_JERK_FACTOR * limits.max_jerk * h + QDD_TOL)):
        if derived is None:
            continue
        err = np.abs(declared - derived)
        bad = err > tol
        if bad.any():
            i, j = np.argwhere(bad)[0]
            return "derivatives", (f"declared {what} {declared[i, j]:.4f} at t={t[i]:.3f} s, joint {j + 1}, "
                                   f"but the samples give {derived[i, j]:.4f} (tolerance {tol[j]:.4f})")
    return None


def gripper_violation(segments) -> str | None:
    """The first segment whose gripper action its name does not allow (`GRIPPER_PHASES`)."""
    for k, seg in enumerate(segments):
        action = getattr(seg, "gripper", None)
        if not action:
            continue
        allowed = GRIPPER_PHASES.get(action)
        if allowed is None:
            return f"segment {k} ({seg.name!r}): unknown gripper action {action!r}"
        if seg.name not in allowed:
            return (f"segment {k} ({seg.name!r}): gripper {action!r} only in a "
                    + " / ".join(repr(a) for a in allowed) + " phase")
    return None


def tcp_positions(q, base=ROBOT_BASE, tcp_offset: float = TCP_OFFSET) -> np.ndarray:
    """(N, 3) TCP positions in the table frame for joint samples (N, 7)."""
    out = np.empty((len(q), 3))
    for i, qi in enumerate(q):
        T = fk_dh(qi)
        out[i] = T[:3, 3] + T[:3, 2] * tcp_offset
    return out + np.asarray(base, float)


def camera_positions(q, mount, base=ROBOT_BASE) -> np.ndarray:
    """(N, 3) hand-camera positions in the table frame for joint samples (N, 7)."""
    out = np.empty((len(q), 3))
    for i, qi in enumerate(q):
        out[i] = (fk_dh(qi) @ mount)[:3, 3]
    return out + np.asarray(base, float)


class SafetyGate:
    def __init__(self, config=None, *, speed: float | None = None, yes: bool = False, limits: Limits = Limits(),
                 twin=None, scene=None, base=ROBOT_BASE, tcp_offset: float = TCP_OFFSET, input_fn=input,
                 output=None, confirm_each: bool = False, dry_run: bool = True, rate: float = DEFAULT_RATE):
        if config is None:
            from cell.core.config import load_config
            config = load_config()
        self.config = config
        self.speed = float(speed if speed is not None else getattr(config.arm, "speed", DEFAULT_SPEED))
        if not 0 < self.speed <= 1:
            raise ValueError(f"speed: within (0, 1], got {self.speed}")
        self.fence_min = np.asarray(config.fence.min, float)
        self.fence_max = np.asarray(config.fence.max, float)
        self.yes = yes
        self.limits = limits
        self.twin = twin                      # a TwinArm kept in step with the real arm
        self.scene = scene                    # else: the scene to check against
        self.base = np.asarray(base, float)
        self.tcp_offset = tcp_offset
        self.input_fn = input_fn
        self.output = output
        self.confirm_each = confirm_each
        self.dry_run = dry_run
        self.rate = float(rate)               # the control rate: no interval longer than 1/rate
        self.confirmed = False
        self._robot = self._checker = None

    # -- the checks ----------------------------------------------------------------------------
    def check(self, traj: Trajectory, *, scene=None, twin=None, current_q=None) -> GateResult:
        twin = twin if twin is not None else self.twin
        scene = scene if scene is not None else self.scene
        if scene is None and twin is not None:
            scene = twin.world.read_scene()
        checks: dict = {}

        def refuse(name, why):
            checks[name] = why
            return GateResult(False, f"{name}: {why}", None, checks)

        if len(traj) == 0:
            return refuse("limits", "empty trajectory")
        bad = sample_violation(traj, self.limits, self.rate, lambda tr: limit_violation(tr, self.limits))
        if bad:
            return refuse(*bad)
        checks["limits"] = "ok"
        if current_q is not None:
            off = float(np.max(np.abs(np.asarray(current_q) - traj.q[0])))
            if off > START_TOL:
                return refuse("start", f"the trajectory starts {off:.3f} rad away from the arm")
            checks["start"] = "ok"
        why = self.fence_violation(traj)
        if why:
            return refuse("fence", why)
        checks["fence"] = "ok"
        if scene is not None:
            why = self.collision(traj, scene, twin)
            if why:
                return refuse("collision", why)
            checks["collision"] = "ok"
        else:
            checks["collision"] = "skipped: no scene or twin given"
        scaled = scale_time(traj, self.speed)
        if self.dry_run and (twin is not None or scene is not None):
            why = self.dry_run_twin(scaled, twin, scene)
            if why:
                return refuse("dry run", why)
            checks["dry run"] = "ok"
        else:
            checks["dry run"] = "skipped: no scene or twin given"
        if not self.yes and (self.confirm_each or not self.confirmed):
            why = self.confirm(scaled, checks)
            if why:
                return refuse("operator", why)
            checks["operator"] = "confirmed"
        else:
            checks["operator"] = "yes" if self.yes else "confirmed earlier"
        return GateResult(True, "", scaled, checks)

    def check_segments(self, segments) -> GateResult:
        """The gripper rule over a plan's segments (`Segment`s, e.g. `segments_of(msg)`): each
        gripper action only in a phase named for it; the motions are for `check`."""
        why = gripper_violation(segments)
        if why:
            return GateResult(False, f"gripper: {why}", None, {"gripper": why})
        return GateResult(True, "", None, {"gripper": "ok"})

    def fence_violation(self, traj: Trajectory) -> str | None:
        """The first sample whose TCP or hand camera leaves the fence, described; else None."""
        from cell.core.xarm7 import mount_matrix
        mount = mount_matrix(self.config.camera.hand_eye)
        for what, p in (("TCP", tcp_positions(traj.q, self.base, self.tcp_offset)),
                        ("camera", camera_positions(traj.q, mount, self.base))):
            below, above = p < self.fence_min - 1e-9, p > self.fence_max + 1e-9
            bad = below | above
            if not bad.any():
                continue
            i, j = np.argwhere(bad)[0]
            axis = "xyz"[j]
            side, bound = ("below", self.fence_min[j]) if below[i, j] else ("above", self.fence_max[j])
            x, y, z = p[i]
            return (f"the {what} leaves the fence at t={traj.t[i]:.2f} s: ({x:.3f}, {y:.3f}, {z:.3f}) m, "
                    f"{axis} {side} {bound:.2f}")
        ck = self._fence_checker()            # then every link, the camera and a held block whole
        for i, q in enumerate(traj.q):
            why = ck.outside_fence(q)
            if why:
                return f"{why} at t={traj.t[i]:.2f} s"
        return None

    def _fence_checker(self):
        """The planning model the fence and collision checks share, its fence the config's."""
        if self._checker is None:
            from cell.core.xarm7 import mount_matrix
            from cell.planner.motion import CollisionChecker
            from cell.planner.robot import LINK_PAD, Robot
            self._robot = Robot(limits=self.limits, link_pad=LINK_PAD)     # it guards a real arm
            self._checker = CollisionChecker(self._robot)
            self._checker.mount_camera(mount_matrix(self.config.camera.hand_eye))
        self._checker.fence = (self.fence_min, self.fence_max)
        return self._checker

    def _checker_for(self, scene, twin):
        ch = self._fence_checker()
        ch.sync(scene)
        if twin is not None and getattr(twin, "held", None) is not None:
            p = twin.p
            fpos, fquat = p.getLinkState(twin.body, twin.link["link7"], computeForwardKinematics=True)[4:6]
            bpos, bquat = p.getBasePositionAndOrientation(twin.world.blocks[twin.held])
            from cell.planner.frames import inv, pose
            ch.attach(twin.held, inv(pose(fpos, fquat)) @ pose(bpos, bquat))
        return ch

    def collision(self, traj: Trajectory, scene, twin=None) -> str | None:
        from cell.planner.failures import PlanFailure
        from cell.planner.timing import validate
        ch = self._checker_for(scene, twin)
        if ch.held is not None:   # the held block may rest where it is picked and where it is put down
            from cell.planner.frames import pose
            T_fb = pose(*ch._held_pq)
            ends = [(self._robot.fk(q) @ T_fb)[:3, 3] for q in (traj.q[0], traj.q[-1])]
            ch._rest_at = list(ch._rest_at) + ends
        try:
            validate(traj, self.limits, ch)
        except PlanFailure as e:
            return e.detail
        finally:
            ch.detach()
        return None

    def dry_run_twin(self, traj: Trajectory, twin=None, scene=None) -> str | None:
        from cell.drivers.base import DriverError
        if twin is not None:
            snap = twin.save()
            try:
                twin.execute(traj)
            except DriverError as e:
                return f"the twin refused or failed it: {e}"
            finally:
                twin.restore(snap)
                twin.discard(snap)
            return None
        from cell.drivers.twin import TwinArm
        copy = TwinArm(scene=scene, limits=self.limits, home=traj.q[0])
        try:
            copy.connect(traj.q[0])
            copy.execute(traj)
        except DriverError as e:
            return f"the twin refused or failed it: {e}"
        finally:
            copy.close()
        return None

    def confirm(self, traj: Trajectory, checks: dict) -> str | None:
        out = self.output or sys.stderr
        p = tcp_positions(traj.q[[0, -1]], self.base, self.tcp_offset)
        print(f"safety gate: {traj.duration:.1f} s of motion at {self.speed:.0%} speed, TCP "
              f"({p[0][0]:.2f}, {p[0][1]:.2f}, {p[0][2]:.2f}) -> ({p[1][0]:.2f}, {p[1][1]:.2f}, {p[1][2]:.2f}) m; "
              + ", ".join(f"{k} {v}" for k, v in checks.items()), file=out, flush=True)
        try:
            answer = self.input_fn("Move the real arm? Keep a hand on the e-stop. Type 'yes': ")
        except EOFError:
            return "no confirmation (stdin closed); pass --yes to run without a prompt"
        if str(answer).strip().lower() not in ("y", "yes"):
            return f"not confirmed (answer {answer!r})"
        self.confirmed = True
        return None

    def close(self):
        if self._robot is not None:
            self._robot.world.close()
            self._robot = self._checker = None


class TwinMirror:
    """The real arm with the twin following it, so the gate's twin is where the arm is.

    Every command runs on the hardware first (its gate dry-runs on the twin's snapshot), then on
    the twin: a multi-segment plan (fetch, close, transfer, open, ...) is checked segment by
    segment against a twin that has done the previous segments, held block included. On a
    hardware failure the twin is put back at the hardware's joints and the error re-raised.
    It is an `Arm` for `execute_plan` (not transactional: the real arm cannot undo)."""

    transactional = False

    def __init__(self, hw, twin):
        self.hw, self.twin = hw, twin
        if getattr(hw, "gate", None) is not None and hw.gate.twin is None:
            hw.gate.twin = twin

    def connect(self):
        self.hw.connect()
        self.sync()

    def sync(self):
        """The twin's arm where the hardware's is (fingers and any held block untouched)."""
        q = self.hw.state().joints
        t = self.twin
        if float(np.max(np.abs(t.state().joints - q))) > 1e-4:
            t.world.set_arm(q)
            t.stop()

    def state(self):
        return self.hw.state()

    def execute(self, trajectory):
        try:
            self.hw.execute(trajectory)
        except Exception:
            self.sync()
            raise
        self.twin.execute(trajectory)
        self.sync()

    @property
    def on_step(self):
        return self.hw.on_step

    @on_step.setter
    def on_step(self, fn):
        self.hw.on_step = fn

    def execute_msg(self, msg, stop=None):
        """A TrajectoryMsg segment by segment, each on the hardware and then on the twin; a
        gripper action outside the phase named for it is refused before anything moves."""
        from cell.drivers.xarm import ErrorCode, XArmError, play, segments_of
        segments = segments_of(msg, self.hw.limits)
        gate = getattr(self.hw, "gate", None)
        if gate is not None:
            verdict = gate.check_segments(segments)
            if not verdict.ok:
                raise XArmError(ErrorCode.BAD_TRAJECTORY, f"refused by the safety gate: {verdict.reason}")
        play(self, segments, stop)

    def gripper_open(self):
        self.hw.gripper_open()
        self.twin.gripper_open()

    def gripper_close(self):
        self.hw.gripper_close()
        self.twin.gripper_close()

    def gripper_position(self, width):
        self.hw.gripper_position(width)
        self.twin.gripper_position(width)

    def stop(self):
        self.hw.stop()
        self.sync()

    def estop(self):
        self.hw.estop()
        self.twin.estop()

    def clear_error(self, **kw):
        self.hw.clear_error(**kw)
        self.twin.clear_error()
        self.sync()

    def home(self):
        self.hw.home()
        self.sync()

    def close(self):
        self.hw.close()
