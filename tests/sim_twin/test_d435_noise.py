"""The twin camera's D435 noise model (noise_model("d435")) against Intel's published figures:
depth error that grows with the square of the distance and stays inside the datasheet's 2 % at
2 m, occlusion holes beside depth edges (and none on a flat plane), a fixed share of the depth
noise that a median of frames keeps; "none" leaves frames untouched, "default" is unchanged."""
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from cell.core.geometry import look_at
from cell.sim_twin.camera import Noise, TwinCamera, _gauss, noise_model
from cell.sim_twin.world import World

K = SimpleNamespace(fx=615.0, fy=615.0, cx=320.0, cy=240.0, width=640, height=480)   # D435 colour, 640x480
PLANE_Z = 5.0            # a 4 x 4 m plate high above the table: all the camera sees


@pytest.fixture(scope="module")
def rig():
    world = World(None)
    world._box((2.0, 2.0, 0.01), (0.0, 0.0, PLANE_Z - 0.01), mass=0)
    cam = TwinCamera(world, K, noise=noise_model("d435"), seed=7)
    yield world, cam
    cam.close()
    world.close()


def down_at(h, x=0.0):
    return look_at((x, 0.0, PLANE_Z + h), (x, 0.0, PLANE_Z), up=(0, 1, 0))


def depth_error(cam, h):
    """RMS of noisy - clean over the valid pixels of one frame of the plane seen from h metres."""
    rgb, depth = cam.render(down_at(h))
    assert np.allclose(depth, h, atol=1e-4)            # flat plane, square on
    _, d = cam.noisy(rgb, depth)
    ok = d > 0
    return float(np.sqrt(np.mean((d[ok] - depth[ok]) ** 2)))


def test_d435_depth_error_grows_with_the_square_of_distance(rig):
    _, cam = rig
    cam.noise = noise_model("d435")
    e05, e10, e20 = (depth_error(cam, h) for h in (0.5, 1.0, 2.0))
    assert 3.6 < e10 / e05 < 4.4                       # 2x the distance, 4x the error
    assert 3.6 < e20 / e10 < 4.4
    # the white paper's formula: z^2 * 0.08 px / (f_depth * 50 mm), f_depth = 424 / tan(43.5 deg)
    f_depth = 424 / np.tan(np.radians(43.5))
    assert e10 == pytest.approx(1.0 ** 2 * 0.08 / (f_depth * 0.05), rel=0.05)
    assert 0.002 < e20 / 2.0 <= 0.02                   # datasheet: RMS error <= 2 % at 2 m (and not nil)
    assert Noise.d435().depth_rms(2.0) / 2.0 <= 0.02


def test_d435_keeps_a_fixed_share_of_the_depth_noise_over_frames(rig):
    """A real camera's spatial noise stays put from frame to frame: averaging 10 frames of one
    view leaves most of it (independent noise would drop to 1/sqrt(10) ~ 0.32)."""
    _, cam = rig
    cam.noise = noise_model("d435")
    rgb, depth = cam.render(down_at(1.0))
    frames = np.stack([cam.noisy(rgb, depth)[1] for _ in range(10)])
    ok = (frames > 0).all(axis=0)
    single = np.std(frames[0][ok] - depth[ok])
    mean10 = np.std(frames.mean(axis=0)[ok] - depth[ok])
    assert mean10 / single > 0.8
    # a fresh view of another scene gets a fresh pattern
    rgb2, depth2 = cam.render(down_at(0.9))
    f2 = cam.noisy(rgb2, depth2)[1]
    ok2 = ok & (f2 > 0)
    a, b = (frames[0] - depth)[ok2], (f2 - depth2)[ok2]
    assert abs(np.corrcoef(a, b)[0, 1]) < 0.1


def test_d435_holes_beside_a_depth_edge_and_not_on_a_flat_plane(rig):
    world, cam = rig
    cam.noise = noise_model("d435")
    rgb, depth = cam.render(down_at(0.6))
    frames = [cam.noisy(rgb, depth)[1] for _ in range(3)]
    assert not cam.noise.shadow(depth, K.fx).any()      # flat: nothing hidden from the right imager
    for d in frames:
        holes = d == 0
        assert 0.005 < holes.mean() < 0.015             # only the random dropout (fill rate >= 99 %)
        runs = holes[:, :-2] & holes[:, 1:-1] & holes[:, 2:]
        assert runs.sum() < 20                          # scattered, no bands

    # a 10 cm step: box top 0.5 m from the camera, the plate 0.6 m
    box = world._box((0.05, 0.10, 0.05), (0.0, 0.0, PLANE_Z + 0.05), mass=0)
    try:
        rgb, depth = cam.render(down_at(0.6))
        frames = [cam.noisy(rgb, depth)[1] for _ in range(3)]
    finally:
        world.p.removeBody(box)
    rows = range(230, 251)
    width = K.fx * 0.05 * (1 / 0.5 - 1 / 0.6)           # 10.25 px of background the right imager cannot see
    for v in rows:
        near = np.flatnonzero(depth[v] < 0.55)
        left, right = near[0], near[-1]
        band = slice(left - int(width) + 1, left)       # just left of the near face's left edge
        outside = slice(left - int(width) - 12, left - int(width) - 2)
        after = slice(right + 2, right + 12)            # beyond its right edge: seen by both imagers
        for d in frames:
            assert (d[v, band] == 0).all()
            assert (d[v, outside] > 0).mean() >= 0.8   # at most 2 of 10: the 1 % dropout, an edge pixel
            assert (d[v, after] > 0).mean() >= 0.8
            assert (d[v, left + 2:right - 1] > 0).mean() > 0.9   # the box top keeps its depth


def test_none_leaves_frames_untouched(rig):
    _, cam = rig
    cam.noise = noise_model("none")
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (K.height, K.width, 3), dtype=np.uint8)
    depth = rng.uniform(0.3, 2.0, (K.height, K.width)).astype(np.float32)
    depth[:10] = 0.0
    out_rgb, out_d = cam.noisy(rgb, depth)
    assert out_rgb.dtype == np.uint8 and np.array_equal(out_rgb, rgb)
    assert out_d.dtype == np.float32 and np.array_equal(out_d, depth)


def test_default_model_draws_what_it_drew_before():
    """The fields for a real camera's fixed-per-view noise and shadows default to off: "default"
    is blur, colour noise, depth noise growing with the square of the range, and dropout alone."""
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    depth = rng.uniform(0.3, 1.0, (48, 64)).astype(np.float32)
    cam = TwinCamera.__new__(TwinCamera)                 # noisy() needs no world
    cam.noise, cam.rng, cam.K = noise_model("default"), np.random.default_rng(5), K
    got_rgb, got_d = cam.noisy(rgb, depth)
    n, r = Noise(), np.random.default_rng(5)
    img = cv2.GaussianBlur(rgb.astype(np.float32) * n.exposure, (0, 0), n.blur_px)
    img += _gauss(r, img.shape, n.colour_sigma)
    d = depth + _gauss(r, depth.shape, 1.0) * np.float32(n.depth_sigma) * (depth / 0.5) ** 2
    d[r.random(d.shape, dtype=np.float32) < n.depth_dropout] = 0.0
    assert np.array_equal(got_rgb, np.clip(img + 0.5, 0, 255).astype(np.uint8))
    assert np.array_equal(got_d, d)
