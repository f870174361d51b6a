"""The emulated xArm controller: the state machine behind the protocol, driving a TwinArm.

States as the SDK documents them: 1 in motion, 2 sleeping (ready, idle), 3 suspended,
4 stopped (after start-up, set_state(4), set_mode, or an error). Motion needs motors enabled,
no error and set_state(0). Modes: 1 servo (MOVE_SERVOJ: the latest sample is the target, the
caller owns the timing), 6 joint online planning and 0 position (MOVE_JOINT: a Ruckig
jerk-limited profile to the target, replanned on every new target in mode 6, queued in mode 0).

Physics runs in real time (`run`, a thread: 1/240 s steps paced by the wall clock) on the twin's
position controllers, as TwinArm.execute commands them. The xArm gripper is emulated at its
RS-485 register level (what the SDK's modbus gripper calls read and write): position 0..850,
opening = pos / 850 * 0.085 m, blocks between the pads stop the fingers and are then held.

Emulator assumptions (not read from a manual): set_mode leaves the arm in state 4 until
set_state(0); a servo sample implying more than 180 deg/s raises C24 (`strict`); leaving the
joint limits raises C23 and leaving the TCP boundary with fence mode on raises C35.

Long: the emulated controller answers every register the SDK sends, in one table with the
state those answers share.
"""
from __future__ import annotations

import math
import struct
import threading
import time

import numpy as np

from cell.core.xarm7 import JOINT_LIMITS, fk_dh
from cell.emulator import protocol as P
from cell.emulator.faults import FaultSpec
from cell.emulator.recording import HW_JOINT_SPEED, Recording
from cell.planner.robot import FINGER_CLOSED, FINGER_OPEN, FINGER_OPEN_GAP

VERSION = "2.3.0"                    # feedback messages (>= 2.0.102), protocol id 3 (>= 1.8.6)
ROBOT_SN, BOX_SN = "XI1300EMU0001", "AC1300EMU0001"
GRIP_MAX = 850
GRIP_STILL_STEPS = 6                 # steps without finger motion: the gripper stopped
JOINT_JERK = 20.0                    # rad/s^3, the online planner's jerk (the report's p2p jerk)
SERVO_HOLD = 2.5                     # servo periods after the last sample: the velocity feed-forward ends


def tcp_pose(q, tcp_offset=(0.0,) * 6) -> list:
    """[x, y, z] mm and roll, pitch, yaw rad of the TCP (flange + tcp_offset) in the base frame."""
    T = fk_dh(q)
    pos = T[:3, 3] * 1000 + T[:3, :3] @ np.array(tcp_offset[:3], float)
    return [*map(float, pos), *P.rpy_from_matrix(T[:3, :3])]


