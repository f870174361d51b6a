"""From views (frame + camera pose in the table frame) to a Scene.

Per view: median frame -> marker poses (markers.py) -> table frame; all depth points go
into one top-down height map of the table (the highest point per 1 mm cell, and which
cells any view saw). Per marker: the views' poses are fused. Per block: the pose follows
from the top-face marker (centre 2.5 cm below it); the length from the height map — the
cells above the table mask (3 cm) in the block's top-face height band, the connected
region under the marker, its contour approximated (4 vertices expected) and its
minAreaRect; the rectangle is matched to the marker by nearest centre (< 5 cm) and
cross-checked with it (width, axis). A confidence in [0, 1] per block combines the
reprojection error, the depth checks, the footprint check and the views' agreement.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from cell.core.geometry import block_angle, make_T, matrix_to_quat, yaw_of
from cell.core.scene import BLOCK_HALF_W, CLIFF_HALF, Block, Cliff, Scene
from cell.perception.camera import Frame, FrameSource, Intrinsics, median_frame
from cell.perception.config import PerceptionConfig, PerceptionError
from cell.perception.markers import make_detector, observe

DEFAULT_THRESHOLD = 0.5


# -- the top-down height map ---------------------------------------------------------------------
_RAYS: dict = {}


def pixel_rays(K: Intrinsics):
    """(x/z, y/z) of every pixel's ray, distortion removed, flattened (cached per camera)."""
    if K not in _RAYS:
        u, v = np.meshgrid(np.arange(K.width, dtype=np.float64), np.arange(K.height, dtype=np.float64))
        uv = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
        n = cv2.undistortPoints(uv, K.K, K.dist).reshape(-1, 2).astype(np.float32)
        _RAYS[K] = (np.ascontiguousarray(n[:, 0]), np.ascontiguousarray(n[:, 1]))
    return _RAYS[K]


def table_points(frame: Frame, T_table_cam: np.ndarray) -> np.ndarray:
    """(N, 3) table-frame points of every pixel with depth."""
    d = frame.depth.ravel()
    ok = d > 0
    rx, ry = pixel_rays(frame.intrinsics)
    z = d[ok]
    x, y = rx[ok] * z, ry[ok] * z
    R, t = T_table_cam[:3, :3].astype(np.float32), T_table_cam[:3, 3].astype(np.float32)
    return np.stack([R[i, 0] * x + R[i, 1] * y + R[i, 2] * z + t[i] for i in range(3)], axis=1)


class HeightMap:
    """Highest point per cell over the table (NaN: nothing above the mask) and the cells
    that some view saw at all (to tell a block's end from the edge of the views)."""

    def __init__(self, config: PerceptionConfig, x=(0.5, 1.7), y=(-0.4, 1.6)):
        self.res, self.x0, self.y0 = config.grid_m, x[0], y[0]
        self.cameras = []            # (T_table_cam, intrinsics) of the views added
        self.min_z = config.table_z + config.mask_height
        self.shape = (int(round((y[1] - y[0]) / self.res)), int(round((x[1] - x[0]) / self.res)))
        self.top = np.full(self.shape, -np.inf, np.float32)
        self.seen = np.zeros(self.shape, bool)

    def cell(self, xy):
        return (int(math.floor((xy[1] - self.y0) / self.res)), int(math.floor((xy[0] - self.x0) / self.res)))

    def xy(self, rows, cols):
        return np.c_[self.x0 + (np.asarray(cols) + 0.5) * self.res, self.y0 + (np.asarray(rows) + 0.5) * self.res]

    def add(self, P: np.ndarray, T_table_cam=None, K: Intrinsics | None = None):
        if K is not None:
            self.cameras.append((T_table_cam, K))
        r = np.floor((P[:, 1] - self.y0) / self.res).astype(np.int64)
        c = np.floor((P[:, 0] - self.x0) / self.res).astype(np.int64)
        ok = (r >= 0) & (r < self.shape[0]) & (c >= 0) & (c < self.shape[1])
        r, c, z = r[ok], c[ok], P[ok, 2]
        self.seen[r, c] = True
        hi = z > self.min_z
        flat = r[hi] * self.shape[1] + c[hi]
        np.maximum.at(self.top.reshape(-1), flat, z[hi])


