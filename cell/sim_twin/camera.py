"""The twin's RealSense D435: colour and depth rendered from a `World`, ArUco markers on the
block top faces and cliff tops, a noise model, and the scan viewpoints.

Markers are thin visual-only quads (an OBJ with UVs, textured with a marker made by
cv2.aruco.generateImageMarker) that follow their block at every render: a box visual would
put the texture on all six faces, and separate bodies leave the physics world untouched
(no collision shape, no mass). The quad covers the 5 cm top face: the 4 cm marker plus a
white quiet zone. Marker frame = block frame (x across, y along the long axis, z up).

Rendering uses a projection matrix built from the intrinsics (OpenCV pixel-centre
convention), so a marker corner lands where cv2.projectPoints puts it.
"""
from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass

import cv2
import numpy as np

from cell.core.geometry import from_pos_quat, inv, look_at, make_T, matrix_to_quat
from cell.core.scene import BLOCK_HALF_W, ROBOT_BASE
from cell.sim_twin import quiet_import

p = quiet_import("pybullet")

NEAR, FAR = 0.05, 3.0
QUAD_LIFT = 1e-4           # quads float 0.1 mm above the face (no z-fighting)
FACE = 2 * BLOCK_HALF_W    # the textured quad covers the 5 cm top face


@dataclass
class Noise:
    """Camera imperfections. Depth noise grows with the square of the distance (stereo).

    The fields after `exposure` default to off, so "none", "default" and "high" behave as
    before; `Noise.d435()` (noise_model("d435")) sets them from Intel's published D435
    figures (docs/perception.md)."""
    depth_sigma: float = 0.001      # metres of depth noise at 0.5 m
    depth_dropout: float = 0.002    # fraction of pixels without depth
    blur_px: float = 0.7            # Gaussian blur sigma of the colour image (optics)
    colour_sigma: float = 2.0       # colour noise, 8-bit levels
    exposure: float = 1.0           # brightness gain (saturates at 255)
    depth_static: float = 0.0       # share of the depth noise variance fixed over the frames of one view
    shadow_baseline: float = 0.0    # metres to the right imager: occlusion shadows (0: none)
    edge_px: int = 0                # shadows widened by this many pixels (stereo matching window)
    exposure_jitter: float = 0.0    # relative SD of the brightness gain, drawn per frame

    @classmethod
    def none(cls) -> "Noise":
        return cls(0.0, 0.0, 0.0, 0.0, 1.0)

    # D435 figures (Intel RealSense D400 Series datasheet, 337029; "Tuning depth cameras for
    # best performance" white paper): depth stream 848 px wide, HFOV 87 deg, 50 mm baseline,
    # subpixel RMS 0.08 px on a textured target; fill rate >= 99 %; RMS error <= 2 % and
    # temporal noise <= 1 % of the distance at 2 m.
    D435_BASELINE = 0.050
    D435_DEPTH_WIDTH = 848
    D435_DEPTH_HFOV_DEG = 87.0
    D435_SUBPIXEL = 0.08

    @classmethod
    def d435(cls) -> "Noise":
        """A D435 at its native 848x480 depth mode, aligned to the colour image.

        Depth RMS error sigma_z = z^2 * subpixel / (f_depth * baseline) (white paper), with
        f_depth = (848 / 2) / tan(87 deg / 2) ~= 447 px: 0.9 mm at 0.5 m, 14 mm (0.7 %) at
        2 m, inside the datasheet's 2 %. The datasheet's temporal noise limit is half its RMS
        error limit, so 3/4 of the variance is kept fixed over the frames of one view (a
        median of frames does not average it away). Holes: occlusion shadows from the 50 mm
        baseline (+1 px for the matching window) and 1 % random dropout (fill rate >= 99 %).
        Colour (Intel publishes no figures; assumed): read noise 2 levels, 0.7 px blur,
        per-frame auto-exposure gain variation of 3 %."""
        f_depth = (cls.D435_DEPTH_WIDTH / 2) / np.tan(np.radians(cls.D435_DEPTH_HFOV_DEG / 2))
        sigma_05 = 0.5 ** 2 * cls.D435_SUBPIXEL / (f_depth * cls.D435_BASELINE)
        return cls(depth_sigma=float(sigma_05), depth_dropout=0.01, blur_px=0.7, colour_sigma=2.0,
                   exposure=1.0, depth_static=0.75, shadow_baseline=cls.D435_BASELINE, edge_px=1,
                   exposure_jitter=0.03)

    def depth_rms(self, z):
        """Depth noise SD (metres) at distance z (metres): stereo error grows with z^2."""
        return self.depth_sigma * (np.asarray(z, float) / 0.5) ** 2

    def shadow(self, depth, fx: float) -> np.ndarray:
        """Pixels of a depth image (metres, 0 = none; camera axes: x right) that the right
        imager, `shadow_baseline` to the +x side, cannot see: the left imager is the depth
        reference, so the background just left of each near edge has no match. A pixel at
        column u and depth z lands at u - fx * B / z in the right imager; it is hidden when a
        pixel to its right lands at or left of that. A band of fx * B * (1/z_near - 1/z_far)
        pixels, widened by `edge_px`. fx: the focal length of the image `depth` is in."""
        z = np.asarray(depth, np.float64)
        valid = z > 0
        disp = np.zeros_like(z)
        if self.shadow_baseline <= 0 or not valid.any():
            return np.zeros(z.shape, bool)
        disp[valid] = fx * self.shadow_baseline / z[valid]
        r = np.arange(z.shape[1], dtype=np.float64)[None, :] - disp
        right_min = np.full_like(r, np.inf)
        right_min[:, :-1] = np.minimum.accumulate(r[:, ::-1], axis=1)[:, ::-1][:, 1:]
        hidden = valid & (right_min <= r)
        if self.edge_px > 0 and hidden.any():
            k = np.ones((1, 2 * int(self.edge_px) + 1), np.uint8)
            hidden = cv2.dilate(hidden.astype(np.uint8), k).astype(bool) & valid
        return hidden


