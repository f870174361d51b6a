"""The verdict on a perceived scene wants deck within ESTIMATE_MARGIN of every ray: a joint gap
the estimate puts a millimetre or two beside a ray, which the truth's ray falls through, must
not read as standing."""
import math

import numpy as np
import pytest

from cell.core.scene import BLOCK_HALF_W, L, Scene, make_scene, skyline_ray_ys
from cell.runtime.controller import ESTIMATE_MARGIN, verify


def deck(joint_y: float, gap: float, source: str) -> Scene:
    """Two flat deck blocks across the valley, meeting at joint_y with a `gap` between them."""
    s = make_scene([0.5, 0.5], 0.55)
    lo, hi = s.faces
    a0, a1 = lo - 0.08, joint_y - gap / 2
    b0, b1 = joint_y + gap / 2, hi + 0.08
    z = L + BLOCK_HALF_W
    for blk, (y0, y1) in zip(s.blocks, ((a0, a1), (b0, b1))):
        blk.length, blk.pos, blk.quat = y1 - y0, (s.cliffs[0].pos[0], (y0 + y1) / 2, z), (0.0, 0.0, 0.0, 1.0)
    s.source = source
    return s


@pytest.fixture(scope="module")
def ray():
    s = make_scene([0.5, 0.5], 0.55)
    ys = skyline_ray_ys(*s.faces)
    return float(ys[len(ys) // 2])


def test_a_gap_beside_a_ray_stands_for_the_truth_and_not_for_an_estimate(ray):
    near = ray + 0.0025                                      # 2.5 mm beside the ray, 3 mm wide
    assert verify(deck(near, 0.003, "twin")).success
    v = verify(deck(near, 0.003, "perception"))
    assert not v.success and min(v.skyline) < 0.24
    assert ESTIMATE_MARGIN >= 0.002


def test_an_estimate_without_a_gap_near_any_ray_stands(ray):
    far = ray + 0.009                                        # between two rays, 7 mm or more from each
    assert verify(deck(far, 0.003, "perception")).success
    assert verify(deck(ray, 0.0, "perception")).success      # blocks that meet: no gap at all


def test_a_gap_on_a_ray_fails_both(ray):
    for source in ("twin", "perception"):
        assert not verify(deck(ray, 0.004, source)).success
    assert math.isfinite(ESTIMATE_MARGIN) and np.isclose(ESTIMATE_MARGIN, 0.003)
