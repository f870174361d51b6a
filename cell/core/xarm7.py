"""xArm7 forward kinematics from UFACTORY's published standard DH parameters (pure numpy).

Frames: F_0 is the base frame, F_i = F_{i-1} · Rz(q_i + offset_i) · Tz(d_i) · Tx(a_i) · Rx(alpha_i),
so joint i turns about the z axis of F_{i-1}, and F_7 is the flange. See
shared/reference/XARM7.md; the URDF in cell/sim_twin/assets is generated from these same numbers.
"""

from __future__ import annotations

import numpy as np

# Columns: a [m], d [m], alpha [rad], theta offset [rad]; one row per joint (UFACTORY, standard DH).
DH = np.array(
    [
        [0.0, 0.267, -np.pi / 2, 0.0],
        [0.0, 0.0, np.pi / 2, 0.0],
        [0.0525, 0.293, np.pi / 2, 0.0],
        [0.0775, 0.0, np.pi / 2, 0.0],
        [0.0, 0.3425, np.pi / 2, 0.0],
        [0.076, 0.0, -np.pi / 2, 0.0],
        [0.0, 0.097, 0.0, 0.0],
    ]
)
DH.setflags(write=False)

# Row 0 lower, row 1 upper [rad]: xarm-python-sdk xarm/core/config/x_config.py,
# JOINT_LIMITS[Axis.XARM7][Type.XARM7_X4] (arm type 7), i.e. J1 ±360°, J2 −118…120°, J3 ±360°,
# J4 −11…225°, J5 ±360°, J6 −97…180°, J7 ±360°. Copied rather than imported so the planner
# does not depend on the SDK; the SDK's exact radian values keep the two comparable.
JOINT_LIMITS = np.array(
    [
        [-2 * np.pi, -2.059488, -2 * np.pi, -0.191986, -2 * np.pi, -1.692969, -2 * np.pi],
        [2 * np.pi, 2.094395, 2 * np.pi, 3.92699, 2 * np.pi, np.pi, 2 * np.pi],
    ]
)
JOINT_LIMITS.setflags(write=False)

# Flange-to-TCP distance along flange z with the xArm gripper (the reference cell's TCP offset).
TCP_OFFSET = 0.172


def dh_transform(a: float, d: float, alpha: float, theta: float) -> np.ndarray:
    """Rz(theta) · Tz(d) · Tx(a) · Rx(alpha) as one 4x4 matrix."""
    ct, st = np.cos(theta), np.sin(theta)
    ca, sa = np.cos(alpha), np.sin(alpha)
    return np.array(
        [
            [ct, -st * ca, st * sa, a * ct],
            [st, ct * ca, -ct * sa, a * st],
            [0.0, sa, ca, d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def fk_all(q) -> list[np.ndarray]:
    """The 8 frames F_0 (base, identity) … F_7 (flange) in the base frame for joints q (7,)."""
    q = np.asarray(q, dtype=float).reshape(7)
    frames = [np.eye(4)]
    for (a, d, alpha, offset), qi in zip(DH, q):
        frames.append(frames[-1] @ dh_transform(a, d, alpha, qi + offset))
    return frames


def sweep_points(q) -> np.ndarray:
    """(9, 3): the joint frames' origins F_1 … F_7 and the TCP in the base frame: where the
    links run between, and how far the hand reaches."""
    frames = fk_all(q)
    tcp = frames[-1] @ np.array([0.0, 0.0, TCP_OFFSET, 1.0])
    return np.vstack([np.array([F[:3, 3] for F in frames[1:]]), tcp[:3]])


def cartesian_deviation(q, path) -> float:
    """How far (m) the arm at joints q is from the nearest configuration of `path` (K, 7): for
    each, the largest distance between corresponding sweep points; the least of those."""
    pts = sweep_points(q)
    return float(min(np.max(np.linalg.norm(sweep_points(w) - pts, axis=1)) for w in np.atleast_2d(path)))


def fk_dh(q) -> np.ndarray:
    """4x4 pose of the flange (F_7) in the base frame for joints q (7,)."""
    return fk_all(q)[-1]


def camera_pose(q, T_flange_cam) -> np.ndarray:
    """T_table_cam of the eye-in-hand camera for joints q: the robot base in the table frame
    (an upright base: a translation), the flange by FK, then the camera's mount on the flange.
    A capture uses the joints read back at capture time, not the commanded ones."""
    from cell.core.scene import ROBOT_BASE
    T = fk_dh(q).copy()
    T[:3, 3] += np.asarray(ROBOT_BASE, float)
    return T @ np.asarray(T_flange_cam, float)


def mount_matrix(hand_eye) -> np.ndarray:
    """T_flange_cam (4x4) of a `HandEyeConfig` (translation_m, rotation_quat_xyzw)."""
    from cell.core.scene import quat_to_matrix
    q = np.asarray(hand_eye.rotation_quat_xyzw, float)
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(q / np.linalg.norm(q))
    T[:3, 3] = hand_eye.translation_m
    return T
