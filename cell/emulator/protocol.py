"""The subset of the xArm controller's private TCP protocol the driver uses, as the installed
xarm-python-sdk (1.18.4) speaks it. Sources: `xarm/core/wrapper/uxbus_cmd_tcp.py` (framing),
`xarm/core/wrapper/uxbus_cmd.py` (payloads), `xarm/core/config/x_config.py` (function codes,
ports), `xarm/x3/base.py` (`_handle_report_data`: the report layout it parses) and
`xarm/x3/report.py` (the same layout as ctypes structures).

Control port 502, request:  tid u16 | protocol u16 | length u16 (= 1 + n) | function u8 | payload[n]
                  response: tid u16 | protocol u16 | length u16 (= 2 + n) | function u8 | state u8 | data[n]
Big-endian integers, little-endian float32. The response's state byte: 0x40 the controller has
an error, 0x20 a warning, 0x10 not ready to move, 0x08 the command was invalid. The protocol
field is echoed (the SDK switches from 2 to 3 after connecting to firmware >= 1.8.6).

Report ports 30001 (normal, 145 bytes) and 30002 (rich, 587 bytes): the controller pushes
packets whose first u32 is the packet's own length; the SDK hard-codes the ports (and 502).
"""
from __future__ import annotations

import math
import struct

import numpy as np

CONTROL_PORT = 502
REPORT_NORMAL_PORT = 30001
REPORT_RICH_PORT = 30002
NORMAL_SIZE = 145
RICH_SIZE = 587

# function codes (XCONF.UxbusReg)
GET_VERSION, GET_ROBOT_SN, CHECK_VERIFY = 1, 2, 3
SYSTEM_CONTROL, MOTION_EN, SET_STATE, GET_STATE, GET_CMDNUM, GET_ERROR = 10, 11, 12, 13, 14, 15
CLEAN_ERR, CLEAN_WAR, SET_BRAKE, SET_MODE = 16, 17, 18, 19
MOVE_JOINT, MOVE_SERVOJ = 23, 29
SET_TCP_OFFSET, SET_LOAD_PARAM, SET_COLLIS_SENS, SET_TEACH_SENS = 35, 36, 37, 38
GET_TCP_POSE, GET_JOINT_POS = 41, 42
SET_REDUCED_TRSV, SET_REDUCED_P2PV, GET_REDUCED_MODE, SET_REDUCED_MODE = 47, 48, 49, 50
SET_GRAVITY_DIR, SET_LIMIT_XYZ = 51, 52
SET_FENSE_ON, SET_COLLIS_REB = 59, 60
SET_SELF_COLLIS_CHECK = 77
TGPIO_MB_TIOUT, RS485_RTU, TGPIO_ERR, TGPIO_W16B, TGPIO_R16B, TGPIO_W32B, TGPIO_R32B = 123, 124, 125, 127, 128, 129, 130
FEEDBACK_CHECK, SET_FEEDBACK_TYPE = 253, 254
FEEDBACK_FUNCODE = 0xFF

_FUNCTION_NAMES = """GET_VERSION GET_ROBOT_SN CHECK_VERIFY SYSTEM_CONTROL MOTION_EN SET_STATE GET_STATE GET_CMDNUM
GET_ERROR CLEAN_ERR CLEAN_WAR SET_BRAKE SET_MODE MOVE_JOINT MOVE_SERVOJ SET_TCP_OFFSET SET_LOAD_PARAM
SET_COLLIS_SENS SET_TEACH_SENS GET_TCP_POSE GET_JOINT_POS SET_REDUCED_TRSV SET_REDUCED_P2PV GET_REDUCED_MODE
SET_REDUCED_MODE SET_GRAVITY_DIR SET_LIMIT_XYZ SET_FENSE_ON SET_COLLIS_REB SET_SELF_COLLIS_CHECK TGPIO_MB_TIOUT
RS485_RTU TGPIO_ERR TGPIO_W16B TGPIO_R16B TGPIO_W32B TGPIO_R32B FEEDBACK_CHECK SET_FEEDBACK_TYPE""".split()
NAMES = {globals()[n]: n for n in _FUNCTION_NAMES}      # function code -> name, for the recording

# response state-byte flags (uxbus_cmd_tcp.check_private_protocol)
FLAG_ERROR, FLAG_WARN, FLAG_NOT_READY, FLAG_INVALID = 0x40, 0x20, 0x10, 0x08

# end-effector RS-485 (XCONF): the controller's tool-side bus and the xArm gripper on it
ROBOT_RS485_HOST_ID = 9
GRIPPER_ID = 8
BAUDRATES = (4800, 9600, 19200, 38400, 57600, 115200, 230400, 460800, 921600, 1000000, 1500000, 2000000,
             2500000)
REG_MODBUS_BAUDRATE = 0x0A0B & 0x0FFF      # read through TGPIO_R16B
GRIP_STATUS, GRIP_ERR, GRIP_EN, GRIP_MODE, GRIP_RESET_ERR = 0x0000, 0x000F, 0x0100, 0x0101, 0x0109
GRIP_SPEED, GRIP_TARGET, GRIP_POS, GRIP_ZERO = 0x0303, 0x0700, 0x0702, 0x0817
GRIP_VERSION = (0x0801, 0x0802, 0x0803)


def frame_response(tid: int, prot: int, funcode: int, state: int, data: bytes = b"") -> bytes:
    return struct.pack(">HHHBB", tid, prot, len(data) + 2, funcode, state) + bytes(data)


def parse_request(buf: bytes):
    """(tid, protocol, funcode, payload, rest) for the first complete frame, else None."""
    if len(buf) < 6:
        return None
    tid, prot, length = struct.unpack(">HHH", buf[:6])
    if len(buf) < 6 + length:
        return None
    if length == 0:
        return tid, prot, -1, b"", buf[6:]
    return tid, prot, buf[6], bytes(buf[7:6 + length]), buf[6 + length:]