@dataclass
class Footprint:
    length: float
    width: float
    centre: tuple          # table xy
    yaw: float             # of the long axis (rad, modulo pi)
    vertices: int          # of the 4-vertex contour approximation
    truncated: bool        # an end borders cells no view saw: the length is a lower bound


def footprint(hmap: HeightMap, marker_T: np.ndarray, config: PerceptionConfig, reach: float = 0.2):
    """The block's top-face rectangle near its marker, or None: the height-map cells within
    `face_band` of the marker's plane (which separates a block from a cliff it lies on and
    from its own side faces, smeared by depth noise at a slant), the connected region under
    the marker, its 4-vertex contour approximation and minAreaRect. Sizes are corrected
    for the plane's slope (a tilted block looks shorter from above)."""
    pm, n = marker_T[:3, 3], marker_T[:3, 2]
    if n[2] < 0.3:
        return None                       # a face this steep is not a top face seen from above
    grad = -n[:2] / n[2]                  # dz/dx, dz/dy of the top-face plane
    rc = hmap.cell(pm[:2])
    w = int(reach / hmap.res)
    r0, c0 = max(rc[0] - w, 0), max(rc[1] - w, 0)
    top = hmap.top[r0:rc[0] + w, c0:rc[1] + w]
    rows, cols = np.mgrid[r0:r0 + top.shape[0], c0:c0 + top.shape[1]]
    xy = hmap.xy(rows.ravel(), cols.ravel())
    z_face = (pm[2] + (xy - pm[:2]) @ grad).reshape(top.shape)
    mask = (np.abs(top - z_face) <= config.face_band).astype(np.uint8)
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))   # sampling holes
    n_lab, labels, stats, cents = cv2.connectedComponentsWithStats(mask, connectivity=4)
    here = (rc[0] - r0, rc[1] - c0)
    best, best_d = None, config.match_xy / hmap.res
    for k in range(1, n_lab):
        if stats[k, cv2.CC_STAT_AREA] < 50:
            continue
        inside = 0 <= here[0] < labels.shape[0] and 0 <= here[1] < labels.shape[1] and labels[here] == k
        d = 0.0 if inside else math.hypot(cents[k][0] - here[1], cents[k][1] - here[0])
        if d < best_d:
            best, best_d = k, d
    if best is None:
        return None
    comp = (labels == best).astype(np.uint8)
    contours, _ = cv2.findContours(comp, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cnt = max(contours, key=cv2.contourArea)
    approx = cv2.approxPolyDP(cnt, 0.02 * cv2.arcLength(cnt, True), True)
    (cx, cy), (a, b), ang = cv2.minAreaRect(cnt.astype(np.float32))
    # the outermost occupied cells straddle the true edge: their centres are unbiased
    a, b = a * hmap.res, b * hmap.res
    yaw = math.radians(ang) + (0.0 if a >= b else math.pi / 2)
    d = np.array([math.cos(yaw), math.sin(yaw)])
    perp = np.array([-d[1], d[0]])
    length = max(a, b) * math.sqrt(1 + float(grad @ d) ** 2)
    width = min(a, b) * math.sqrt(1 + float(grad @ perp) ** 2)
    centre = (hmap.x0 + (c0 + cx + 0.5) * hmap.res, hmap.y0 + (r0 + cy + 0.5) * hmap.res)
    z_at = lambda p: float(pm[2] + (np.asarray(p) - pm[:2]) @ grad)  # noqa: E731
    return Footprint(length, width, centre, yaw, len(approx),
                     _truncated(hmap, centre, d, perp, max(a, b), min(a, b), z_at))


def in_image(T_table_cam, K: Intrinsics, P, margin=3.0) -> np.ndarray:
    """Which table-frame points project inside the image (occlusion not considered)."""
    Tc = np.linalg.inv(T_table_cam)
    Pc = np.asarray(P, float) @ Tc[:3, :3].T + Tc[:3, 3]
    z = Pc[:, 2]
    u = K.fx * Pc[:, 0] / np.where(z > 0, z, 1) + K.cx
    v = K.fy * Pc[:, 1] / np.where(z > 0, z, 1) + K.cy
    return (z > 0) & (u >= margin) & (u <= K.width - 1 - margin) & (v >= margin) & (v <= K.height - 1 - margin)


def _truncated(hmap: HeightMap, centre, d, perp, length, width, z_at) -> bool:
    """True when an end of the rectangle lies at the edge of every view that could show it:
    the block may go on beyond. (Cells behind a block are occluded, not out of view, so the
    test asks the cameras, not the height map.)"""
    for sign in (-1, 1):
        ends = []
        for off in (-width / 2, 0.0, width / 2):
            p = np.asarray(centre) + sign * d * (length / 2 + 0.004) + perp * off
            ends.append(np.r_[p, z_at(p)])
        if not any(in_image(T, K, ends).all() for T, K in hmap.cameras):
            return True
    return False


# -- fusion ----------------------------------------------------------------------------------
@dataclass
class Fused:
    marker_id: int
    T: np.ndarray                 # table-frame marker pose
    views: int
    reproj_px: float              # worst view
    spread_mm: float              # largest distance of a view's position from the fused one
    depth: bool                   # every view had depth on the marker
    ambiguous_views: int = 0


def fuse(obs: list) -> Fused:
    """Chordal mean of the rotations, error-weighted mean of the positions."""
    Ts = [T for _, T in obs]
    w = np.array([1.0 / (o.reproj_px ** 2 + 0.05) for o, _ in obs])
    t = sum(wi * T[:3, 3] for wi, T in zip(w, Ts)) / w.sum()
    M = sum(wi * T[:3, :3] for wi, T in zip(w, Ts))
    U, _, Vt = np.linalg.svd(M)
    R = U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt
    spread = max(np.linalg.norm(T[:3, 3] - t) for T in Ts) * 1000
    return Fused(obs[0][0].marker_id, make_T(R, t), len(obs), max(o.reproj_px for o, _ in obs), float(spread),
                 all(o.depth_points > 0 for o, _ in obs))


def confidence(f: Fused, fp: Footprint | None, fp_ok: bool, length_known: bool = False) -> tuple:
    """(confidence, reasons): each factor is 1 when its check is clean. `length_known`: the
    length comes from an earlier scan (a block's length does not change), so a footprint that
    runs out of view, or none, costs nothing."""
    reasons = []
    c = math.exp(-(f.reproj_px / 2.0) ** 2)
    if f.reproj_px > 1.0:
        reasons.append(f"reprojection {f.reproj_px:.2f} px")
    c *= 1 - 0.15 ** f.views
    if f.views > 1:
        c *= math.exp(-(f.spread_mm / 3.0) ** 2)
        if f.spread_mm > 2:
            reasons.append(f"views disagree by {f.spread_mm:.1f} mm")
    if not f.depth:
        c *= 0.5
        reasons.append("no depth on the marker")
    if length_known and (fp is None or fp.truncated or not fp_ok):
        # later scans: the length is the earlier scans' mean, the pose the marker's; a footprint that
        # runs out of view or merges with a block laid against this one says nothing against it
        reasons.append("length as measured before")
    elif fp.truncated:
        c *= 0.4
        reasons.append("footprint runs out of view (length is a lower bound)")
    elif not fp_ok:
        c *= 0.4
        reasons.append("footprint disagrees with the marker")
    return c, reasons


# -- the scan ----------------------------------------------------------------------------------
@dataclass
class ScanResult:
    scene: Scene
    views: list = field(default_factory=list)        # per view: marker ids seen
    timing: dict = field(default_factory=dict)


def scan(views, config: PerceptionConfig | None = None, expected_blocks=None, prior: Scene | None = None) -> Scene:
    """views: iterable of (FrameSource | Frame, T_table_cam). Returns a Scene with
    source="perception" and per-block confidence in scene.meta["confidence"]; raises
    PerceptionError naming markers that no view saw or that stay ambiguous.

    `prior`: the scene the cell expects (the last estimate with the executed placement applied).
    A block or cliff whose marker no view sees keeps its expected pose where depth agrees with it
    (`hidden_agrees`), or where no view looks at it; where depth contradicts it the scan raises
    PerceptionError naming it (`disagree`), never accepting it silently."""
    return scan_detailed(views, config, expected_blocks, prior).scene


def scan_detailed(views, config: PerceptionConfig | None = None, expected_blocks=None,
                  prior: Scene | None = None) -> ScanResult:
    cfg = config or PerceptionConfig()
    detector = make_detector(cfg)
    hmap = HeightMap(cfg)
    by_marker: dict = {}
    seen_per_view, t_read, t_median, t_proc, n_frames = [], 0.0, 0.0, 0.0, 0
    depths = []                      # (depth, T_table_cam, intrinsics) per view: hidden markers' check
    for src, T_table_cam in views:
        t0 = time.perf_counter()
        frames = [src.read() for _ in range(cfg.median_frames)] if isinstance(src, FrameSource) else [src]
        n_frames += len(frames)
        t05 = time.perf_counter()
        frame = median_frame(frames)
        t1 = time.perf_counter()
        t_median += t1 - t05
        obs = observe(frame, detector, cfg)
        hmap.add(table_points(frame, T_table_cam), T_table_cam, frame.intrinsics)
        depths.append((frame.depth, T_table_cam, frame.intrinsics))
        for o in obs:
            by_marker.setdefault(o.marker_id, []).append((o, T_table_cam @ o.T_cam_marker))
        seen_per_view.append(sorted(o.marker_id for o in obs))
        t_read += t05 - t0
        t_proc += time.perf_counter() - t1
    t2 = time.perf_counter()
    scene = _build(by_marker, hmap, cfg, expected_blocks, prior, depths)
    t_fuse = time.perf_counter() - t2
    scene.meta["views"] = seen_per_view
    timing = {"read_s": t_read, "median_s": t_median, "process_s": t_proc, "fuse_s": t_fuse,
              "frames": n_frames, "views": len(seen_per_view)}
    scene.meta["timing"] = timing
    return ScanResult(scene, seen_per_view, timing)


def _expected(cfg: PerceptionConfig, by_marker: dict, expected_blocks):
    exp = expected_blocks if expected_blocks is not None else cfg.expected_blocks
    if exp is not None:
        return sorted(exp)
    seen = [m for m in by_marker if cfg.role(m) and cfg.role(m)[0] == "block"]
    if not seen:
        return [cfg.block_marker_base]     # at least one block: "marker 10 (block 0) not seen"
    return list(range(cfg.block_marker_base, max(seen) + 1))


def _build(by_marker: dict, hmap: HeightMap, cfg: PerceptionConfig, expected_blocks, prior=None,
           depths=()) -> Scene:
    """The Scene from the markers every view saw and the height map.

    Long: one pass from the fused markers to the scene (what is missing or kept, the cliffs, then
    each block with its footprint and confidence), each part reading the parts before."""
    blocks_exp = _expected(cfg, by_marker, expected_blocks)
    needed = sorted(cfg.cliff_markers) + blocks_exp
    missing = [m for m in needed if m not in by_marker]
    kept = {}
    if prior is not None and missing:
        kept, disagree = _keep_hidden(missing, prior, depths, cfg)
        if disagree:
            raise PerceptionError("; ".join(disagree.values()), missing=sorted(disagree))
        missing = [m for m in missing if m not in kept]
    fused, ambiguous = {}, []
    for m in needed:
        if m in missing or m in kept:
            continue
        good = [(o, T) for o, T in by_marker[m] if not o.ambiguous and o.reproj_px <= cfg.max_reproj_px]
        if not good:
            ambiguous.append(m)
            continue
        fused[m] = fuse(good)
        fused[m].ambiguous_views = len(by_marker[m]) - len(good)
    if prior is not None:
        kept.update(_keep_poorly_seen(fused, prior, depths, cfg))
    if missing or ambiguous:
        parts = [f"{cfg.describe(m)} not seen in any view" for m in missing]
        parts += [f"{cfg.describe(m)} pose ambiguous or unreliable in all {len(by_marker[m])} views"
                  for m in ambiguous]
        raise PerceptionError("; ".join(parts), missing=missing, ambiguous=ambiguous)

    cliffs = []
    for m, k in sorted(cfg.cliff_markers.items(), key=lambda kv: kv[1]):
        if m in kept:
            cliffs.append(kept[m][0])
            continue
        T = fused[m].T
        centre = T[:3, 3] - T[:3, 2] * cfg.cliff_marker_depth
        cliffs.append(Cliff(k, tuple(float(x) for x in centre), (CLIFF_HALF,) * 3, m))

    blocks, conf, details, no_fp = [], {}, {}, []
    known = {b.marker_id: b.length for b in prior.blocks} if prior is not None else {}
    # a block's length does not change: each clean footprint joins the mean of the ones before
    # (the height map's cells quantise a single reading to about a millimetre)
    seen_n = {int(k): int(v) for k, v in (prior.meta.get("length_n", {}) if prior is not None else {}).items()}
    length_n = {m: seen_n.get(m, 1) for m in known}
    for m in blocks_exp:
        i = cfg.role(m)[1]
        if m in kept:
            b, c, why = kept[m]
            blocks.append(b)
            conf[str(i)] = c
            details[str(i)] = {"marker_id": m, "views": 0, "kept": why, "reasons": [why]}
            continue
        f = fused[m]
        R, pm = f.T[:3, :3], f.T[:3, 3]
        centre = pm - R[:, 2] * cfg.block_marker_depth
        fp = footprint(hmap, f.T, cfg)
        if fp is None and m in known:        # a pose from its marker, the length from before
            c, reasons = confidence(f, None, False, length_known=True)
            c = _agrees_with_prior(c, reasons, prior, m, centre, R)
            blocks.append(Block(i, float(known[m]), tuple(float(x) for x in centre), matrix_to_quat(R), m))
            conf[str(i)] = round(c, 3)
            details[str(i)] = {"marker_id": m, "views": f.views, "reproj_px": round(f.reproj_px, 3), "reasons": reasons}
            continue
        if fp is None:
            no_fp.append(m)
            continue
        yaw_axis = yaw_of(R) + math.pi / 2          # the long axis is the block's y
        d_axis = abs(math.remainder(fp.yaw - yaw_axis, math.pi))
        d_centre = math.hypot(fp.centre[0] - centre[0], fp.centre[1] - centre[1])
        fp_ok = (d_axis < math.radians(5) and d_centre < 0.01 and abs(fp.width - 2 * BLOCK_HALF_W) < 0.008
                 and fp.vertices == 4)
        flat = R[2, 2] > math.cos(math.radians(5))
        if fp_ok and flat and not fp.truncated:
            # a 10-25 cm rectangle fixes the in-plane angle better than a 4 cm marker
            w_fp = (fp.length / 0.1) ** 2
            dyaw = math.remainder(fp.yaw - yaw_axis, math.pi) * w_fp / (w_fp + 1)
            c, s = math.cos(dyaw), math.sin(dyaw)
            R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ R
            centre[:2] = 0.5 * (centre[:2] + np.asarray(fp.centre))
        c, reasons = confidence(f, fp, fp_ok, length_known=m in known)
        if m not in known:
            length, length_n[m] = fp.length, 1
        elif fp.truncated or not fp_ok:
            length = known[m]
        else:
            n = length_n[m]
            length, length_n[m] = (known[m] * n + fp.length) / (n + 1), n + 1
        c = _agrees_with_prior(c, reasons, prior, m, centre, R)
        blocks.append(Block(i, float(length), tuple(float(x) for x in centre), matrix_to_quat(R), m))
        conf[str(i)] = round(c, 3)
        details[str(i)] = {"marker_id": m, "views": f.views, "reproj_px": round(f.reproj_px, 3),
                           "spread_mm": round(f.spread_mm, 2), "depth": f.depth,
                           "ambiguous_views": f.ambiguous_views,
                           "footprint": {"length": round(fp.length, 4), "width": round(fp.width, 4),
                                         "vertices": fp.vertices, "truncated": fp.truncated, "agrees": fp_ok},
                           "reasons": reasons}
    if no_fp:
        raise PerceptionError("; ".join(f"{cfg.describe(m)}: no depth footprint near the marker, its length "
                                        "cannot be measured" for m in no_fp), missing=no_fp)
    unknown = sorted(m for m in by_marker if m not in needed)
    meta = {"confidence": conf, "blocks": details, "unused_markers": unknown,
            "length_n": {str(m): n for m, n in sorted(length_n.items())},
            "cliffs": {str(c.id): ({"marker_id": c.marker_id, "kept": kept[c.marker_id][2]} if c.marker_id in kept else
                                   {"marker_id": c.marker_id, "views": fused[c.marker_id].views,
                                    "reproj_px": round(fused[c.marker_id].reproj_px, 3)}) for c in cliffs}}
    return Scene(cliffs, blocks, source="perception", meta=meta)


# A hidden marker's block keeps its expected pose only where depth agrees. Each view's pixel rays
# that would enter the expected box are checked against the depth measured along them: a ray
# that went on past the box (measured more than HIDDEN_TOL beyond its entry) says the box is not
# there; one stopped in front of it (another block lying over it) or at its face agrees. At most
# HIDDEN_THROUGH_MAX of the rays may see through it; with fewer than HIDDEN_MIN_RAYS rays no view
# looks at it, and it stays as last scanned.
HIDDEN_TOL = 0.015
HIDDEN_THROUGH_MAX = 0.2
HIDDEN_MIN_RAYS = 50
KEPT_CONFIDENCE = 0.6           # an agreeing hidden block: enough to design from, below a seen one
NOT_IN_VIEW = "marker not in view: as last scanned"    # the reason a block no view looked at is kept


AGREE_MM, AGREE_DEG = 5.0, 3.0    # a seen block this near its expected pose confirms it


def _agrees_with_prior(c: float, reasons: list, prior, m: int, centre, R) -> float:
    """A block seen where the cell expects it (within AGREE_MM and AGREE_DEG of the prior) is
    confirmed by both: its confidence is at least an agreeing hidden block's."""
    if prior is None or c >= KEPT_CONFIDENCE:
        return c
    from cell.core.scene import quat_to_matrix
    b = next((b for b in prior.blocks if b.marker_id == m), None)
    if b is None:
        return c
    d_mm = 1000 * float(np.linalg.norm(np.subtract(centre, b.pos)))
    d_deg = math.degrees(block_angle(quat_to_matrix(b.quat), R))     # as solids: the marker's face may differ
    if d_mm <= AGREE_MM and d_deg <= AGREE_DEG:
        reasons.append(f"agrees with its expected pose ({d_mm:.1f} mm, {d_deg:.1f} deg)")
        return KEPT_CONFIDENCE
    return c


def _box_entry(depth, T_table_cam, K: Intrinsics, pos, quat, half) -> tuple:
    """(entry depth along the optical axis, measured depth) of the pixels whose rays enter the
    box and have a measured depth (slab method in the box's frame)."""
    from cell.core.scene import quat_to_matrix
    rx, ry = pixel_rays(K)
    d = depth.ravel()
    ok = d > 0
    dirs = np.stack([rx[ok], ry[ok], np.ones(int(ok.sum()), np.float32)], axis=1)   # z = 1: t is a depth
    R_tb = quat_to_matrix(quat)
    T_box_cam = np.linalg.inv(make_T(R_tb, pos)) @ T_table_cam
    o = T_box_cam[:3, 3]
    v = dirs @ T_box_cam[:3, :3].T.astype(np.float32)
    h = np.asarray(half, np.float32)
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-h - o) / v, (h - o) / v
    t_near = np.nanmax(np.minimum(t1, t2), axis=1)
    t_far = np.nanmin(np.maximum(t1, t2), axis=1)
    hit = (t_far >= np.maximum(t_near, 0.0)) & np.isfinite(t_near)
    return np.maximum(t_near[hit], 0.0), d[ok][hit]


