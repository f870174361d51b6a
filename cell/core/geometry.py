"""Rigid transforms as 4x4 numpy arrays; T_a_b maps points in frame b to frame a."""
from __future__ import annotations

import math

import numpy as np

from cell.core.scene import quat_to_matrix


def make_T(R=None, t=None) -> np.ndarray:
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if t is not None:
        T[:3, 3] = np.ravel(t)
    return T


def inv(T: np.ndarray) -> np.ndarray:
    R, t = T[:3, :3], T[:3, 3]
    return make_T(R.T, -R.T @ t)


def from_pos_quat(pos, quat) -> np.ndarray:
    return make_T(quat_to_matrix(quat), pos)


def matrix_to_quat(R) -> tuple:
    """[x, y, z, w] with w >= 0 (Shepperd's method)."""
    R = np.asarray(R, float)
    tr = np.trace(R)
    if tr > 0:
        s = 2 * math.sqrt(tr + 1)
        q = ((R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, s / 4)
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2 * math.sqrt(1 + R[i, i] - R[j, j] - R[k, k])
        q = [0.0] * 4
        q[i] = s / 4
        q[j] = (R[j, i] + R[i, j]) / s
        q[k] = (R[k, i] + R[i, k]) / s
        q[3] = (R[k, j] - R[j, k]) / s
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return tuple(float(x) for x in (q if q[3] >= 0 else -q))


def look_at(eye, target, up=(0, 0, 1)) -> np.ndarray:
    """T_world_cam for an OpenCV camera (x right, y down, z forward) at eye looking at target."""
    eye, target, up = (np.asarray(v, float) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: up is parallel to the viewing direction")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_T(np.stack([x, y, z], axis=1), eye)


def rot_between(a, b) -> np.ndarray:
    """The smallest rotation taking unit vector a onto unit vector b."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    v, c = np.cross(a, b), float(a @ b)
    s = np.linalg.norm(v)
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        axis = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
        axis /= np.linalg.norm(axis)
        return 2 * np.outer(axis, axis) - np.eye(3)      # half turn about a perpendicular axis
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + K + K @ K * ((1 - c) / s ** 2)


def yaw_of(R) -> float:
    """In-plane angle (about table z) of the body's x axis."""
    return math.atan2(R[1, 0], R[0, 0])


def angle_between(Ra, Rb) -> float:
    """Rotation angle of Ra^T Rb in radians (atan2 form: exact for small angles too)."""
    M = np.asarray(Ra).T @ np.asarray(Rb)
    s = 0.5 * np.linalg.norm([M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1]])
    return math.atan2(s, (np.trace(M) - 1) / 2)


def _block_symmetries() -> list:
    """The 8 rotations that map a block (square 5 x 5 cm section in body x-z, length along body
    y) onto itself: quarter turns about y, each with and without a half turn about x."""
    out = []
    for k in range(4):
        c, s = round(math.cos(k * math.pi / 2)), round(math.sin(k * math.pi / 2))
        Ry = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], float)
        out += [Ry, Ry @ np.diag([1.0, -1.0, -1.0])]
    return out


BLOCK_SYMMETRIES = _block_symmetries()


def block_angle(Ra, Rb) -> float:
    """Angle (radians) between two block orientations as solids: the smallest rotation between
    them up to the block's symmetries (which face carries the marker does not matter)."""
    return min(angle_between(Ra, np.asarray(Rb) @ g) for g in BLOCK_SYMMETRIES)


def block_in_plane_angle(Ra, Rb) -> float:
    """In-plane angle (radians, about table z) between two blocks' footprints: of the long axes
    for a lying block (modulo a half turn), of the square section for an upright one (modulo a
    quarter turn: an upright block's long axis points up and has no in-plane angle)."""
    ya, yb = np.asarray(Ra)[:, 1], np.asarray(Rb)[:, 1]
    if abs(ya[2]) > math.cos(math.radians(45)):
        xa, xb = np.asarray(Ra)[:, 0], np.asarray(Rb)[:, 0]
        d = math.atan2(xa[1], xa[0]) - math.atan2(xb[1], xb[0])
        return abs(math.remainder(d, math.pi / 2))
    return abs(math.remainder(math.atan2(ya[1], ya[0]) - math.atan2(yb[1], yb[0]), math.pi))


def rotvec(R) -> np.ndarray:
    import cv2
    return cv2.Rodrigues(np.asarray(R, float))[0].ravel()
