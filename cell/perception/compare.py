"""How far a perceived Scene lies from the truth (where one is known: the twin, the emulator)."""
from __future__ import annotations

import math

import numpy as np

from cell.core.geometry import block_in_plane_angle
from cell.core.scene import Scene, quat_to_matrix


def compare(est: Scene, truth: Scene) -> dict:
    """Errors of an estimate against the truth: per block centre (mm, 3-D), in-plane angle
    (deg, of the footprint: geometry.block_in_plane_angle), length (mm); cliff centres and the gap (mm)."""
    tb = {b.id: b for b in truth.blocks}
    blocks = []
    for b in est.blocks:
        t = tb.get(b.id)
        if t is None:
            blocks.append({"id": b.id, "extra": True})
            continue
        dyaw = block_in_plane_angle(quat_to_matrix(b.quat), quat_to_matrix(t.quat))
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
