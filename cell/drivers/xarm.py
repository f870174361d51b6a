"""`XArmDriver`: the Arm interface on a real xArm7 through xarm-python-sdk's `XArmAPI`.

Motion: the Ruckig trajectory is streamed in **servo mode** (`set_mode(1)`, one
`set_servo_angle_j(q, is_radian=True)` per sample at the trajectory's rate; the driver owns the
timing, the controller runs only the latest sample). The controller's joint online-planning
mode (6) was measured against the emulator and rejected: it re-plans to a standstill at every
target, so the arm lags the plan and leaves the collision-checked path (docs/xarm.md, "Servo
or online planning"); `mode="online"` keeps it available for comparison.

Safety: every reply's state byte and the report's error/warning codes are checked at every
sample; any controller error or warning, a dropped connection, a controller that stops
answering, or tracking error beyond TRACK_TOL stops the arm and raises `XArmError` (a
DriverError) with one line saying what happened and who may clear it (cell/drivers/errors_xarm.py).
Motion is never resumed automatically: after a fault `clear_error()` reconnects if needed
(RETRIES attempts with exponential backoff), runs the SDK's recovery (clean_error ->
motion_enable(True) -> set_state(0)) and refuses codes that need an operator unless told
`operator=True`; the caller then plans again from where the arm is.

The arm never moves unbidden: right before any motion is sent (after the gate's checks and
the operator's prompt) the stop flag, the driver's latched error, the controller's codes and
its state are read again (`_preflight`). A stop()/estop() stands until clear_error(); a
controller found stopped (state 3/4) that this driver did not stop (UFACTORY Studio, a second
SDK, the controller itself) is refused, never re-armed. connect() reads the controller's codes
before it clears anything: one that needs an operator refuses (`cell arm clear --ip IP`, or
UFACTORY Studio, clears it once the cell is checked). The start-up never lowers a safety
setting it finds (reduced mode, collision sensitivity, fence mode) and refuses to start when a
safety call fails; close() halts a moving arm before it disconnects.

Units: joints rad (the SDK is opened with is_radian=True; the wire is always rad), gripper as the
opening in metres: width = pos / 850 * 0.085 (xArm gripper 0 .. 850; 850 open, 450 closed as the
reference cell used). TCP offset 172 mm along the flange z; payload per held block.

Long: one driver over the SDK's whole surface the cell uses (connect, safety settings, servo
streaming, gripper, error and warning codes, stop); each step needs the driver's state.
"""
from __future__ import annotations

import contextlib
import io
import logging
import math
import select
import socket
import threading
import time
from dataclasses import dataclass

import numpy as np

from cell.core.scene import BLOCK_HALF_W, ROBOT_BASE, L
from cell.core.xarm7 import cartesian_deviation
from cell.drivers import errors_xarm
from cell.drivers.base import Arm, ArmState, DriverError, ErrorCode, WarningCode, run_segment
from cell.planner.robot import LINK_PAD, Limits
from cell.planner.timing import Trajectory, limit_violation, time_path

log = logging.getLogger(__name__)

CONTROL_PORT = 502
CONNECT_TIMEOUT = 8.0        # s, all attempts together: "nothing there" fails within 10 s
COMMAND_TIMEOUT = 0.5        # s: no reply within this is a stalled controller (LAN round trips are ~1 ms)
RETRIES = 3                  # connection attempts
BACKOFF = 0.5                # s, doubled after each failed attempt
START_TOL = 0.02             # rad: a trajectory must start this close to the arm
# rad: measured joints this far from every recent sample abort the motion. Three times the worst
# lag measured (`python -m cell.bench.tracking`: 0.0109 rad at full speed, 0.0034 at 0.3, on the
# emulated arm; measure a real one with --ip before relying on it)
TRACK_TOL = 0.035
# m: no joint frame or the TCP further than this from where the nearest recent sample puts it.
# The planner keeps every link but the fingers this far from everything (planner/motion.py
# LINK_PAD), so an arm inside this bound never touches what the plan cleared; one beyond it is
# stopped. 3 mm: the worst off-sweep distance `python -m cell.bench.tracking` measured on the
# emulated arm is 1.1 mm at speed 0.3 (the default) and 2.6 mm at full speed, where the bound
# leaves little room (measure a real arm with --ip before relying on it). 5 mm of padding left
# the design search without plannable moves on 2 of 3 emulated tasks.
CART_TRACK_TOL = LINK_PAD
SETTLE_TOL = 0.002           # rad: the end of a trajectory is reached (blocks are released right after)
SETTLE_MAX = 0.01            # rad: still this far after SETTLE_TIMEOUT: TRACKING
SETTLE_TIMEOUT = 2.0         # s
TRACK_EVERY = 10             # samples between two joint reads while streaming
GRIP_MAX, GRIP_OPEN, GRIP_CLOSED = 850, 850, 450
GRIP_WIDTH = 0.085           # m between the pads at 850
GRIP_SPEED = 1500            # the SDK's gripper speed units (r/min)
GRIP_TIMEOUT = 5.0           # s
HOLD_MARGIN = 15             # counts: closing stopped this far short of 450 -> something is held
TCP_OFFSET_MM = 172.0
GRIPPER_MASS, GRIPPER_COM_MM = 0.82, (0.0, 0.0, 48.0)   # xArm Gripper (check against UFACTORY's data sheet)
BLOCK_DENSITY = 700.0        # kg/m^3 (wood); weigh the real blocks (docs/xarm.md checklist)
MODES = {"servo": 1, "online": 6}
STATES = {1: "moving", 2: "idle", 3: "paused", 4: "stopped", 5: "stopped"}
CLEAR_HINT = ("check the cell, then clear it with `cell arm clear --ip {ip}` (or in UFACTORY Studio); "
              "nothing was cleared")

