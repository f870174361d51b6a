"""A scripted designer written from the task's geometry: what a user without learning builds.

Standing piers of standard blocks (their top is level with the cliff tops) at a spacing the
deck blocks can span, decks lying end to end from one cliff top to the other, each deck
resting on two supports. The layout is searched over the number of piers and the order of
the deck blocks; the one with the largest worst-case support overlap wins. Instructions are
continuous (the planner takes any pose); `plan()` returns them in build order.
"""
from __future__ import annotations

import itertools
import math

from ..scene import BLOCK_HALF_W, CLIFF_HEIGHT, L, Scene
from .env import Placement

PIER_W = 2 * BLOCK_HALF_W
PIER_TOL = 0.004             # |length - L| that still makes a level pier
MIN_OVERLAP = 0.012          # a deck end needs this much of its support under it
CLIFF_OVERHANG = 0.02        # how far the first and last decks reach onto the cliff tops
FACE_CLEARANCE = 0.004       # piers stand clear of the cliff faces
JOINT_GAP = 0.006            # decks meeting on a pier leave this gap: a gripper can set one down
                             # next to the other without touching it
DECK_Z = CLIFF_HEIGHT + BLOCK_HALF_W


def layout(scene: Scene, joint_gap: float = None):
    """-> (piers [(index, y)], decks [(index, y_centre)], worst overlap) or None."""
    lo, hi = scene.faces
    blocks = list(enumerate(scene.blocks))
    # a pier must stand level with the cliff tops: standard blocks, within what a scan measures
    standard = [i for i, b in blocks if abs(b.length - L) < PIER_TOL]
    best = None
    for m in range(0, min(3, len(standard)) + 1):
        piers = standard[:m]
        rest = [i for i, _ in blocks if i not in piers]
        for decks in itertools.permutations(rest, m + 1) if len(rest) > m else ():
            cand = _fit(scene, lo, hi, piers, decks, JOINT_GAP if joint_gap is None else joint_gap)
            if cand and (best is None or cand[2] > best[2]):
                best = cand
        if best:
            return best   # fewest piers first: fewer moves, fewer things to fall over
    return best


def _fit(scene, lo, hi, piers, decks, gap):
    """Decks end to end starting CLIFF_OVERHANG onto cliff 0; piers under every joint."""
    lengths = [scene.blocks[i].length for i in decks]
    start = lo - CLIFF_OVERHANG
    joints, y = [], start
    for ln in lengths[:-1]:
        y += ln + gap
        joints.append(y - gap / 2)
    end = y + lengths[-1]
    if end < hi + MIN_OVERLAP:
        return None
    worst = min(CLIFF_OVERHANG, end - hi)
    for j in joints:                      # a pier centred under each joint carries both ends
        if not (lo + PIER_W / 2 + FACE_CLEARANCE <= j <= hi - PIER_W / 2 - FACE_CLEARANCE):
            return None
        worst = min(worst, PIER_W / 2 - gap / 2)
    ys, y = [], start                                             # deck centres
    for ln in lengths:
        ys.append(y + ln / 2)
        y += ln + gap
    return [(p, j) for p, j in zip(piers, joints)], list(zip(decks, ys)), worst


def plan(scene: Scene, joint_gap: float | None = None) -> list:
    """Placements in build order (piers, then decks from cliff 0, then covers), or [] if no
    layout fits. The gap a gripper needs between two decks on a pier is a hole in the deck:
    a spare block laid across it closes it (the shortest spare first). joint_gap=0 lays the
    decks end to end (teleport: no gripper to make room for)."""
    lay = layout(scene, joint_gap)
    if lay is None:
        return []
    piers, decks, _ = lay
    out = [Placement(i, y, scene.blocks[i].length / 2, math.pi / 2) for i, y in piers]
    out += [Placement(i, y, DECK_Z + 0.001, 0.0) for i, y in decks]
    used = {i for i, _ in piers} | {i for i, _ in decks}
    spare = sorted((i for i in range(len(scene.blocks)) if i not in used), key=lambda i: scene.blocks[i].length)
    for (_, joint), i in zip(piers if joint_gap != 0 else [], spare):
        out.append(Placement(i, joint, DECK_Z + 2 * BLOCK_HALF_W + 0.001, 0.0))
    return out


def explain_infeasible(scene: Scene) -> str:
    total = sum(b.length for b in scene.blocks)
    return (f"no scripted layout: {len(scene.blocks)} blocks totalling {total * 100:.0f} cm cannot deck a "
            f"{scene.gap * 100:.1f} cm gap with standard-block piers")

