"""Perception on the twin: render the scan viewpoints, run the real pipeline, compare with
the truth the twin knows."""
from __future__ import annotations

import json
import math
import os

import numpy as np

from ..scene import Scene, quat_to_matrix
from .blocks import ScanResult, scan_detailed
from .config import PerceptionConfig
from .geometry import yaw_of


def compare(est: Scene, truth: Scene) -> dict:
    """Errors of an estimate against the truth: per block centre (mm, 3-D), in-plane angle
    (deg, modulo 180: a block is symmetric), length (mm); cliff centres and the gap (mm)."""
    tb = {b.id: b for b in truth.blocks}
    blocks = []
    for b in est.blocks:
        t = tb.get(b.id)
        if t is None:
            blocks.append({"id": b.id, "extra": True})
            continue
        dyaw = math.remainder(yaw_of(quat_to_matrix(b.quat)) - yaw_of(quat_to_matrix(t.quat)), math.pi)
        blocks.append({"id": b.id, "marker_id": b.marker_id,
                       "centre_mm": 1000 * float(np.linalg.norm(np.subtract(b.pos, t.pos))),
                       "angle_deg": abs(math.degrees(dyaw)),
                       "length_mm": 1000 * abs(b.length - t.length),
                       "length_signed_mm": 1000 * (b.length - t.length),
                       "confidence": est.meta.get("confidence", {}).get(str(b.id))})
    cliffs = [1000 * float(np.linalg.norm(np.subtract(c.pos, t.pos)))
              for c, t in zip(sorted(est.cliffs, key=lambda c: c.pos[1]), sorted(truth.cliffs, key=lambda c: c.pos[1]))]
    return {"blocks": blocks, "cliff_centre_mm": cliffs, "gap_mm": 1000 * abs(est.gap - truth.gap),
            "missing": sorted(set(tb) - {b.id for b in est.blocks})}


def scan_twin_detailed(world, seed: int = 0, noise=None, config: PerceptionConfig | None = None,
                       realsense: bool = True, poses=None, camera=None, record_dir: str | None = None) -> tuple:
    """(ScanResult, report, truth) for a twin World; `camera` reuses a TwinCamera;
    `record_dir` keeps the frames (view<k>.db3 + views.json, for `cell scan --views`)."""
    from ..sim_twin.camera import TwinCamera, scan_poses
    cfg = config or PerceptionConfig()
    cam = camera or TwinCamera(world, noise=noise, config=cfg, seed=seed)
    truth = world.read_scene()
    expected = [m for m in world.marker_ids if m is not None]
    poses = poses or scan_poses()
    files = [None] * len(poses)
    if record_dir:
        os.makedirs(record_dir, exist_ok=True)
        files = [os.path.join(record_dir, f"view{k}.db3") for k in range(len(poses))]
        for f in files:
            if os.path.exists(f):
                os.remove(f)
        with open(os.path.join(record_dir, "views.json"), "w") as fh:
            json.dump([{"file": os.path.basename(f), "pose": T.tolist()} for f, T in zip(files, poses)], fh, indent=1)
        realsense = True
    sources = [(cam.source(T, realsense=realsense, record=f), T) for T, f in zip(poses, files)]
    try:
        res: ScanResult = scan_detailed(sources, cfg, expected_blocks=expected)
    finally:
        for s, _ in sources:
            s.close()
        if camera is None:
            cam.close()
    report = compare(res.scene, truth)
    report["views"] = res.views
    report["timing"] = res.timing
    return res, report, truth


def scan_twin(world, seed: int = 0, noise=None, config: PerceptionConfig | None = None, **kw) -> tuple:
    """(estimated Scene, report): the twin's camera at the scan viewpoints, frames through a
    pyrealsense2 software device, the real perception pipeline, errors against the truth."""
    res, report, _ = scan_twin_detailed(world, seed, noise, config, **kw)
    return res.scene, report