def fp32s(payload: bytes, n: int, offset: int = 0) -> list:
    return list(struct.unpack_from(f"<{n}f", payload, offset))


def pack_fp32s(values) -> bytes:
    return struct.pack(f"<{len(values)}f", *map(float, values))


def feedback_packet(tid: int, prot: int, state: int, feedback_type: int, code: int = 0) -> bytes:
    """The controller's asynchronous 'task finished' message (function 0xFF) that the SDK's
    `_feedback_callback` reads: byte 8 the feedback type, byte 12 the feedback code."""
    data = bytes([feedback_type, 0, 0, 0, code, 0, 0, 0])
    return frame_response(tid, prot, FEEDBACK_FUNCODE, state, data)


# -- the report packets -----------------------------------------------------------------------
def rpy_from_matrix(R: np.ndarray) -> tuple:
    """Roll, pitch, yaw (rad) as the xArm reports them: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    pitch = math.atan2(-R[2, 0], math.hypot(R[0, 0], R[1, 0]))
    if abs(math.cos(pitch)) < 1e-9:
        return math.atan2(-R[1, 2], R[1, 1]), pitch, 0.0
    return math.atan2(R[2, 1], R[2, 2]), pitch, math.atan2(R[1, 0], R[0, 0])


def report_packet(size: int, *, state: int, mode: int, cmdnum: int, joints, pose, torque=None,
                  brake: int = 0, enable: int = 0, error: int = 0, warn: int = 0, tcp_offset=(0,) * 6,
                  tcp_load=(0,) * 4, collis_sens: int = 3, teach_sens: int = 3, version: str = "",
                  joint_speeds=(0,) * 7, tcp_speed: float = 0.0, counter: int = 0, reduced_mode: int = 0,
                  fence_mode: int = 0, boundary=(9999, -9999, 9999, -9999, 9999, -9999),
                  reduced_tcp_speed: float = 0.0, reduced_joint_speed: float = 0.0,
                  joint_limits=None, arm_type: int = 7, axis: int = 7) -> bytes:
    """A normal (145 bytes) or rich (587 bytes) report at the offsets `xarm/x3/base.py` parses.
    Joints in rad, pose in mm and rad (roll, pitch, yaw)."""
    if size not in (NORMAL_SIZE, RICH_SIZE):
        raise ValueError(f"report size {size}: only {NORMAL_SIZE} (normal) and {RICH_SIZE} (rich)")
    b = bytearray(size)
    struct.pack_into(">I", b, 0, size)
    b[4] = (state & 0x0F) | ((mode & 0x0F) << 4)
    struct.pack_into(">H", b, 5, cmdnum & 0xFFFF)
    struct.pack_into("<7f", b, 7, *map(float, joints))
    struct.pack_into("<6f", b, 35, *map(float, pose))
    struct.pack_into("<7f", b, 59, *map(float, torque if torque is not None else (0,) * 7))
    b[87], b[88], b[89], b[90] = brake & 0xFF, enable & 0xFF, error & 0xFF, warn & 0xFF
    struct.pack_into("<6f", b, 91, *map(float, tcp_offset))
    struct.pack_into("<4f", b, 115, *map(float, tcp_load))
    b[131], b[132] = collis_sens, teach_sens
    struct.pack_into("<3f", b, 133, 0.0, 0.0, -1.0)
    if size == NORMAL_SIZE:
        return bytes(b)
    b[145:151] = bytes([arm_type, axis, 0, 0, 0, 0])
    v = version.encode()[:29]
    b[151:151 + len(v)] = v
    struct.pack_into("<5f", b, 181, 1000.0, 1.0, 50000.0, 0.1, 1000.0)            # tcp jerk, acc, speed
    struct.pack_into("<5f", b, 201, 20.0, 0.01, 20.0, 0.0001, math.pi)            # joint jerk, acc, speed
    struct.pack_into("<2f", b, 221, 2.3, 2.7)
    b[245:252] = bytes([30] * 7)                                                   # temperatures, C
    struct.pack_into("<8f", b, 252, float(tcp_speed), *map(float, joint_speeds))
    struct.pack_into(">I", b, 284, counter & 0xFFFFFFFF)
    b[315] = 1                                                                      # collision detection on
    struct.pack_into(">7H", b, 341, *([4800] * 7))                                 # 48 V
    R = _matrix_from_rpy(*pose[3:6])
    aa = _axis_angle(R)
    struct.pack_into("<3f", b, 482, *aa)
    b[494] = (reduced_mode & 1) | ((fence_mode & 1) << 1)
    b[495] = reduced_mode & 1
    struct.pack_into(">6h", b, 496, *[max(-32768, min(32767, int(x))) for x in boundary])
    struct.pack_into("<2f", b, 508, float(reduced_tcp_speed), float(reduced_joint_speed))
    lim = joint_limits if joint_limits is not None else [(-2 * math.pi, 2 * math.pi)] * 7
    struct.pack_into("<14f", b, 516, *[float(x) for pair in lim for x in pair])
    b[572] = fence_mode & 1
    return bytes(b)


def _matrix_from_rpy(r, p, y):
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def _axis_angle(R):
    angle = math.acos(max(-1.0, min(1.0, (np.trace(R) - 1) / 2)))
    if angle < 1e-9:
        return (0.0, 0.0, 0.0)
    if abs(angle - math.pi) < 1e-6:
        axis = np.sqrt(np.maximum((np.diag(R) + 1) / 2, 0))
        return tuple(axis * angle)
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / (2 * math.sin(angle))
    return tuple(axis * angle)