API_CODES = {
    -1: "not connected", -2: "not ready to move", -3: "API exception", -7: "joint limit", -8: "out of range",
    -9: "emergency stop", 1: "the controller has an error", 2: "the controller has a warning",
    3: "no reply from the controller in time", 4: "bad reply length", 5: "reply out of sequence",
    6: "bad reply protocol", 7: "reply to another command", 8: "sending failed (connection lost)",
    9: "the controller is not ready to move", 10: "invalid command", 11: "other error", 12: "bad parameter",
    100: "wait timed out", 101: "status checks failed", 102: "the end effector has a fault",
    103: "the end effector is not enabled"}


class XArmError(DriverError):
    """A DriverError from the xArm: `controller_error` / `controller_warn` are the controller's
    codes (0: none), `needs_operator` says whether software may clear it."""

    def __init__(self, code: ErrorCode, detail: str, controller_error: int = 0, controller_warn: int = 0,
                 needs_operator: bool = False):
        super().__init__(code, detail)
        self.controller_error = controller_error
        self.controller_warn = controller_warn
        self.needs_operator = needs_operator


@dataclass
class XArmState(ArmState):
    controller_error: int = 0
    controller_warn: int = 0
    controller_state: int = 0      # 1 moving, 2 idle, 3 paused, 4 stopped
    mode: int = 0
    gripper_counts: int = GRIP_OPEN


def _gripper_reports_status(api) -> bool:
    try:
        code, version = api.get_gripper_version()
        parts = tuple(int(x) for x in str(version).split("."))
    except (TypeError, ValueError, AttributeError):
        return False
    return code == 0 and len(parts) == 3 and parts >= (3, 4, 3)


def gripper_counts(width: float) -> int:
    return int(round(min(max(width, 0.0), GRIP_WIDTH) / GRIP_WIDTH * GRIP_MAX))


def gripper_width(counts: float) -> float:
    return float(counts) / GRIP_MAX * GRIP_WIDTH


def payload_for(block_length: float | None):
    """(kg, [x, y, z] mm) for set_tcp_load: the gripper, plus a block held at the TCP."""
    if block_length is None:
        return GRIPPER_MASS, list(GRIPPER_COM_MM)
    m = BLOCK_DENSITY * (2 * BLOCK_HALF_W) ** 2 * block_length
    total = GRIPPER_MASS + m
    z = (GRIPPER_MASS * GRIPPER_COM_MM[2] + m * TCP_OFFSET_MM) / total
    return round(total, 3), [0.0, 0.0, round(z, 1)]


def trajectory_from_samples(t, q, limits: Limits | None = None) -> Trajectory:
    """A Trajectory from time stamps and joint samples (a TrajectoryMsg carries no velocities):
    central differences, rest at both ends. Accelerations that exceed `limits` by no more than
    the finite-difference error (max jerk x the sample period) are that error, and are clipped."""
    t = np.asarray(t, float)
    q = np.asarray(q, float).reshape(len(t), -1)
    z = np.zeros_like(q)
    if len(t) < 3:
        return Trajectory(t, q, z, z.copy())
    qd, qdd = z.copy(), z.copy()
    h0, h1 = (t[1:-1] - t[:-2])[:, None], (t[2:] - t[1:-1])[:, None]
    qd[1:-1] = (q[2:] - q[:-2]) / (h0 + h1)
    qdd[1:-1] = 2 * ((q[2:] - q[1:-1]) / h1 - (q[1:-1] - q[:-2]) / h0) / (h0 + h1)
    if limits is not None:
        amax = limits.max_acc
        slack = limits.max_jerk * float(np.max(np.diff(t)))
        noise = (np.abs(qdd) > amax) & (np.abs(qdd) <= amax + slack)
        qdd = np.where(noise, np.sign(qdd) * amax, qdd)
    return Trajectory(t, q, qd, qdd)


def segments_of(msg, limits: Limits | None = None) -> list:
    """The phases of a TrajectoryMsg as `Segment`s (cell.planner.pick_place): its `segments`
    slices when it has them, else one motion; velocities from the message or, if it carries
    none, from the samples."""
    from cell.planner.service import msg_to_segments
    if getattr(msg, "mode", "motion") != "motion":
        raise XArmError(ErrorCode.BAD_TRAJECTORY, f"mode {msg.mode!r}: the real arm only runs motion")
    if not getattr(msg, "ok", True):
        raise XArmError(ErrorCode.BAD_TRAJECTORY, f"not planned: {msg.failure}")
    segs = getattr(msg, "segments", None) or [["motion", 0, len(msg.t) - 1, ""]]
    if len(getattr(msg, "qd", []) or []) == len(msg.t) and len(getattr(msg, "qdd", []) or []) == len(msg.t):
        return msg_to_segments(msg, segments=segs)
    # no velocities: each slice's from its own samples (a slice starts and ends at rest, and
    # the next one repeats the joint sample it ends on: one derivation over the joins would
    # divide by their zero interval)
    t = np.asarray(msg.t, float)
    q = np.asarray(msg.q, float).reshape(len(t), -1)
    qd, qdd = np.zeros_like(q), np.zeros_like(q)
    for _, a, b, _ in segs:
        if a >= 0:
            tr = trajectory_from_samples(t[a:b + 1], q[a:b + 1], limits)
            qd[a:b + 1], qdd[a:b + 1] = tr.qd, tr.qdd
    return msg_to_segments(msg, qd, qdd, segs)


