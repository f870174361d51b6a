"""A block is a solid with symmetries: which face carries its marker does not change where
it is. The perception's agreement test and the error figures compare blocks as solids."""
import math

import numpy as np

from cell.core.geometry import angle_between, block_angle, block_in_plane_angle
from cell.core.scene import Block, Scene, make_scene
from cell.perception.blocks import KEPT_CONFIDENCE, _agrees_with_prior
from cell.perception.compare import compare


def rot(axis, deg):
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    return {"x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
            "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
            "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])}[axis]


# an upright block (long axis = body y up) with its marker facing -y, and the same solid turned
# a half turn about the vertical: marker facing +y
UP = rot("x", 90)
UP_FLIPPED = rot("z", 180) @ UP


def test_the_same_solid_with_its_marker_on_another_face_is_zero_degrees_away():
    assert math.degrees(angle_between(UP, UP_FLIPPED)) > 179
    assert math.degrees(block_angle(UP, UP_FLIPPED)) < 1e-6
    assert math.degrees(block_angle(UP, rot("x", 90) @ rot("y", 90))) < 1e-6    # a quarter turn about its axis
    assert abs(math.degrees(block_angle(UP, rot("z", 4) @ UP)) - 4) < 1e-6
    assert math.degrees(block_angle(np.eye(3), UP)) > 89                       # lying is not standing


def test_in_plane_angle_of_lying_and_upright_blocks():
    assert abs(math.degrees(block_in_plane_angle(rot("z", 3), np.eye(3))) - 3) < 1e-6
    assert math.degrees(block_in_plane_angle(rot("z", 180), np.eye(3))) < 1e-6
    assert abs(math.degrees(block_in_plane_angle(rot("z", 2) @ UP, UP_FLIPPED)) - 2) < 1e-6
    assert math.degrees(block_in_plane_angle(rot("z", 90) @ UP, UP)) < 1e-6


def test_a_seen_upright_block_agrees_with_its_expected_pose_whichever_face_the_marker_is_on():
    prior = make_scene([0.2] * 2, 0.6)
    prior.blocks[0].pos, prior.blocks[0].quat = (1.3, 0.45, 0.1), (math.sin(math.pi / 4), 0, 0, math.cos(math.pi / 4))
    m = prior.blocks[0].marker_id
    reasons = []
    c = _agrees_with_prior(0.39, reasons, prior, m, np.array([1.3005, 0.4502, 0.0985]), rot("z", 1.5) @ UP_FLIPPED)
    assert c == KEPT_CONFIDENCE and "agrees" in reasons[-1]
    # 5 degrees off, or 8 mm away: not confirmed
    assert _agrees_with_prior(0.39, [], prior, m, np.array([1.3, 0.45, 0.1]), rot("z", 5) @ UP_FLIPPED) == 0.39
    assert _agrees_with_prior(0.39, [], prior, m, np.array([1.308, 0.45, 0.1]), UP_FLIPPED) == 0.39


def test_compare_reports_an_upright_block_as_the_solid_it_is():
    from cell.core.geometry import matrix_to_quat
    truth = make_scene([0.2], 0.6)
    truth.blocks[0].pos, truth.blocks[0].quat = (1.3, 0.45, 0.1), tuple(matrix_to_quat(UP))
    est = Scene.from_dict(truth.to_dict())
    est.blocks[0].quat = tuple(matrix_to_quat(rot("z", 1) @ UP_FLIPPED))
    b = compare(est, truth)["blocks"][0]
    assert abs(b["angle_deg"] - 1) < 1e-6
    assert isinstance(est.blocks[0], Block)
