"""The one observation function (FACTS §1.6): object tokens from block and cliff arrays.

`observe(scene)` and `observe_arrays(...)` give the same 9 x 17 tokens (for 7 block slots)
whether the arrays come from the simulator or from perception. Pure numpy.
"""
from __future__ import annotations

import math

import numpy as np

from ..scene import BLOCK_HALF_W, CLIFF_HALF, CLIFF_X, MAX_BLOCKS, Scene, quat_to_matrix

TOKEN_DIM = 17
VEL_SCALE = 1.0 / 24.0            # velocities observed x dt of a design "frame"
REACH_X = (CLIFF_X - 0.1, CLIFF_X + 0.1)
_S = math.sqrt(0.5)
# the 8 rotations that map a box with a square x-z cross-section onto itself
BOX_SYMMETRIES = np.array([(0, 0, 0, 1), (0, _S, 0, _S), (0, 1, 0, 0), (0, -_S, 0, _S),
                           (1, 0, 0, 0), (0, 0, 1, 0), (_S, 0, _S, 0), (_S, 0, -_S, 0)])


def n_tokens(max_blocks: int = MAX_BLOCKS) -> int:
    return max_blocks + 2


def quat_mul(a, b):
    ax, ay, az, aw = np.moveaxis(np.asarray(a, float), -1, 0)
    bx, by, bz, bw = np.moveaxis(np.asarray(b, float), -1, 0)
    return np.stack([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz], -1)


TIE_W = 0.02        # |w| this close to the largest: equivalent candidates (about 3 degrees of tilt)


def canonical_quat(q) -> np.ndarray:
    """Of the box's 8 symmetric equivalents of q, the one with the largest |w|, w >= 0.

    An upright block has two equally good ones (roll +pi/2 and -pi/2: its long axis up or
    down), and the reference's rule picks between them on the last digits of a settled pose, so
    one standing pier read as either (a 3.14 rad jump in one token) from one settle to the
    next; a policy that learned on one reading acted on the other as on a different state
    (docs/status.md, #4, session 12). Near-ties go to the long axis pointing down (roll -pi/2,
    the reading most piers had)."""
    cands = quat_mul(np.asarray(q, float)[None], BOX_SYMMETRIES)
    w = np.abs(cands[:, 3])
    near = np.flatnonzero(w >= w.max() - TIE_W)
    if len(near) > 1:
        down = [-quat_to_matrix(cands[k])[2, 1] for k in near]     # minus world z of the long axis
        c = cands[near[int(np.argmax(down))]]
    else:
        c = cands[near[0]]
    return c if c[3] >= 0 else -c


def euler_xyz(q) -> np.ndarray:
    """Roll, pitch, yaw as PyBullet's getEulerFromQuaternion."""
    x, y, z, w = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.array([roll, pitch, yaw])


def y_span(pos, quat, length):
    """Extent of a block along world y."""
    r = quat_to_matrix(quat)
    half = np.array([BLOCK_HALF_W, length / 2, BLOCK_HALF_W])
    ext = float(np.abs(r[1]) @ half)
    return pos[1] - ext, pos[1] + ext


def in_reach(pos, quat, length, faces) -> bool:
    """In reach: x within the cliffs' depth and the y span touching the gap (FACTS §1.6)."""
    if not (REACH_X[0] <= pos[0] <= REACH_X[1]):
        return False
    lo, hi = y_span(pos, quat, length)
    return not (hi < faces[0] or lo > faces[1])


def observe_arrays(pos, quat, lin, ang, lengths, cliff_pos, cliff_half=None,
                   max_blocks: int = MAX_BLOCKS) -> np.ndarray:
    """Tokens (max_blocks + 2, 17): block slots (absent = zeros), then cliff0, cliff1."""
    n = len(lengths)
    obs = np.zeros((max_blocks + 2, TOKEN_DIM), np.float32)
    cliff_half = cliff_half or [(CLIFF_HALF,) * 3] * 2
    order = np.argsort([c[1] for c in cliff_pos])
    cps = [cliff_pos[k] for k in order]
    chs = [cliff_half[k] for k in order]
    faces = (cps[0][1] + chs[0][1], cps[1][1] - chs[1][1])
    for i in range(n):
        hl = lengths[i] / 2
        t = obs[i]
        t[12:15] = (BLOCK_HALF_W, hl, BLOCK_HALF_W)
        t[15] = CLIFF_HALF - hl
        if in_reach(pos[i], quat[i], lengths[i], faces):
            t[0:3] = pos[i]
            t[3:6] = euler_xyz(canonical_quat(quat[i]))
            t[6:9] = np.asarray(lin[i]) * VEL_SCALE
            t[9:12] = np.asarray(ang[i]) * VEL_SCALE
        else:
            t[0:3] = -1.0
    for k in range(2):
        t = obs[max_blocks + k]
        t[0:3] = cps[k]
        t[3:6] = (math.pi / 2, 0, 0)
        t[12:15] = chs[k]
        t[15] = CLIFF_HALF - chs[k][1]
        t[16] = 1.0
    return obs


def observe(scene: Scene, max_blocks: int = MAX_BLOCKS) -> np.ndarray:
    b = scene.blocks
    return observe_arrays([x.pos for x in b], [x.quat for x in b], [x.lin_vel for x in b],
                          [x.ang_vel for x in b], [x.length for x in b], [c.pos for c in scene.cliffs],
                          [c.half for c in scene.cliffs], max_blocks)