def noise_model(name: str) -> Noise:
    """A named noise model: none, default, high (a dim, noisy scene), or d435 (Intel's
    published D435 figures: `Noise.d435`, docs/perception.md). Any other name: default."""
    if name == "none":
        return Noise.none()
    if name == "d435":
        return Noise.d435()
    if name == "high":
        return Noise(depth_sigma=0.003, depth_dropout=0.01, blur_px=1.2, colour_sigma=5.0, exposure=1.3)
    return Noise()


def scan_poses(frame: str = "table") -> list:
    """The four scan viewpoints as 4x4 camera poses (OpenCV camera axes) in the table frame
    (frame="base": the robot base frame).

    The reference scanned from (350, +-250/+-450, 380) mm in its base frame, looking
    straight down; from there a D435 sees neither the x = 0.9 slot row and the cliff tops at
    once nor the 25 cm blocks whole. Here the camera sits 62 cm above the table behind the
    slot rows (x 0.8, 0.64 m from the shoulder: in reach) and pitches ~30 deg towards the
    cliffs with the wide image axis along x: each view spans the slot rows and the cliff tops,
    two views per side of the valley cover every slot block's footprint and every possible
    cliff marker (cliff centres lie in y [0.025, 0.525] and [0.675, 1.175]) with >= 40 px of
    margin; the outer views turn 5 cm outwards for the ends of the y = 0 / 1.2 blocks.
    """
    poses = []
    for y, ty in ((0.07, 0.02), (0.36, 0.36), (0.84, 0.84), (1.13, 1.18)):
        poses.append(look_at((0.80, y, 0.62), (1.15, ty, 0.0), up=(0, 1, 0)))
    if frame == "base":
        return [make_T(t=-np.asarray(ROBOT_BASE)) @ T for T in poses]
    if frame != "table":
        raise ValueError(f"scan_poses: frame must be 'table' or 'base', got {frame!r}")
    return poses