class EmulatedController:
    def __init__(self, arm=None, scene=None, home=None, version: str = VERSION, vel_limit: float = HW_JOINT_SPEED,
                 strict: bool = True, faults=(), clock=time.monotonic):
        if arm is None:
            from cell.core.scene import make_scene
            from cell.drivers.twin import TwinArm
            arm = TwinArm(scene=scene or make_scene([0.2, 0.2, 0.2], gap=0.6), home=home)
            arm.connect()
        self.arm = arm
        self.version = version
        self.strict = strict
        self.clock = clock
        self.t0 = clock()
        self.lock = threading.RLock()
        self.recording = Recording(vel_limit)
        self.faults: list[FaultSpec] = list(faults)
        self.hooks = {}                              # "drop" / "stall" -> callables (the server's)
        # fake: protocol function names (P.NAMES, e.g. "SET_FENSE_ON") this controller answers as
        # invalid (the SDK's code 10), as a controller that refuses or lacks the command would
        self.fake_refused: set = set()
        self.dt = arm.dt
        # controller state
        self.state, self.mode, self.enabled = 4, 0, False
        self.error = self.warn = 0
        self.sticky = False
        self.collis_sens, self.teach_sens = 3, 3
        self.tcp_offset = [0.0] * 6                   # mm, rad
        self.tcp_load = [0.0] * 4                     # kg, mm
        self.reduced = self.fence = 0
        self.boundary = [9999, -9999, 9999, -9999, 9999, -9999]     # mm: x max, x min, y max, y min, z max, z min
        self.reduced_tcp_speed, self.reduced_joint_speed = 250.0, math.pi
        self.feedback_type = 0
        self.feedback_due: list = []                  # (tid, prot) answered when the motion is done
        self.counter = 0
        # motion
        q, _ = arm._arm()
        self.hold_q = q.copy()
        self.servo_target = None
        self.servo_vel = np.zeros(7)
        self.servo_t = self.servo_dt = 0.0
        self.last_servo_t = None
        self.motion_t0 = None                         # first motion command: fault times count from it
        self.releases: list = []                      # when the gripper let go of a block (faults /releaseN)
        self.queue: list = []                         # mode 0 targets
        self._otg_init()
        self.steps = 0
        self.overruns = 0
        # gripper registers
        self.grip = dict(enabled=0, mode=0, speed=0, err=0, status=0, target=GRIP_MAX, active=False, steps=0,
                         still=0, last=None, closing=False)

    # -- time ------------------------------------------------------------------------------------
    def now(self) -> float:
        return self.clock() - self.t0

    def _event(self, text):
        self.recording.event(round(self.now(), 4), text)

    # -- the command dispatcher ---------------------------------------------------------------------
    def handle(self, funcode: int, payload: bytes, tid: int = 0, prot: int = 2):
        """(data, state flags) for one request."""
        with self.lock:
            name = P.NAMES.get(funcode)
            if name is None:
                self.recording.unknown[funcode] += 1
                return b"", self.flags() | P.FLAG_INVALID
            self.recording.commands[name] += 1
            if name in self.fake_refused:
                self._event(f"{name} refused (fake)")
                return b"", self.flags() | P.FLAG_INVALID
            data = getattr(self, "_" + name.lower())(payload, tid, prot)
            return (data or b""), self.flags()

    def flags(self) -> int:
        f = 0
        if self.error:
            f |= P.FLAG_ERROR
        if self.warn:
            f |= P.FLAG_WARN
        if not self.enabled or self.state in (4, 5):
            f |= P.FLAG_NOT_READY
        return f

    def motion_ok(self) -> bool:
        return self.enabled and self.error == 0 and self.state in (0, 1, 2)

    # -- info --------------------------------------------------------------------------------------
    def _get_version(self, *_):
        return f"7,7,{ROBOT_SN},{BOX_SN},v{self.version}".encode().ljust(40, b"\0")

    def _get_robot_sn(self, *_):
        return f"{ROBOT_SN}\0{BOX_SN}\0".encode().ljust(40, b"\0")

    def _check_verify(self, *_):
        return b"\0"

    def _system_control(self, *_):
        return b""

    def _get_state(self, *_):
        return bytes([self.state])

    def _get_cmdnum(self, *_):
        return struct.pack(">H", len(self.queue))

    def _get_error(self, *_):
        return bytes([self.error, self.warn])

    def _get_tcp_pose(self, *_):
        return P.pack_fp32s(self.tcp_pose(self.arm._arm()[0]))

    def _get_joint_pos(self, payload, *_):
        q, qd = self.arm._arm()
        if not payload:
            return P.pack_fp32s(q)
        n = payload[0] & 0x0F
        return P.pack_fp32s(list(q) + list(qd) + [0.0] * 7)[: 28 * n]

    def _get_reduced_mode(self, *_):
        return bytes([self.reduced])

    # -- state and mode ------------------------------------------------------------------------
    def _motion_en(self, payload, *_):
        self.enabled = bool(payload[1]) if len(payload) > 1 else True
        if not self.enabled:
            self._stop(4)
        self._event(f"motion_enable({int(self.enabled)})")

    def _set_state(self, payload, *_):
        s = payload[0]
        if s == 0:
            if self.error == 0 and self.enabled:
                self.state = 2
                self._resume()
            else:
                self._event(f"set_state(0) refused: error C{self.error}, enabled {int(self.enabled)}")
        elif s == 3:
            self._stop(3)
        elif s in (4, 6):
            self._stop(4)
        self._event(f"set_state({s}) -> {self.state}")

    def _set_mode(self, payload, *_):
        self.mode = payload[0]
        self._stop(4)                         # the new mode takes effect with set_state(0)
        self._event(f"set_mode({self.mode})")

    def _clean_err(self, *_):
        if self.error and not self.sticky:
            self._event(f"clean_error: C{self.error} cleared")
            self.error = 0
        elif self.error:
            self._event(f"clean_error: C{self.error} stays (sticky)")

    def _clean_war(self, *_):
        if self.warn:
            self._event(f"clean_warn: W{self.warn} cleared")
        self.warn = 0

    def _set_brake(self, *_):
        return b""

    def _stop(self, state):
        self.state = state
        q, _ = self.arm._arm()
        self.hold_q = q.copy()
        self.servo_target = None
        self.last_servo_t = None
        self.queue.clear()
        self._otg_init()

    def _resume(self):
        q, _ = self.arm._arm()
        self.hold_q = q.copy()
        self.servo_target = None
        self.last_servo_t = None
        self._otg_init()

    # -- settings ------------------------------------------------------------------------------
    def _setting(self, name, value):
        self.recording.settings[name] = value
        self._event(f"{name} = {value}")

    def _set_tcp_offset(self, payload, *_):
        self.tcp_offset = P.fp32s(payload, 6)
        self._setting("tcp_offset", [round(v, 4) for v in self.tcp_offset])

    def _set_load_param(self, payload, *_):
        self.tcp_load = P.fp32s(payload, 4)
        self._setting("tcp_load", [round(v, 4) for v in self.tcp_load])

    def _set_collis_sens(self, payload, *_):
        self.collis_sens = payload[0]
        self._setting("collision_sensitivity", self.collis_sens)

    def _set_teach_sens(self, payload, *_):
        self.teach_sens = payload[0]

    def _set_reduced_trsv(self, payload, *_):
        self.reduced_tcp_speed = P.fp32s(payload, 1)[0]
        self._setting("reduced_tcp_speed", round(self.reduced_tcp_speed, 3))

    def _set_reduced_p2pv(self, payload, *_):
        self.reduced_joint_speed = P.fp32s(payload, 1)[0]
        self._setting("reduced_joint_speed", round(self.reduced_joint_speed, 4))

    def _set_reduced_mode(self, payload, *_):
        self.reduced = payload[0] & 1
        self._setting("reduced_mode", self.reduced)

    def _set_limit_xyz(self, payload, *_):
        self.boundary = list(struct.unpack("<6i", payload[:24]))
        self._setting("tcp_boundary", self.boundary)

    def _set_fense_on(self, payload, *_):
        self.fence = payload[0] & 1
        self._setting("fence_mode", self.fence)

    def _set_gravity_dir(self, *_):
        return b""

    def _set_collis_reb(self, *_):
        return b""

    def _set_self_collis_check(self, payload, *_):
        self._setting("self_collision_detection", payload[0] if payload else 1)

    def _set_feedback_type(self, payload, *_):
        self.feedback_type = payload[0] if payload else 0

    def _feedback_check(self, payload, tid, prot):
        self.feedback_due.append((tid, prot))

    def take_feedback(self) -> list:
        """Feedback messages due now (the motion has finished)."""
        with self.lock:
            if not self.feedback_due or self.state == 1 or self.queue or self.otg_active:
                return []
            due, self.feedback_due = self.feedback_due, []
            return [P.feedback_packet(tid, prot, self.flags(), 2) for tid, prot in due]

    # -- motion commands -------------------------------------------------------------------------
    def _first_motion(self):
        if self.motion_t0 is None:
            self.motion_t0 = self.now()
            self._event("first motion command")

    def _move_servoj(self, payload, *_):
        t = self.now()
        q = np.array(P.fp32s(payload, 7))
        if self.mode != 1:
            self.recording.violation(t, f"MOVE_SERVOJ in mode {self.mode} (servo mode is 1): ignored")
            return
        if not self.motion_ok():
            self.recording.commands["MOVE_SERVOJ ignored (not ready)"] += 1
            return
        self._first_motion()
        ref = self.servo_target if self.servo_target is not None else self.arm._arm()[0]
        problems = self.recording.check_servo(t, q, ref, self.last_servo_t)
        if self.strict and problems:
            code = 23 if problems[0].startswith("position") else 24
            self._raise(code, f"servo sample refused: {problems[0]}")
            return
        if self.last_servo_t is not None and 0 < t - self.last_servo_t < 0.1:
            self.servo_dt = t - self.last_servo_t
            # velocity feed-forward over >= 30 ms of samples: single receive intervals carry this
            # process's scheduling jitter (bunched samples would kick the twin)
            base_t, base_q = self.last_servo_t, ref
            with self.recording.lock:
                for ts, qs in reversed(self.recording.servo[:-1]):
                    if t - ts > 0.1:
                        break
                    base_t, base_q = ts, qs
                    if t - ts >= 0.03:
                        break
            self.servo_vel = np.clip((q - base_q) / max(t - base_t, 1e-3), -math.pi, math.pi)
        else:
            self.servo_dt, self.servo_vel = 0.01, np.zeros(7)
        self.servo_target, self.servo_t, self.last_servo_t = q, t, t
        self.state = 1

    def _move_joint(self, payload, *_):
        t = self.now()
        vals = P.fp32s(payload, 10)
        q, spd, acc = np.array(vals[:7]), vals[7], vals[8]
        if self.mode not in (0, 6):
            self.recording.violation(t, f"MOVE_JOINT in mode {self.mode}: ignored")
            return
        if not self.motion_ok():
            self.recording.commands["MOVE_JOINT ignored (not ready)"] += 1
            return
        self._first_motion()
        with self.recording.lock:
            self.recording.joint_moves.append((t, q.copy(), spd, acc))
        lo, hi = JOINT_LIMITS
        if self.strict and ((q < lo - 1e-3) | (q > hi + 1e-3)).any():
            self._raise(23, "joint target outside the limits")
            return
        if self.strict and spd > HW_JOINT_SPEED * 1.001:
            self._raise(24, f"joint speed {spd:.2f} rad/s over the limit")
            return
        if self.mode == 0 and self.otg_active:
            self.queue.append((q, spd, acc))
        else:
            self._otg_target(q, spd, acc)
        self.state = 1

    # -- the online planner (modes 0 and 6) --------------------------------------------------------
    def _otg_init(self):
        from ruckig import InputParameter, OutputParameter, Ruckig
        self.otg = Ruckig(7, self.dt)
        self.otg_in, self.otg_out = InputParameter(7), OutputParameter(7)
        self.otg_active = False

    def _otg_target(self, q, spd, acc):
        inp = self.otg_in
        if not self.otg_active:
            cur, _ = self.arm._arm()
            inp.current_position = list(map(float, cur))
            inp.current_velocity = inp.current_acceleration = [0.0] * 7
        inp.target_position = list(map(float, q))
        inp.target_velocity = inp.target_acceleration = [0.0] * 7
        inp.max_velocity = [max(float(spd), 1e-3)] * 7
        inp.max_acceleration = [max(float(acc), 1e-2)] * 7
        inp.max_jerk = [JOINT_JERK] * 7
        self.otg_active = True

    def _otg_step(self):
        from ruckig import Result
        res = self.otg.update(self.otg_in, self.otg_out)
        if res not in (Result.Working, Result.Finished):
            self._raise(25, f"online planner: {res}")
            return self.hold_q, np.zeros(7)
        q, v = np.array(self.otg_out.new_position), np.array(self.otg_out.new_velocity)
        self.otg_out.pass_to_input(self.otg_in)
        self.hold_q = q.copy()
        if res == Result.Finished:
            self.otg_active = False
            if self.queue:
                self._otg_target(*self.queue.pop(0))
                self.otg_in.current_position = list(map(float, q))
        return q, v

    # -- faults --------------------------------------------------------------------------------------
    def _raise(self, code: int, why: str = "", sticky: bool = False):
        if self.error == 0 or sticky:
            self.error, self.sticky = code, sticky
        self._stop(4)
        self._event(f"error C{code}" + (f": {why}" if why else ""))

    def inject_error(self, code: int, sticky: bool = False):
        with self.lock:
            self._raise(code, "injected", sticky)

    def inject_warning(self, code: int):
        with self.lock:
            self.warn = code
            self._event(f"warning W{code}: injected")

    def _fire_faults(self, now):
        if self.motion_t0 is None:
            return
        for f in self.faults:
            if f.release:                               # counted from the release-th block let go of
                if f.fired or len(self.releases) < f.release or now - self.releases[f.release - 1] < f.at:
                    continue
            elif f.fired or now - self.motion_t0 < f.at:
                continue
            f.fired = True
            self._event(f"fault {f}")
            if f.kind == "error":
                self._raise(f.code, "injected", f.sticky)
            elif f.kind == "warning":
                self.warn = f.code
            elif f.kind in self.hooks:
                threading.Thread(target=self.hooks[f.kind], daemon=True).start()

    # -- kinematics for the reports ------------------------------------------------------------------
    def tcp_pose(self, q) -> list:
        return tcp_pose(q, self.tcp_offset)

    def report(self, size: int) -> bytes:
        with self.lock:
            q, qd = self.arm._arm()
            self.counter += 1
            en = 0xFF if self.enabled else 0
            pose = self.tcp_pose(q)
            return P.report_packet(
                size, state=self.state, mode=self.mode, cmdnum=len(self.queue), joints=q, pose=pose,
                brake=en, enable=en, error=self.error, warn=self.warn, tcp_offset=self.tcp_offset,
                tcp_load=self.tcp_load, collis_sens=self.collis_sens, teach_sens=self.teach_sens,
                version=f"v{self.version}", joint_speeds=qd, counter=self.counter, reduced_mode=self.reduced,
                fence_mode=self.fence, boundary=self.boundary, reduced_tcp_speed=self.reduced_tcp_speed,
                reduced_joint_speed=self.reduced_joint_speed, joint_limits=list(zip(*JOINT_LIMITS)))

    # -- the xArm gripper on the tool RS-485 bus ---------------------------------------------------------
    def _tgpio_mb_tiout(self, *_):
        return b""

    def _tgpio_err(self, *_):
        return bytes([0, 0])

    def _tgpio_w16b(self, *_):
        return b""

    def _tgpio_w32b(self, *_):
        return b""

    def _tgpio_r16b(self, payload, *_):
        addr = int.from_bytes(payload[1:3], "big")
        value = P.BAUDRATES.index(2000000) if addr == P.REG_MODBUS_BAUDRATE else 0
        return struct.pack(">i", value)

    _tgpio_r32b = _tgpio_r16b

    def _rs485_rtu(self, payload, *_):
        host, slave, fc = payload[0], payload[1], payload[2]
        addr, count = int.from_bytes(payload[3:5], "big"), int.from_bytes(payload[5:7], "big")
        if slave != P.GRIPPER_ID:
            return bytes([host, slave, fc | 0x80, 0x0B])          # gateway: no answer from that device
        if fc == 0x03:
            regs = [self._grip_read(addr + i) for i in range(count)]
            return bytes([host, slave, 0x03, 2 * count]) + b"".join(struct.pack(">H", r & 0xFFFF) for r in regs)
        if fc == 0x10:
            regs = [int.from_bytes(payload[8 + 2 * i:10 + 2 * i], "big") for i in range(count)]
            self._grip_write(addr, regs)
            return bytes([host, slave, 0x10]) + bytes(payload[3:7])
        return bytes([host, slave, fc | 0x80, 0x01])

    def gripper_pos(self) -> int:
        return int(round(self._gap() / FINGER_OPEN_GAP * GRIP_MAX))

    def _gap(self) -> float:
        a = self.arm
        return FINGER_OPEN_GAP - sum(a.p.getJointState(a.body, f)[0] for f in a.fingers)

    def _grip_read(self, addr):
        g = self.grip
        pos = self.gripper_pos() & 0xFFFFFFFF
        return {P.GRIP_STATUS: g["status"], P.GRIP_ERR: g["err"], P.GRIP_EN: g["enabled"], P.GRIP_MODE: g["mode"],
                P.GRIP_SPEED: g["speed"], P.GRIP_TARGET: (g["target"] >> 16) & 0xFFFF,
                P.GRIP_TARGET + 1: g["target"] & 0xFFFF, P.GRIP_POS: pos >> 16, P.GRIP_POS + 1: pos & 0xFFFF,
                P.GRIP_VERSION[0]: 3, P.GRIP_VERSION[1]: 4, P.GRIP_VERSION[2]: 3}.get(addr, 0)

    def _grip_write(self, addr, regs):
        g = self.grip
        if addr == P.GRIP_EN:
            g["enabled"] = regs[0]
        elif addr == P.GRIP_MODE:
            g["mode"] = regs[0]
        elif addr == P.GRIP_SPEED:
            g["speed"] = regs[0]
        elif addr == P.GRIP_RESET_ERR:
            g["err"] = 0
        elif addr == P.GRIP_TARGET and len(regs) >= 2:
            target = struct.unpack(">i", struct.pack(">HH", regs[0], regs[1]))[0]
            self._grip_start(target)

    def _grip_start(self, target: int):
        g = self.grip
        if not g["enabled"]:
            self._event("gripper target ignored: gripper not enabled")
            return
        target = int(min(max(target, 0), GRIP_MAX))
        width = target / GRIP_MAX * FINGER_OPEN_GAP
        a = self.arm
        g.update(target=target, active=True, steps=0, still=0, last=None, status=1,
                 closing=width < self._gap() - 1e-4)
        a._command_fingers(float(np.clip((FINGER_OPEN_GAP - width) / 2, FINGER_OPEN, FINGER_CLOSED)))
        self._event(f"gripper -> {target}")

    def _grip_tick(self):
        g = self.grip
        if not g["active"]:
            return
        a = self.arm
        now = [a.p.getJointState(a.body, f)[0] for f in a.fingers]
        if g["last"] is not None and max(abs(x - y) for x, y in zip(now, g["last"])) < 1e-6:
            g["still"] += 1
        else:
            g["still"] = 0
        g["last"], g["steps"] = now, g["steps"] + 1
        if (g["still"] >= GRIP_STILL_STEPS and g["steps"] > 12) or g["steps"] > 480:
            g["active"] = False
            reached = abs(self.gripper_pos() - g["target"]) <= 3
            if g["closing"]:
                block = a._block_between_fingers()
                if block is not None and a.held is None:
                    a._attach(block)
                    reached = False
            elif a.held is not None:                  # opened (as TwinArm: open, then let go)
                a._detach()
                self.releases.append(self.now())
            g["status"] = 0 if reached else 2
            self._event(f"gripper at {self.gripper_pos()} ({'reached' if reached else 'stopped on an object'})")

    # -- physics -------------------------------------------------------------------------------------
    def tick(self):
        """One physics step (1/240 s) of the controller and the twin."""
        with self.lock:
            now = self.now()
            self._fire_faults(now)
            a = self.arm
            zero = np.zeros(7)
            target, vel = self.hold_q, zero
            if self.motion_ok():
                if self.mode == 1 and self.servo_target is not None:
                    target = self.servo_target
                    vel = self.servo_vel if now - self.servo_t < SERVO_HOLD * max(self.servo_dt, 0.004) else zero
                elif self.mode in (0, 6) and self.otg_active:
                    target, vel = self._otg_step()
            a._command(target, vel)
            a._step()
            self.steps += 1
            self._grip_tick()
            q, qd = a._arm()
            recent = self.mode == 1 and self.servo_target is not None and now - self.servo_t < 0.1
            moving = bool(np.max(np.abs(qd)) > 0.01 or self.otg_active or recent)
            if self.error == 0 and self.state in (0, 1, 2):
                self.state = 1 if moving else 2
            if self.strict and self.error == 0 and self.steps % 4 == 0:
                self._safety(q)
            if moving and self.steps % 2 == 0:
                with self.recording.lock:
                    self.recording.actual.append((round(now, 5), q.copy()))

    def _safety(self, q):
        lo, hi = JOINT_LIMITS
        if ((q < lo - 0.01) | (q > hi + 0.01)).any():
            self._raise(23, "a joint left its limits")
        elif self.fence:
            x, y, z = self.tcp_pose(q)[:3]
            b = self.boundary
            if not (b[1] <= x <= b[0] and b[3] <= y <= b[2] and b[5] <= z <= b[4]):
                self._raise(35, f"TCP ({x:.0f}, {y:.0f}, {z:.0f}) mm outside the boundary")

    def run(self, stop: threading.Event):
        """Step the physics in real time until `stop` is set."""
        t_next = self.clock()
        while not stop.is_set():
            now = self.clock()
            if now < t_next:
                time.sleep(min(t_next - now, 0.004))
                continue
            n = 0
            while self.clock() >= t_next and n < 24:
                self.tick()
                t_next += self.dt
                n += 1
            if self.clock() - t_next > 0.1:           # far behind: do not run fast to catch up
                self.overruns += 1
                t_next = self.clock()

    # -- queries for tests -----------------------------------------------------------------------------
    def joints(self):
        with self.lock:
            return self.arm._arm()

    def block_poses(self) -> list:
        with self.lock:
            return [list(self.arm.p.getBasePositionAndOrientation(b)[0]) for b in self.arm.world.blocks]

    def close(self):
        with self.lock:
            self.otg = self.otg_in = self.otg_out = None     # Ruckig objects: freed before exit
            self.otg_active = False
            self.arm.close()