def play(arm, segments, stop=None) -> None:
    """Segments in order on a real (non-transactional) arm; the first failure raises (nothing
    to undo: the arm stopped where it was). `stop` (an Event) e-stops the arm when set."""
    done = threading.Event()

    def watch():
        while not done.wait(0.005):
            if stop.is_set():
                arm.estop()
                return
    if stop is not None:
        if stop.is_set():
            raise XArmError(ErrorCode.ESTOP, "e-stopped before the motion started")
        threading.Thread(target=watch, daemon=True, name="xarm-estop").start()
    try:
        for seg in segments:
            try:
                run_segment(arm, seg)
            except DriverError as e:
                detail = f"{seg.name}: {e.detail or e}"
                if isinstance(e, XArmError):
                    raise XArmError(e.code, detail, e.controller_error, e.controller_warn, e.needs_operator) from None
                raise XArmError(e.code, detail) from None
    finally:
        done.set()


_sdk_api = None


def _sdk():
    """XArmAPI, imported once with its start-up banner swallowed and its loggers (which print
    to stdout) sent to the `cell.drivers.xarm.sdk` logger at debug level instead."""
    global _sdk_api
    if _sdk_api is None:
        with contextlib.redirect_stdout(io.StringIO()):
            from xarm.core.utils import log as sdk_log
            from xarm.wrapper import XArmAPI
        target = logging.getLogger(__name__ + ".sdk")

        class _Forward(logging.Handler):
            def emit(self, record):           # debug: the driver reports what matters itself
                target.debug("%s: %s", record.levelname, record.getMessage())

        # origin_logger arrived after 1.14.7 (the floor)
        for lg in filter(None, (getattr(sdk_log, "logger", None), getattr(sdk_log, "origin_logger", None))):
            lg.handlers.clear()
            lg.addHandler(_Forward())
            lg.propagate = False
        _sdk_api = XArmAPI
    return _sdk_api