def projection_matrix(K, near=NEAR, far=FAR) -> list:
    """OpenGL projection (column-major, as pybullet wants) for OpenCV intrinsics (any object
    with fx, fy, cx, cy, width, height). PyBullet's
    TinyRenderer samples pixel (u, v) at window coordinates (u, H - 1 - v) (measured: the
    centroid of a rendered square lands on its projection), hence the +1 in y."""
    w, h = K.width, K.height
    P = np.array([[2 * K.fx / w, 0, 1 - 2 * K.cx / w, 0],
                  [0, 2 * K.fy / h, 2 * (K.cy + 1) / h - 1, 0],
                  [0, 0, -(far + near) / (far - near), -2 * far * near / (far - near)],
                  [0, 0, -1, 0]])
    return P.T.ravel().tolist()


def view_matrix(T_world_cam) -> list:
    """OpenGL view matrix (column-major) for an OpenCV-axes camera pose."""
    gl_from_cv = np.diag([1.0, -1.0, -1.0, 1.0])
    return (gl_from_cv @ inv(T_world_cam)).T.ravel().tolist()


def marker_texture(dictionary: str, marker_id: int, marker_size: float, face: float, px_per_cell: int = 24):
    """RGB marker image with a white margin so that the marker spans marker_size of face."""
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    cells = d.markerSize + 2
    side = cells * px_per_cell
    m = cv2.aruco.generateImageMarker(d, int(marker_id), side)
    total = int(round(side * face / marker_size))
    pad = (total - side) // 2
    img = np.full((side + 2 * pad, side + 2 * pad), 255, np.uint8)
    img[pad:pad + side, pad:pad + side] = m
    return cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)