def _keep_poorly_seen(fused: dict, prior: Scene, depths, cfg: PerceptionConfig) -> dict:
    """{marker: kept} for blocks whose marker every view saw too poorly to design from (one
    view's reprojection error alone puts it below DEFAULT_THRESHOLD) but whose depth agrees with
    the pose the cell expects: such a detection says less than the depth does, so the block is
    treated as hidden (a pier seen at the edge of a partial view, its corners a pixel or two off)."""
    poor = [m for m, f in fused.items() if cfg.role(m) and cfg.role(m)[0] == "block"
            and math.exp(-(f.reproj_px / 2.0) ** 2) * (1 - 0.15 ** f.views) < DEFAULT_THRESHOLD]
    if not poor:
        return {}
    kept, _ = _keep_hidden(poor, prior, depths, cfg)      # depth disagrees: the detection stands
    out = {}
    for m, (thing, c, why) in kept.items():
        why = why.replace("marker hidden; ", "").replace("marker not in view: ", "")
        out[m] = (thing, c, f"seen too poorly (reprojection {fused[m].reproj_px:.2f} px); {why}")
        del fused[m]
    return out


def _keep_hidden(missing, prior: Scene, depths, cfg: PerceptionConfig) -> tuple:
    """({marker: (Block | Cliff, confidence, why)} kept from the prior, {marker: why} contradicted)."""
    by_marker = {b.marker_id: b for b in prior.blocks if b.marker_id is not None}
    by_marker.update({c.marker_id: c for c in prior.cliffs if c.marker_id is not None})
    kept, disagree = {}, {}
    for m in missing:
        thing = by_marker.get(m)
        if thing is None:
            continue
        half = thing.half if isinstance(thing, Cliff) else thing.half_extents
        quat = getattr(thing, "quat", (0.0, 0.0, 0.0, 1.0))
        entry, measured = [], []
        for depth, T, K in depths:
            e, d = _box_entry(depth, T, K, thing.pos, quat, half)
            entry.append(e)
            measured.append(d)
        entry, measured = np.concatenate(entry or [np.zeros(0)]), np.concatenate(measured or [np.zeros(0)])
        n = len(entry)
        if n < HIDDEN_MIN_RAYS:
            kept[m] = (thing, KEPT_CONFIDENCE, NOT_IN_VIEW)
            continue
        through = float(np.mean(measured > entry + HIDDEN_TOL))
        if through <= HIDDEN_THROUGH_MAX:
            kept[m] = (thing, KEPT_CONFIDENCE, f"marker hidden; depth agrees with its expected pose "
                                               f"({100 * (1 - through):.0f} % of {n} rays stop at or before it)")
        else:
            disagree[m] = (f"{cfg.describe(m)} hidden, and depth disagrees with its expected pose at "
                           f"({thing.pos[0]:.3f}, {thing.pos[1]:.3f}, {thing.pos[2]:.3f}): {100 * through:.0f} % "
                           f"of {n} rays into it see more than {1000 * HIDDEN_TOL:.0f} mm past it")
    return kept, disagree


def check_confidence(estimate: Scene, threshold: float = DEFAULT_THRESHOLD) -> Scene:
    """The design stage's gate: raise PerceptionError listing every block whose confidence
    is below threshold (with why); returns the estimate when all pass."""
    conf = estimate.meta.get("confidence", {})
    details = estimate.meta.get("blocks", {})
    low = []
    for b in estimate.blocks:
        c = conf.get(str(b.id))
        if c is None or c < threshold:
            why = ", ".join(details.get(str(b.id), {}).get("reasons", [])) or "no confidence recorded"
            low.append((b.id, b.marker_id, c, why))
    if low:
        items = "; ".join(f"block {i} (marker {m}) {'?' if c is None else f'{c:.2f}'}: {why}" for i, m, c, why in low)
        raise PerceptionError(f"{len(low)} block(s) below confidence {threshold:.2f}: {items}",
                              low=[i for i, *_ in low])
    return estimate