class XArmDriver(Arm):
    transactional = False

    def __init__(self, ip: str, *, mode: str = "servo", speed: float = 0.3, collision_sensitivity: int = 3,
                 reduced_mode: bool = False, fence=None, base=ROBOT_BASE, limits: Limits = Limits(), gate=None,
                 home=None, connect_timeout: float = CONNECT_TIMEOUT, command_timeout: float = COMMAND_TIMEOUT,
                 retries: int = RETRIES, backoff: float = BACKOFF, block_length: float = L,
                 online_rate: float | None = None, clock=time.perf_counter):
        if mode not in MODES:
            raise ValueError(f"mode: one of {', '.join(MODES)}, got {mode!r}")
        if not 1 <= int(collision_sensitivity) <= 5:
            raise ValueError(f"collision_sensitivity: 1..5 (0 turns collision detection off), "
                             f"got {collision_sensitivity!r}")
        self.ip = ip
        self.mode = mode
        self.speed = speed
        self.collision_sensitivity = int(collision_sensitivity)
        self.reduced_mode = bool(reduced_mode)
        self.fence = fence                    # cell.core.config.FenceConfig (table frame) or None
        self.base = np.asarray(base, float)
        self.limits = limits
        self.gate = gate                      # cell.drivers.safety.SafetyGate: every trajectory passes it
        self._home = None if home is None else np.asarray(home, float)
        self.connect_timeout = connect_timeout
        self.command_timeout = command_timeout
        self.retries = max(1, int(retries))
        self.backoff = backoff
        self.block_length = block_length      # the next block picked up (sets the payload)
        self.online_rate = online_rate        # mode "online": target rate (None: every sample)
        self.clock = clock
        self.api = None
        self.error = ErrorCode.OK
        self.error_detail = ""
        self.warning = WarningCode.NONE
        self.holding = False
        self.grip_counts = GRIP_OPEN
        self.grip_status = False      # the gripper reports its motion (set at connect)
        self._alarm = threading.Event()       # the SDK's callbacks: error/warning changed, connection lost
        self._abort = threading.Event()       # stop() / estop() / close(): stands until clear_error()
        self._foreign_stop = False            # the controller was found stopped by someone else
        self._moving = False                  # this driver is sending a motion
        self.found: dict = {}                 # the safety settings the controller had at start-up
        self._lock = threading.RLock()        # one command sequence at a time
        self.last_stats: dict = {}
        self._track_errs: list = []          # tracking errors read during the last servo stream
        self._track_cart: list = []          # the same reads in metres off the planned sweep
        self.on_step = None                   # callable(XArmState), ~20 Hz while moving (from the report)

    @classmethod
    def from_config(cls, cfg, ip: str | None = None, **kw) -> "XArmDriver":
        """From a CellConfig: arm.ip (unless `ip` is given), arm.speed, arm.collision_sensitivity,
        arm.reduced_mode, fence; keyword arguments override."""
        a = cfg.arm
        ip = ip or a.ip
        if not ip:
            raise ValueError("no xArm address: give ip= or set arm.ip in the config")
        for k, v in (("speed", a.speed), ("collision_sensitivity", a.collision_sensitivity),
                     ("reduced_mode", a.reduced_mode), ("fence", cfg.fence)):
            kw.setdefault(k, v)
        return cls(ip, **kw)

    # -- connection ---------------------------------------------------------------------------
    def connect(self) -> None:
        """Connect (RETRIES attempts with backoff, CONNECT_TIMEOUT in all), read the controller's
        codes (one that needs an operator refuses: CLEAR_HINT), clear the rest, enable the motors,
        apply the cell's settings (never lowering a safety setting found), select the mode and get
        ready."""
        with self._lock:
            self._open_with_retries()
            self._startup_or_halt()
            self._abort.clear()
            self._foreign_stop = False

    def _startup_or_halt(self, operator: bool = False):
        """The start-up; a refused one leaves the arm stopped (set_state(4)), never armed."""
        try:
            self._startup(operator=operator)
        except XArmError:
            self._halt()
            raise

    def open(self) -> None:
        """Connect only (no start-up, nothing cleared or changed): for reading the codes."""
        with self._lock:
            self._open_with_retries()

    def codes(self) -> tuple[int, int]:
        """(error, warning): the controller's codes, read now."""
        self._api()
        return self._codes(fresh=True)

    def clear_codes(self) -> tuple[int, int]:
        """clean_warn + clean_error (nothing else: the arm is neither enabled nor re-armed); the
        codes read afterwards. For an operator who has checked the cell (`cell arm clear`)."""
        with self._lock:
            self._call("clean_warn", check=False)
            self._call("clean_error", check=False)
            time.sleep(0.1)
            return self._codes(fresh=True)

    def _open_with_retries(self):
        deadline = time.monotonic() + self.connect_timeout
        wait, last, attempt = self.backoff, None, 0
        for attempt in range(1, self.retries + 1):
            left = deadline - time.monotonic()
            if left <= 0.2:
                break
            try:
                self._open(left)
                return
            except XArmError as e:
                last = e
                log.info("xArm connect attempt %d/%d failed: %s", attempt, self.retries, e.detail)
            if attempt < self.retries:
                time.sleep(min(wait, max(0.0, deadline - time.monotonic() - 0.2)))
                wait *= 2
        detail = last.detail if last else f"no answer from the xArm controller at {self.ip}:{CONTROL_PORT}"
        raise XArmError(ErrorCode.NOT_CONNECTED, f"{detail} (gave up after {attempt} attempt"
                        f"{'s' if attempt > 1 else ''}, {self.connect_timeout:.0f} s)")

    def _open(self, timeout: float):
        self._close_api()
        XArmAPI = _sdk()
        api = XArmAPI(self.ip, is_radian=True, do_not_open=True, forbid_uds=True, report_type="rich",
                      check_joint_limit=True)
        box = {}

        def work():
            try:
                with contextlib.redirect_stdout(io.StringIO()):
                    api.connect()
                    t_end = time.monotonic() + 1.0        # the first report (joints, state, codes)
                    while api.connected and not getattr(api._arm, "_first_report_over", True) and time.monotonic() < t_end:
                        time.sleep(0.01)
            except Exception as e:                        # the SDK raises bare Exceptions
                box["error"] = e

        th = threading.Thread(target=work, daemon=True, name="xarm-connect")
        th.start()
        th.join(timeout)
        where = f"{self.ip}:{CONTROL_PORT}"
        if th.is_alive():
            threading.Thread(target=api.disconnect, daemon=True).start()
            raise XArmError(ErrorCode.NOT_CONNECTED, f"no answer from the xArm controller at {where} "
                            f"within {timeout:.1f} s")
        if "error" in box or not api.connected:
            why = str(box.get("error", "connection closed"))
            if why == "connect socket failed":
                why = "nothing accepts connections there (wrong address, controller off, or cable)"
            threading.Thread(target=api.disconnect, daemon=True).start()
            raise XArmError(ErrorCode.NOT_CONNECTED, f"cannot connect to the xArm controller at {where}: {why}")
        self.api = api
        self._alarm.clear()
        api.register_error_warn_changed_callback(self._on_error_warn)
        api.register_connect_changed_callback(self._on_connect)
        api.set_timeout(self.command_timeout)
        log.info("connected to %s, firmware %s", where, api.version)

    def _on_error_warn(self, item):
        if item.get("error_code") or item.get("warn_code"):
            self._alarm.set()

    def _on_connect(self, item):
        if not item.get("connected", True):
            self._alarm.set()

    def _startup(self, operator: bool = False):
        """The controller's codes first (nothing cleared before they are read), then the cell's
        settings; a safety setting found stricter than the cell's stays (`self.found`)."""
        api = self._api()
        err, warn = self._codes(fresh=True)
        if err:
            c = errors_xarm.error(err)
            if c.needs_operator and not operator:
                e = XArmError(ErrorCode.ESTOP, f"{c.line()}: pending on the controller at connect; "
                              + CLEAR_HINT.format(ip=self.ip), err, warn, True)
                self.error, self.error_detail = e.code, e.detail
                raise e
            log.warning("clearing a pending %s", c.line())
        if warn:
            log.warning("clearing a pending %s", errors_xarm.warning(warn).line())
        self._call("clean_warn", check=False)
        self._call("clean_error", check=False)
        err, warn = self._codes(fresh=True)
        if err:
            c = errors_xarm.error(err)
            raise XArmError(ErrorCode.ESTOP, f"{c.line()}: it stays after clean_error", err, warn, True)
        self._call("motion_enable", True)
        # cell settings, in position mode with the arm idle (set_collision_sensitivity waits for
        # all tasks to finish); lost at a controller reboot unless saved: set at every connect
        self._ready_mode(0)
        self._safety_settings(api)
        self._call("set_tcp_offset", [0, 0, TCP_OFFSET_MM, 0, 0, 0], is_radian=True, wait=False)
        self._call("set_tcp_load", *payload_for(None))
        self._ready_mode()
        for name, arg in (("set_gripper_enable", True), ("set_gripper_mode", 0), ("set_gripper_speed", GRIP_SPEED)):
            self._call(name, arg)
        code, pos = api.get_gripper_position()
        if code == 0 and pos is not None:
            self.grip_counts = int(pos)
        # firmware >= 3.4.3 reports its motion (get_gripper_status: 0 reached, 1 moving, 2 stopped
        # on an object); an older gripper (or none answering): fall back to watching the position
        self.grip_status = _gripper_reports_status(api)
        self.error, self.error_detail = ErrorCode.OK, ""

    def _found_settings(self, api) -> dict:
        """The controller's safety settings now (the report, and a fresh reduced-mode query)."""
        code, reduced = api.get_reduced_mode()
        # SDKs before 1.18 report neither the report's reduced-mode flag nor the fence flag as
        # properties: the query above (and the fence call, which start-up checks) stand in
        report = getattr(api, "is_reduced_mode", False)
        return dict(collision_sensitivity=int(api.collision_sensitivity or 0),
                    reduced_mode=bool(report or (code == 0 and reduced)),
                    fence_mode=bool(getattr(api, "is_fence_mode", False)),
                    reduced_tcp_speed=float(getattr(api, "reduced_max_tcp_speed", 0.0) or 0.0),
                    reduced_joint_speed=float(getattr(api, "reduced_max_joint_speed", 0.0) or 0.0),
                    reduced_limits_known=hasattr(api, "reduced_max_tcp_speed") and hasattr(api, "reduced_max_joint_speed"))

    def _safety_settings(self, api):
        """Collision sensitivity, self-collision detection, fence, reduced mode: the cell's, or
        what the controller has where that is stricter; any failing call refuses to start."""
        found = self.found = self._found_settings(api)
        sens = max(self.collision_sensitivity, found["collision_sensitivity"])
        if sens != self.collision_sensitivity:
            log.info("collision sensitivity stays at %d (found; the cell's is %d)", sens, self.collision_sensitivity)
        self._call("set_collision_sensitivity", sens)
        self._call("set_self_collision_detection", True)
        if self.fence is not None:
            self._call("set_reduced_tcp_boundary", self._boundary_mm())
            self._call("set_fence_mode", True)
        reduced = self.reduced_mode or found["reduced_mode"]
        if reduced and not self.reduced_mode:
            log.info("reduced mode stays on (found on; the cell's setting is off)")
        if reduced and found["reduced_mode"] and not found.get("reduced_limits_known", True):
            log.info("reduced mode found on with limits this SDK cannot read: they stay as they are")
        elif reduced:
            joint = float(np.max(self.limits.max_vel)) * self.speed * 1.25
            tcp = 250.0
            if found["reduced_mode"]:           # never faster than the reduced limits found
                joint = min(joint, found["reduced_joint_speed"] or joint)
                tcp = min(tcp, found["reduced_tcp_speed"] or tcp)
            self._call("set_reduced_max_joint_speed", joint, is_radian=True)
            self._call("set_reduced_max_tcp_speed", tcp)
        self._call("set_reduced_mode", reduced)

    def _boundary_mm(self) -> list:
        """The cell's fence (table frame, m) as the controller's TCP boundary (base frame, mm):
        [x_max, x_min, y_max, y_min, z_max, z_min]."""
        lo = (np.asarray(self.fence.min) - self.base) * 1000
        hi = (np.asarray(self.fence.max) - self.base) * 1000
        return [int(math.floor(hi[0])), int(math.ceil(lo[0])), int(math.floor(hi[1])), int(math.ceil(lo[1])),
                int(math.floor(hi[2])), int(math.ceil(lo[2]))]

    def _ready_mode(self, mode: int | None = None):
        """set_mode(mode) + set_state(0), then wait until the reports show it."""
        mode = MODES[self.mode] if mode is None else mode
        self._call("set_mode", mode)
        self._call("set_state", 0)
        api, t_end = self._api(), time.monotonic() + 1.5
        while time.monotonic() < t_end:
            if api.mode == mode and api.state in (1, 2):
                return
            time.sleep(0.02)
        raise self._failure(f"the controller did not enter mode {mode} (mode {api.mode}, state {api.state})")

    def _api(self):
        if self.api is None or not self.api.connected:
            raise XArmError(ErrorCode.NOT_CONNECTED, f"not connected to the xArm at {self.ip}"
                            + (" (the connection was lost; clear_error() reconnects)" if self.api else ""))
        return self.api

    def _call(self, name, *args, check=True, **kw):
        """An SDK call; a non-zero code raises XArmError naming the call and the reason."""
        api = self._api()
        ret = getattr(api, name)(*args, **kw)
        code = ret[0] if isinstance(ret, (tuple, list)) else ret
        if check and code != 0:
            raise self._failure(f"{name} failed", code)
        return ret

    def _codes(self, fresh=False):
        api = self.api
        if api is None:
            return 0, 0
        if fresh and api.connected:
            code, ew = api.get_err_warn_code()
            if code == 0:
                return int(ew[0]), int(ew[1])
        return int(api.error_code), int(api.warn_code)

    def _failure(self, what: str, code: int = 0, t: float | None = None) -> XArmError:
        """Classify a failed call or an alarm into one XArmError (and latch it)."""
        at = f" at t={t:.2f} s of the trajectory" if t is not None else ""
        api = self.api
        lost = api is None or not api.connected or code in (-1, 8) or (code == 3 and self._peer_closed())
        if lost:
            e = XArmError(ErrorCode.NOT_CONNECTED, f"{what}{at}: the connection to the xArm controller at "
                          f"{self.ip} was lost; the arm holds its last target; clear_error() reconnects "
                          f"(the motion is not resumed)")
        elif code == 3:
            e = XArmError(ErrorCode.NOT_CONNECTED, f"{what}{at}: the controller stopped answering (no reply "
                          f"within {self.command_timeout:.1f} s); stopped; check the controller, then clear_error()")
        else:
            err, warn = self._codes(fresh=True)
            if err:
                c = errors_xarm.error(err)
                e = XArmError(ErrorCode.ESTOP, f"{what}{at}: {c.line()}; the arm stopped", err, warn,
                              c.needs_operator)
            elif warn:
                c = errors_xarm.warning(warn)
                e = XArmError(ErrorCode.ESTOP, f"{what}{at}: {c.line()}; the arm stopped", 0, warn, False)
            else:
                e = XArmError(ErrorCode.ESTOP, f"{what}{at}: {API_CODES.get(code, f'SDK code {code}')} "
                              f"(state {api.state}, mode {api.mode}); stopped")
        self.error, self.error_detail = e.code, e.detail
        return e

    def _peer_closed(self) -> bool:
        """The controller closed the command socket (the SDK notices only ~0.6 s later)."""
        try:
            sock = self.api._arm._stream.com
            if not select.select([sock], [], [], 0)[0]:
                return False                          # nothing to read: open (and silent)
            return sock.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT) == b""
        except (BlockingIOError, InterruptedError, socket.timeout, AttributeError):
            return False
        except (OSError, ValueError):                 # reset, or already closed by the SDK
            return True

    def close(self) -> None:
        """Halt a moving arm (set_state(4)), let the motion's thread notice, then disconnect."""
        self._abort.set()
        if self._moving:
            self._halt()
        got = self._lock.acquire(timeout=max(1.0, 4 * self.command_timeout))
        try:
            self._close_api()
        finally:
            if got:
                self._lock.release()

    def _close_api(self):
        api, self.api = self.api, None
        if api is not None:
            with contextlib.suppress(Exception), contextlib.redirect_stdout(io.StringIO()):
                api.release_error_warn_changed_callback(self._on_error_warn)
                api.release_connect_changed_callback(self._on_connect)
                api.disconnect()

    # -- state ---------------------------------------------------------------------------------
    def state(self) -> XArmState:
        api = self.api
        connected = api is not None and api.connected
        q, qd, err, warn, cstate, mode = np.zeros(7), np.zeros(7), 0, 0, 0, 0
        if api is not None:
            q = np.asarray(api.angles, float)
            if connected:
                code, fresh = api.get_servo_angle(is_radian=True)
                if code == 0:
                    q = np.asarray(fresh, float)
            qd = np.asarray(api.realtime_joint_speeds, float)
            err, warn, cstate, mode = int(api.error_code), int(api.warn_code), int(api.state), int(api.mode)
        code = self.error if connected or self.error != ErrorCode.OK else ErrorCode.NOT_CONNECTED
        return XArmState(q, qd, gripper_width(self.grip_counts), self.holding, int(code), int(self.warning),
                         time.monotonic(), err, warn, cstate, mode, self.grip_counts)

    def _ready(self):
        self._api()
        if self.error != ErrorCode.OK:
            raise XArmError(self.error, f"nothing sent: clear the error first ({self.error_detail})"
                            if self.error_detail else "nothing sent: clear the error first",
                            needs_operator=self._foreign_stop)
        if self._abort.is_set():
            raise XArmError(ErrorCode.ESTOP, "stopped by stop()/estop(): nothing sent; the stop stands until "
                            "clear_error()")

    def _preflight(self):
        """Right before a motion is sent (after the gate and the operator's prompt): the stop flag,
        the driver's latched error, the controller's codes and its state, all read again. A
        controller found stopped or in another mode is refused and latched, never re-armed."""
        self._ready()
        err, warn = self._codes(fresh=True)
        if err or warn:
            c = errors_xarm.error(err) if err else errors_xarm.warning(warn)
            e = XArmError(ErrorCode.ESTOP, f"{c.line()}: pending before the motion; nothing sent", err, warn,
                          c.needs_operator)
            self.error, self.error_detail = e.code, e.detail
            raise e
        api = self.api
        code, state = api.get_state()
        if code != 0:
            raise self._failure("get_state before the motion", code)
        if state not in (1, 2) or api.mode != MODES[self.mode]:
            self._foreign_stop = True
            e = XArmError(ErrorCode.ESTOP, f"the controller is {STATES.get(state, 'not ready')} (state {state}, "
                          f"mode {api.mode}) and this driver did not stop it (UFACTORY Studio, another SDK "
                          f"client or the controller): not re-armed; nothing sent; an operator checks the cell, "
                          f"then clear_error(operator=True)", needs_operator=True)
            self.error, self.error_detail = e.code, e.detail
            raise e

    # -- motion --------------------------------------------------------------------------------
    def execute(self, trajectory: Trajectory) -> None:
        """The gate (checks, dry run, the operator's prompt), the driver's own checks, then the
        preflight (a stop or a fault during the gate stands), then the motion."""
        with self._lock:
            self._ready()
            if self.gate is not None:
                res = self.gate.check(trajectory, current_q=self.state().joints)
                if not res.ok:
                    raise XArmError(ErrorCode.BAD_TRAJECTORY, f"safety gate: {res.reason}")
                trajectory = res.trajectory
            why = limit_violation(trajectory, self.limits)
            q = self.state().joints
            if why is None and np.max(np.abs(trajectory.q[0] - q)) > START_TOL:
                why = f"starts {np.max(np.abs(trajectory.q[0] - q)):.3f} rad away from the arm"
            if why:
                raise XArmError(ErrorCode.BAD_TRAJECTORY, why)
            self._preflight()
            self._moving = True
            try:
                if self.mode == "servo":
                    self._stream_servo(trajectory)
                else:
                    self._stream_online(trajectory)
                self._settle(trajectory)
            finally:
                self._moving = False

    def execute_msg(self, msg, stop=None) -> None:
        """A TrajectoryMsg: its segments (motion and gripper phases) in order, through execute()
        and the gripper calls; setting the `stop` Event e-stops the arm within one sample. The
        gate refuses a gripper action outside the phase named for it before anything moves."""
        segments = segments_of(msg, self.limits)
        if self.gate is not None:
            verdict = self.gate.check_segments(segments)
            if not verdict.ok:
                raise XArmError(ErrorCode.BAD_TRAJECTORY, f"refused by the safety gate: {verdict.reason}")
        play(self, segments, stop)

    def _report_state(self) -> XArmState:
        """The state from the last report (no controller traffic): for on_step."""
        api = self.api
        return XArmState(np.asarray(api.angles, float), np.asarray(api.realtime_joint_speeds, float),
                         gripper_width(self.grip_counts), self.holding, int(self.error), int(self.warning),
                         time.monotonic(), int(api.error_code), int(api.warn_code), int(api.state), int(api.mode),
                         self.grip_counts)

    def _step_hook(self, k):
        if self.on_step is not None and k % 5 == 0:
            with contextlib.suppress(Exception):
                self.on_step(self._report_state())

    def _wait_until(self, target: float):
        while True:
            left = target - self.clock()
            if left <= 0:
                return
            time.sleep(left - 0.0015 if left > 0.002 else 0)

    def _check_alarm(self, k, t):
        api = self.api
        if self._abort.is_set():
            raise self._stopped(t)
        if not api.connected or self._peer_closed():
            raise self._failure("streaming", -1, t)
        if self._alarm.is_set() or api.error_code or api.warn_code or getattr(api._arm.arm_cmd, "has_err_warn", False):
            err, warn = self._codes(fresh=True)
            if err or warn:
                self._halt()
                raise self._failure("streaming", 1, t)
            self._alarm.clear()

    def _stopped(self, t):
        at = f" at t={t:.2f} s of the trajectory" if t is not None else ""
        return XArmError(self.error if self.error != ErrorCode.OK else ErrorCode.ESTOP,
                         f"stopped{at} by stop()/estop()")

    def _stream_servo(self, traj: Trajectory):
        api = self.api
        n = len(traj)
        period = float(np.median(np.diff(traj.t))) if n > 1 else 0.01
        t0 = start = self.clock()
        late_max, slips, rtt_max, gap_min, sent = 0.0, 0, 0.0, math.inf, 0.0
        self._track_errs, self._track_cart = [], []
        for k in range(n):
            target = t0 + float(traj.t[k])
            self._wait_until(target)
            now = self.clock()
            late = now - target
            late_max = max(late_max, late)
            if late > period / 2:                   # fell behind: shift the time base, never bunch samples
                t0 += late
                slips += 1
            self._check_alarm(k, float(traj.t[k]))
            if k:
                gap_min = min(gap_min, now - sent)
            sent = now
            code = api.set_servo_angle_j([float(x) for x in traj.q[k]], is_radian=True)
            rtt_max = max(rtt_max, self.clock() - now)
            if code != 0:
                self._halt(code)
                raise self._failure("set_servo_angle_j", code, float(traj.t[k]))
            if k % TRACK_EVERY == TRACK_EVERY - 1:
                self._track(traj, k)
            self._step_hook(k)
        self.last_stats = dict(mode="servo", samples=n, period=period, start=start, duration=self.clock() - start,
                               late_max=late_max, slips=slips, rtt_max=rtt_max, min_interval=gap_min,
                               track_errors=list(self._track_errs), track_cartesian=list(self._track_cart))

    def _stream_online(self, traj: Trajectory):
        """Mode 6: the samples as targets of the controller's online planner (kept for comparison)."""
        api = self.api
        step = 1 if not self.online_rate else max(1, int(round(1.0 / (self.online_rate * np.median(np.diff(traj.t))))))
        idx = list(range(0, len(traj), step))
        if idx[-1] != len(traj) - 1:
            idx.append(len(traj) - 1)
        vmax = float(min(math.pi, max(1e-3, np.max(np.abs(traj.qd)) * 1.2)))
        amax = float(min(20.0, max(0.05, np.max(np.abs(traj.qdd)) * 1.2)))
        t0 = self.clock()
        for k in idx:
            self._wait_until(t0 + float(traj.t[k]))
            self._check_alarm(k, float(traj.t[k]))
            code = api.set_servo_angle(angle=[float(x) for x in traj.q[k]], speed=vmax, mvacc=amax, wait=False,
                                       is_radian=True)
            if code != 0:
                self._halt(code)
                raise self._failure("set_servo_angle", code, float(traj.t[k]))
            self._step_hook(0)
        self.last_stats = dict(mode="online", samples=len(idx), vmax=vmax, amax=amax, start=t0,
                               duration=self.clock() - t0)

    def _track(self, traj: Trajectory, k: int):
        code, q = self.api.get_servo_angle(is_radian=True)
        if code != 0:
            self._halt(code)
            raise self._failure("get_servo_angle", code, float(traj.t[k]))
        window = traj.q[max(0, k - 15): k + 1]
        err = float(np.min(np.max(np.abs(window - np.asarray(q)), axis=1)))
        self._track_errs.append(err)
        at = f"t={traj.t[k]:.2f} s"
        if err > TRACK_TOL:
            self._stop_tracking(f"{err:.3f} rad off", f"the arm is {err:.3f} rad off the trajectory at {at}", at)
        cart = cartesian_deviation(q, window)
        self._track_cart.append(cart)
        if cart > CART_TRACK_TOL:
            self._stop_tracking(f"{cart * 1000:.1f} mm off", f"the arm is {cart * 1000:.1f} mm off its planned sweep "
                                f"at {at} (the planner's clearance is {LINK_PAD * 1000:.0f} mm)", at)

    def _stop_tracking(self, short: str, said: str, at: str):
        self._halt()
        self.error, self.error_detail = ErrorCode.TRACKING, f"{short} at {at}"
        raise XArmError(ErrorCode.TRACKING, f"{said}; stopped")

    def _settle(self, traj: Trajectory):
        goal = traj.q[-1]
        t_end = time.monotonic() + SETTLE_TIMEOUT
        err = math.inf
        while time.monotonic() < t_end:
            self._check_alarm(len(traj) - 1, traj.duration)
            code, q = self.api.get_servo_angle(is_radian=True)
            if code == 0:
                err = float(np.max(np.abs(np.asarray(q) - goal)))
                if err < SETTLE_TOL:
                    return
            time.sleep(0.02)
        if err > SETTLE_MAX:
            self._halt()
            self.error, self.error_detail = ErrorCode.TRACKING, f"{err:.3f} rad short of the goal"
            raise XArmError(ErrorCode.TRACKING, f"the arm stopped {err:.3f} rad short of the trajectory's end")
        log.info("settled %.4f rad from the goal after %.1f s", err, SETTLE_TIMEOUT)

    def _halt(self, code: int = 0):
        """Stop the arm (one set_state(4); bounded by the command timeout)."""
        api = self.api
        if api is None or not api.connected or code in (3, 8, -1):
            log.debug("halt skipped (%s)", "no connection" if api is None or not api.connected else f"code {code}")
            return
        try:
            ret = api.set_state(4)
            log.debug("halt: set_state(4) -> %s", ret)
        except Exception as e:                       # the SDK raises bare Exceptions
            log.debug("halt: set_state(4) raised %s", e)

    def stop(self) -> None:
        """A controlled stop, from any thread: set_state(4) at once (the arm holds where it is),
        and the motion's thread stops sending within a sample. The stop stands: the arm is not
        re-armed, and the next motion is refused until clear_error()."""
        self._abort.set()
        self._halt()
        if self._lock.acquire(timeout=max(1.0, 4 * self.command_timeout)):   # the stream has let go
            self._lock.release()

    def estop(self) -> None:
        """Stop now and latch ESTOP (the SDK's emergency_stop: set_state(4) until it holds)."""
        self._abort.set()
        self.error, self.error_detail = ErrorCode.ESTOP, "e-stop"
        api = self.api
        if api is not None and api.connected:
            with contextlib.suppress(Exception):
                api.emergency_stop()

    def clear_error(self, operator: bool = False) -> None:
        """Reconnect if the connection was lost, then clean_error -> motion_enable(True) ->
        set_state(0). Controller errors that need an operator are refused unless operator=True.
        Nothing is resumed: plan again from state().joints."""
        with self._lock:
            if self.api is None or not self.api.connected or self.error == ErrorCode.NOT_CONNECTED:
                self._open_with_retries()           # a fresh session after a lost or stalled one
            err, warn = self._codes(fresh=True)
            if err and errors_xarm.error(err).needs_operator and not operator:
                c = errors_xarm.error(err)
                raise XArmError(ErrorCode.ESTOP, f"{c.line()}: an operator must check the cell, then call "
                                "clear_error(operator=True)", err, warn, True)
            if self._foreign_stop and not operator:
                raise XArmError(ErrorCode.ESTOP, self.error_detail or "the controller was stopped by another "
                                "client: clear_error(operator=True) once an operator has checked the cell",
                                needs_operator=True)
            self._startup_or_halt(operator=operator)
            self.warning = WarningCode.NONE
            self._abort.clear()
            self._foreign_stop = False

    def home(self) -> None:
        q = self.state().joints
        if self._home is None:
            from cell.planner.robot import home_q
            self._home = home_q()
        self.execute(time_path(np.stack([q, self._home]), self.limits))

    # -- gripper -------------------------------------------------------------------------------
    def gripper_position(self, width: float) -> None:
        with self._lock:
            self._preflight()
            self._grip(gripper_counts(width))

    def gripper_close(self) -> None:
        with self._lock:
            self._preflight()
            counts = self._grip(GRIP_CLOSED)
            self.holding = GRIP_CLOSED + HOLD_MARGIN < counts < GRIP_OPEN - HOLD_MARGIN
            if self.holding:
                self.warning = WarningCode.NONE
                self._call("set_tcp_load", *payload_for(self.block_length))
            else:
                self.warning = WarningCode.GRASP_EMPTY

    def gripper_open(self) -> None:
        with self._lock:
            self._preflight()
            was = self.holding
            self._grip(GRIP_OPEN)
            self.holding = False
            if was:
                self._call("set_tcp_load", *payload_for(None))

    def _grip(self, target: int) -> int:
        api = self.api
        code = api.set_gripper_position(int(target), wait=False)
        if code != 0:
            raise self._failure("set_gripper_position", code)
        t_end = time.monotonic() + GRIP_TIMEOUT
        last, still, pos, polls, moved = None, 0, None, 0, False
        while time.monotonic() < t_end:
            time.sleep(0.05)
            polls += 1
            self._check_alarm(0, None)
            code, p = api.get_gripper_position()
            if code != 0 or p is None:
                if not api.connected:
                    raise self._failure("get_gripper_position", -1)
                continue
            pos = int(p)
            if self.grip_status:
                # The gripper's own verdict: a position that looks still for 0.15 s may only mean
                # the gripper has not started yet, and lifting before the grasp closes drops the block.
                code, st = api.get_gripper_status()
                if code == 0:
                    if st & 0x03 == 1:
                        moved = True
                    elif moved or abs(pos - target) <= 2 or polls >= 20:   # done once it moved (the SDK's rule)
                        break
                    continue
            if abs(pos - target) <= 2:
                break
            still = still + 1 if last is not None and abs(pos - last) <= 1 else 0
            if still >= 3:                            # stopped short: on a block
                break
            last = pos
        else:
            raise self._failure(f"the gripper did not reach {target} within {GRIP_TIMEOUT:.0f} s "
                                f"(at {pos})", 100)
        self.grip_counts = pos
        return pos