class TwinCamera:
    """Renders a World from camera poses with ArUco markers on the blocks and cliffs; `render`
    gives clean frames, `noisy` a camera's imperfections on them. Perception reads it through
    its own `Renderer` interface (`perception.rendered`).

    `intrinsics`: any object with fx, fy, cx, cy, width, height (perception's `Intrinsics`);
    `dictionary` and `marker_size` (metres): the markers printed on the blocks."""

    def __init__(self, world, intrinsics, noise: Noise | None = None, dictionary: str = "DICT_ARUCO_ORIGINAL",
                 marker_size: float = 0.04, seed: int = 0):
        self.world, self.K = world, intrinsics
        self.noise = Noise() if noise is None else noise
        self.dictionary, self.marker_size = dictionary, marker_size
        self.rng = np.random.default_rng(seed)
        self._tmp = tempfile.TemporaryDirectory(prefix="cell-twin-camera-")
        self._quad = self._write_quad("quad", FACE / 2, FACE / 2)
        self._tex: dict = {}
        self._quads: dict = {}        # marker id -> quad body
        self._covered: set = set()
        self._plates: list = []

    # -- markers -----------------------------------------------------------------------------
    def _write_quad(self, name, sx, sy):
        path = os.path.join(self._tmp.name, f"{name}.obj")
        with open(path, "w") as f:   # UVs such that the image is upright along local +y
            f.write(f"v {-sx} {-sy} 0\nv {sx} {-sy} 0\nv {sx} {sy} 0\nv {-sx} {sy} 0\n"
                    "vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nvn 0 0 1\n"
                    "f 1/1/1 2/2/1 3/3/1\nf 1/1/1 3/3/1 4/4/1\n")
        return path

    def _texture(self, marker_id):
        if marker_id not in self._tex:
            if marker_id is None:
                img = np.full((64, 64, 3), 255, np.uint8)
            else:
                img = marker_texture(self.dictionary, marker_id, self.marker_size, FACE)
            path = os.path.join(self._tmp.name, f"marker-{marker_id}.png")
            cv2.imwrite(path, img[..., ::-1])
            self._tex[marker_id] = self.world.p.loadTexture(path)
        return self._tex[marker_id]

    def _quad_body(self, marker_id):
        if marker_id not in self._quads:
            wp = self.world.p
            vis = wp.createVisualShape(p.GEOM_MESH, fileName=self._quad)
            body = wp.createMultiBody(0, -1, vis, (0, 0, -5), (0, 0, 0, 1))
            wp.changeVisualShape(body, -1, textureUniqueId=self._texture(marker_id), rgbaColor=(1, 1, 1, 1))
            self._quads[marker_id] = body
        return self._quads[marker_id]

    def add_plate(self, image_rgb, size, T_table_plate):
        """A flat printed plate (e.g. a calibration board), image upright along the plate's
        +y, image columns along +x, face up along +z. Returns the body id."""
        n = len(self._plates)
        quad = self._write_quad(f"plate{n}", size[0] / 2, size[1] / 2)
        path = os.path.join(self._tmp.name, f"plate{n}.png")
        cv2.imwrite(path, np.ascontiguousarray(image_rgb[..., ::-1]))
        wp = self.world.p
        body = wp.createMultiBody(0, -1, wp.createVisualShape(p.GEOM_MESH, fileName=quad),
                                  T_table_plate[:3, 3].tolist(), matrix_to_quat(T_table_plate[:3, :3]))
        wp.changeVisualShape(body, -1, textureUniqueId=wp.loadTexture(path), rgbaColor=(1, 1, 1, 1))
        self._plates.append(body)
        return body

    def cover(self, marker_id, covered: bool = True):
        """Hide a marker under a blank sticker (tests: a marker that cannot be seen)."""
        body = self._quad_body(marker_id)
        tex = self._texture(None) if covered else self._texture(marker_id)
        self.world.p.changeVisualShape(body, -1, textureUniqueId=tex)
        (self._covered.add if covered else self._covered.discard)(marker_id)

    def markers(self):
        """(marker id, T_table_marker) of every marker in the world now."""
        w, out = self.world, []
        for k, body in enumerate(w.cliffs):
            if w.cliff_markers[k] is not None:
                pos, quat = w.p.getBasePositionAndOrientation(body)
                out.append((w.cliff_markers[k], from_pos_quat(pos, quat) @ make_T(t=(0, 0, w.cliff_half[k][2]))))
        for i, body in enumerate(w.blocks):
            if w.marker_ids[i] is not None:
                pos, quat = w.p.getBasePositionAndOrientation(body)
                out.append((w.marker_ids[i], from_pos_quat(pos, quat) @ make_T(t=(0, 0, BLOCK_HALF_W))))
        return out

    def _sync_markers(self):
        live = set()
        for mid, T in self.markers():
            body = self._quad_body(mid)
            pos = T[:3, 3] + T[:3, 2] * QUAD_LIFT
            self.world.p.resetBasePositionAndOrientation(body, pos.tolist(), matrix_to_quat(T[:3, :3]))
            live.add(mid)
        for mid, body in self._quads.items():   # markers of removed blocks go under the floor
            if mid not in live:
                self.world.p.resetBasePositionAndOrientation(body, (0, 0, -5), (0, 0, 0, 1))

    # -- images ------------------------------------------------------------------------------
    def render(self, T_table_cam, hide_arm: bool = True):
        """Clean (rgb uint8 HxWx3, depth float32 metres HxW) seen from T_table_cam.

        hide_arm=False: the camera on the arm's hand, rendered where the arm put it, so the arm
        and gripper occlude what they cover, as on the real cell. hide_arm=True (a camera at a
        pose no arm moved to): the arm is taken out of the picture for the render (no physics
        step happens meanwhile); left at home, it hid cliff 0's marker from such views when that
        cliff stood under the hand."""
        self._sync_markers()
        K = self.K
        w = self.world
        robot = getattr(w, "robot", None) if hide_arm else None
        if robot is not None:
            pose = w.p.getBasePositionAndOrientation(robot)
            w.p.resetBasePositionAndOrientation(robot, (0.0, 0.0, -10.0), pose[1])
        try:
            _, _, rgba, zbuf, _ = w.p.getCameraImage(
                K.width, K.height, view_matrix(T_table_cam), projection_matrix(K), renderer=p.ER_TINY_RENDERER)
        finally:
            if robot is not None:
                w.p.resetBasePositionAndOrientation(robot, *pose)
        rgb = np.asarray(rgba, np.uint8).reshape(K.height, K.width, 4)[..., :3].copy()
        z = np.asarray(zbuf, np.float64).reshape(K.height, K.width)
        depth = FAR * NEAR / (FAR - (FAR - NEAR) * z)
        depth[z >= 1.0] = 0.0        # nothing there: no depth, as a real camera
        return rgb, depth.astype(np.float32)

    def noisy(self, rgb, depth):
        """One noisy frame from a clean render (fresh noise at every call).

        What a real camera keeps from frame to frame of one view stays fixed while the same
        clean depth comes back (the last 8 views are kept): the `depth_static` share of the
        depth noise and the occlusion shadows (`shadow_baseline`). A model without those
        draws exactly what it drew before they existed."""
        n, rng = self.noise, self.rng
        gain = n.exposure
        if n.exposure_jitter > 0:
            gain *= max(0.0, 1.0 + n.exposure_jitter * float(rng.standard_normal()))
        img = rgb.astype(np.float32) * np.float32(gain)
        if n.blur_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), n.blur_px)
        if n.colour_sigma > 0:
            img += _gauss(rng, img.shape, n.colour_sigma)
        out_rgb = np.clip(img + 0.5, 0, 255).astype(np.uint8)
        static = shadow = None
        if n.depth_static > 0 or n.shadow_baseline > 0:
            views = self.__dict__.setdefault("_per_view", [])
            for entry in views:
                if entry[0] == n and entry[1].shape == depth.shape and np.array_equal(entry[1], depth):
                    break
            else:
                entry = (n, np.array(depth, copy=True),
                         rng.standard_normal(depth.shape).astype(np.float32) if n.depth_static > 0 else None,
                         n.shadow(depth, self.K.fx) if n.shadow_baseline > 0 else None)
                views.insert(0, entry)
                del views[8:]
            static, shadow = entry[2], entry[3]
        d = depth.astype(np.float32)
        if n.depth_sigma > 0:
            e = _gauss(rng, d.shape, 1.0)
            if static is not None:
                e = np.float32(np.sqrt(1.0 - n.depth_static)) * e + np.float32(np.sqrt(n.depth_static)) * static
            d = d + e * np.float32(n.depth_sigma) * (d / 0.5) ** 2
        if n.depth_dropout > 0:
            d[rng.random(d.shape, dtype=np.float32) < n.depth_dropout] = 0.0
        if shadow is not None:
            d[shadow] = 0.0
        d[depth <= 0] = 0.0
        return out_rgb, d

    def close(self):
        """Take the marker quads and plates out of the world (a later camera on the same world
        must not see stale markers) and delete the texture files."""
        if self.world.cid is not None:
            for body in list(self._quads.values()) + self._plates:
                try:
                    self.world.p.removeBody(body)
                except Exception:       # the world may already be gone
                    pass
        self._quads, self._plates = {}, []
        self._tmp.cleanup()


def _gauss(rng: np.random.Generator, shape, sigma: float) -> np.ndarray:
    """Float32 Gaussian noise drawn by OpenCV's generator, seeded from `rng` (so a camera's noise
    still follows its seed): three to five times numpy's speed on a 640x480 frame, where the
    ten frames of a capture's median spent most of their time."""
    out = np.empty(shape, np.float32)
    cv2.setRNGSeed(int(rng.integers(2 ** 31)))
    ch = shape[2] if len(shape) == 3 else 1
    cv2.randn(out, (0.0,) * ch, (float(sigma),) * ch)
    return out
