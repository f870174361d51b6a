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

import numpy as np

from cell.core.scene import BLOCK_HALF_W, CLIFF_HEIGHT, CLIFF_X, L, Scene, quat_to_matrix, skyline_ray_ys
from cell.designer.spec import Placement

PIER_W = 2 * BLOCK_HALF_W
PIER_TOL = 0.004             # |length - L| that still makes a level pier
MIN_OVERLAP = 0.012          # a deck end needs this much of its support under it
CLIFF_OVERHANG = 0.02        # how far the first and last decks reach onto the cliff tops
FACE_CLEARANCE = 0.004       # piers stand clear of the cliff faces
JOINT_GAP = 0.006            # decks meeting on a pier leave this gap: a gripper can set one down
                             # next to the other without touching it
DECK_Z = CLIFF_HEIGHT + BLOCK_HALF_W
RAY_CLEARANCE = 0.004        # wanted between a joint's hole and the nearest success-test ray
OVERHANGS = np.arange(0.012, 0.0205, 0.001)   # first deck onto cliff 0: never further out than
                                              # CLIFF_OVERHANG, the edge of the arm's reach there
EXTRAS = tuple(np.arange(0.0, 0.0065, 0.001))  # how much wider than JOINT_GAP a joint may open
MAX_EXTRA_GAP = EXTRAS[-1]


def layout(scene: Scene, joint_gap: float = None):
    """-> (piers [(index, y)], decks [(index, y_centre)], worst overlap) or None."""
    lo, hi = scene.faces
    gap = JOINT_GAP if joint_gap is None else joint_gap
    blocks = list(enumerate(scene.blocks))
    # a pier must stand level with the cliff tops: standard blocks, within what a scan measures
    standard = [i for i, b in blocks if abs(b.length - L) < PIER_TOL]
    best = None
    for m in range(0, min(3, len(standard)) + 1):
        piers = standard[:m]
        rest = [i for i, _ in blocks if i not in piers]
        for decks in itertools.permutations(rest, m + 1) if len(rest) > m else ():
            cand = _fit(scene, lo, hi, piers, decks, gap)
            if cand and (best is None or cand[2] > best[2]):
                best = cand
        if best:   # fewest piers first: fewer moves, fewer things to fall over
            break
    if best and best[0] and gap > 0:
        piers, decks = [i for i, _ in best[0]], [i for i, _ in best[1]]
        best = _align(scene, lo, hi, piers, decks, gap) or best
    return best


def _fit(scene, lo, hi, piers, decks, gap, overhang=CLIFF_OVERHANG, extra=None):
    """Decks end to end starting `overhang` onto cliff 0, joint k opened to gap + extra[k];
    piers under every joint."""
    lengths = [scene.blocks[i].length for i in decks]
    gaps = [gap + (float(extra[k]) if extra else 0.0) for k in range(len(lengths) - 1)]
    overhang = float(overhang)
    start = lo - overhang
    joints, y = [], start
    for ln, g in zip(lengths[:-1], gaps):
        y += ln + g
        joints.append(y - g / 2)
    end = y + lengths[-1]
    if end < hi + MIN_OVERLAP:
        return None
    worst = min(overhang, end - hi)
    for j, g in zip(joints, gaps):        # a pier centred under each joint carries both ends
        if not (lo + PIER_W / 2 + FACE_CLEARANCE <= j <= hi - PIER_W / 2 - FACE_CLEARANCE):
            return None
        worst = min(worst, PIER_W / 2 - g / 2)
    ys, y = [], start                                             # deck centres
    for ln, g in zip(lengths, gaps + [0.0]):
        ys.append(y + ln / 2)
        y += ln + g
    return [(p, j) for p, j in zip(piers, joints)], list(zip(decks, ys)), worst


def _ray_clearance(a: float, b: float, rays: np.ndarray) -> float:
    """Distance from the hole [a, b] to the nearest success-test ray; negative with a ray in it."""
    k = int(np.searchsorted(rays, a))
    if k < len(rays) and rays[k] <= b:
        return -1.0
    left = a - rays[k - 1] if k > 0 else np.inf
    right = rays[k] - b if k < len(rays) else np.inf
    return float(min(left, right))


def _align(scene, lo, hi, piers, decks, gap):
    """The layout with each joint's hole between two of the success test's rays, if it fits:
    a 6 mm hole in the deck is nothing to a bridge, but a 2 cm-spaced ray that falls into it
    reads as a missing deck (docs/reference.md §1.5). Over the first deck's overhang and each joint's
    width (up to MAX_EXTRA_GAP more): the largest clearance (up to RAY_CLEARANCE), then the
    best support, then the narrowest joints."""
    rays = skyline_ray_ys(lo, hi)
    lengths = [scene.blocks[i].length for i in decks]
    best, best_score = None, None
    for overhang in OVERHANGS:
        for extra in itertools.product(EXTRAS, repeat=len(lengths) - 1):
            y, clear = lo - overhang, np.inf
            for ln, e in zip(lengths[:-1], extra):
                clear = min(clear, _ray_clearance(y + ln, y + ln + gap + e, rays))
                y += ln + gap + e
            score = (min(clear, RAY_CLEARANCE), 0.0, -sum(extra))
            if best_score is not None and score[0] < best_score[0]:
                continue
            cand = _fit(scene, lo, hi, piers, decks, gap, overhang, extra)
            if cand is None:
                continue
            score = (score[0], cand[2], score[2])
            if best_score is None or score > best_score:
                best, best_score = cand, score
    return best


def plan(scene: Scene, joint_gap: float | None = None) -> list:
    """Placements in build order (piers, then decks from cliff 0, then covers), or [] if no
    layout fits. The gap a gripper needs between two decks on a pier is a hole in the deck:
    a spare block laid across it closes it (the shortest spare first). joint_gap=0 lays the
    decks end to end (teleport: no gripper to make room for)."""
    return _placements(scene, layout(scene, joint_gap), joint_gap)


def _placements(scene: Scene, lay, joint_gap: float | None) -> list:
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


COVER_OVERLAP = 0.03         # a cover rests this far on the deck each side of its hole


def cover_for(scene: Scene, hole, refused=()) -> Placement | None:
    """A spare block (one still on the table outside the valley; the shortest first, none in
    `refused`) laid flat across the hole (low, high) in y, on the deck's top; None if no spare
    is long enough."""
    lo, hi = hole
    need = (hi - lo) + 2 * COVER_OVERLAP
    spare = [i for i, b in enumerate(scene.blocks)
             if i not in refused and b.pos[2] < 2 * BLOCK_HALF_W and abs(b.pos[0] - CLIFF_X) > 0.1
             and b.length >= need]
    if not spare:
        return None
    i = min(spare, key=lambda k: scene.blocks[k].length)
    return Placement(i, (lo + hi) / 2, DECK_Z + 2 * BLOCK_HALF_W + 0.001, 0.0)


def explain_infeasible(scene: Scene) -> str:
    total = sum(b.length for b in scene.blocks)
    return (f"no scripted layout: {len(scene.blocks)} blocks totalling {total * 100:.0f} cm cannot deck a "
            f"{scene.gap * 100:.1f} cm gap with standard-block piers")



# -- closed loop: the plan carried out from the scene as it is ----------------------------------
# A placed block within this of where it was sent is part of the structure, however it has
# settled or crept since (later blocks are laid against it as it stands); one further away has
# left it (fell, slid off, never moved) and is placed again. Tighter than this, a structure
# that creeps ~1 cm over a build (python -m cell.bench.creep) would have its piers re-placed under decks.
IN_PLACE_POS = 0.025
IN_PLACE_ANGLE = math.radians(12.0)
FOLLOW_MAX = 0.02            # a deck follows its neighbour by at most this much from the plan
MAX_ATTEMPTS = 3             # tries per placement before the designer gives up
RETRY_WIDEN = 0.003          # each retry of a deck opens its joint by this much more


def _long_axis(quat) -> np.ndarray:
    return quat_to_matrix(quat)[:, 1]        # the block's long axis is its body-local y


def in_place(block, target: Placement) -> bool:
    err = np.subtract(block.pos, target.pos)
    want = np.array([0.0, math.cos(target.theta), math.sin(target.theta)])
    angle = math.acos(min(1.0, abs(float(_long_axis(block.quat) @ want))))   # axis sign is symmetric
    return float(np.linalg.norm(err)) <= IN_PLACE_POS and angle <= IN_PLACE_ANGLE


class ClosedLoop:
    """The scripted designer in a build: the layout is chosen once, from the first scene;
    every later step starts from the scene as it is now. A placement whose block sits where
    it was sent is skipped, one that did not take (a failed plan, a block that slipped off)
    is tried again, and a deck or cover is laid against its neighbours as they stand, not
    where the plan put them, so a structure that crept a few millimetres does not close the
    joint gap. `next(scene)` -> (placement, or None when there is
    nothing left to do; a note for the recording, "" when the step is as planned)."""

    def __init__(self, scene: Scene, joint_gap: float | None = None):
        self.gap = JOINT_GAP if joint_gap is None else joint_gap
        lay = layout(scene, self.gap)
        self.plan = _placements(scene, lay, self.gap)
        n_piers, n_decks = (len(lay[0]), len(lay[1])) if lay else (0, 0)
        self.roles = ["pier"] * n_piers + ["deck"] * n_decks
        self.roles += ["cover"] * (len(self.plan) - len(self.roles))
        # indices into plan, by role
        self.piers = [k for k, r in enumerate(self.roles) if r == "pier"]
        self.decks = [k for k, r in enumerate(self.roles) if r == "deck"]
        self.covers = [k for k, r in enumerate(self.roles) if r == "cover"]
        self.forget()
        self.faces = scene.faces
        self.rays = skyline_ray_ys(*self.faces)
        self.lengths = [b.length for b in scene.blocks]

    def forget(self):
        """No memory of earlier tries: the loop as it starts a build."""
        self.issued = [None] * len(self.plan)     # the target each block was last sent to
        self.attempts = [0] * len(self.plan)
        self.stopped = False

    def _span(self, scene: Scene, k: int):
        """(low, high) y of placement k's block as it stands (a deck: its two ends)."""
        i = self.plan[k].index
        y, half = scene.blocks[i].pos[1], self.lengths[i] / 2
        return y - half, y + half

    def _placed(self, scene: Scene, k: int) -> bool:
        return in_place(scene.blocks[self.plan[k].index], self.issued[k] or self.plan[k])

    def next(self, scene: Scene):
        if self.stopped:          # said once; every later step is a plain no-op
            return None, ""
        note = self._next(scene)
        if note[0] is None and note[1]:
            self.stopped = True
        return note

    def _next(self, scene: Scene):
        if not self.plan:
            return None, explain_infeasible(scene)
        placed = [self._placed(scene, k) for k in range(len(self.plan))]
        for k in range(len(self.plan)):
            if placed[k]:
                continue
            t = self._target(scene, k)
            block_id = scene.blocks[t.index].id
            above = [j for j in range(k + 1, len(self.plan)) if placed[j] and self._rests_on(self.plan[j], t)]
            if above:
                other = scene.blocks[self.plan[above[0]].index].id
                return None, f"gave up: block {block_id} is out of place under block {other}"
            if self.attempts[k] >= MAX_ATTEMPTS:
                return None, f"gave up: block {block_id} not in place after {MAX_ATTEMPTS} tries"
            self.attempts[k] += 1
            self.issued[k] = t
            notes = [f"try {self.attempts[k]} for block {block_id}"] if self.attempts[k] > 1 else []
            if abs(t.y - self.plan[k].y) > 0.001:
                notes.append(f"{self.roles[k]} block {block_id} laid against its neighbour as it stands: "
                             f"y {self.plan[k].y:.3f} -> {t.y:.3f} m")
            return t, "; ".join(notes)
        return self._repair(scene, placed)

    def relay_near_ray(self, scene: Scene, margin: float):
        """The bridge built as planned stands, but a joint's hole lies within `margin` of a ray
        and there is no spare block to cover it: the deck after that hole laid again where its
        holes clear the rays by more (`_repair` with a margin). None when the bridge is not
        this loop's layout. -> (placement or None, note)."""
        if not self.decks or not all(self._placed(scene, k) for k in self.piers + self.decks):
            return None, ""
        return self._repair(scene, [self._placed(scene, k) for k in range(len(self.plan))], margin)

    def _repair(self, scene: Scene, placed, margin: float = 0.0):
        """Everything is placed, yet a ray may fall into a joint's hole (blocks settle and
        creep by millimetres after their release), or come within `margin` of it: lay the deck
        after that hole again, between its neighbours as they stand, where both its holes clear
        the rays by more - if nothing rests on it and it has tries left. -> (placement or None,
        note)."""
        decks, rays = self.decks, self.rays
        pier_y = lambda j: scene.blocks[self.plan[j].index].pos[1]
        for n in range(1, len(decks)):
            k = decks[n]
            prev_end, start = self._span(scene, decks[n - 1])[1], self._span(scene, k)[0]
            nxt = self._span(scene, decks[n + 1])[0] if n + 1 < len(decks) else None
            now = _ray_clearance(prev_end, start, rays)     # -1 when a ray is in it: any clear spot beats it
            if now >= max(margin, 0.0) and now >= 0:         # this deck's joint is clear (by the margin)
                continue
            p, ln = self.plan[k], self.lengths[self.plan[k].index]
            if self.attempts[k] >= MAX_ATTEMPTS or any(     # no tries left, or covered (the ray hits the cover)
                    placed[j] and self._rests_on(self.plan[j], self.issued[k] or p) for j in range(k + 1, len(self.plan))):
                continue
            lo_y = prev_end + self.gap + ln / 2
            hi_y = (nxt - self.gap - ln / 2) if nxt is not None else lo_y + FOLLOW_MAX
            best = None
            for y in np.arange(lo_y, hi_y + 1e-9, 0.0005):
                if not self._supported(n, y, ln, prev_end, pier_y, room=nxt is None):
                    continue
                c = min(_ray_clearance(prev_end, y - ln / 2, rays),
                        _ray_clearance(y + ln / 2, nxt, rays) if nxt is not None else np.inf)
                if c > now and (best is None or c > best[0]):
                    best = (c, float(y))
            if best is None:        # no room between its neighbours
                continue
            self.attempts[k] += 1
            t = Placement(p.index, best[1], p.z, p.theta)
            self.issued[k] = t
            why = "falls into its joint" if now < 0 else f"passes {now * 1000:.1f} mm from its joint's hole"
            return t, (f"deck block {scene.blocks[p.index].id} laid again: a ray of the success test {why}; "
                       f"y {scene.blocks[p.index].pos[1]:.3f} -> {t.y:.3f} m")
        return None, ""

    def _target(self, scene: Scene, k: int) -> Placement:
        """Placement k, re-derived from the blocks it meets as they stand now, when they are in
        place and the result still rests on its supports; otherwise as planned."""
        p, role, decks = self.plan[k], self.roles[k], self.decks
        y = None
        if role == "deck" and decks.index(k) > 0:
            n = decks.index(k)
            prev = decks[n - 1]
            # A retry opens the joint a little more (the usual cause is the held deck touching
            # its neighbour on the way down: the grasp is never exactly where it was planned);
            # then it is widened as the plan did, to keep the holes between the rays.
            base = self.gap + RETRY_WIDEN * self.attempts[k]
            prev_end = self._span(scene, prev)[1] if self._placed(scene, prev) else \
                self.plan[prev].y + self.lengths[self.plan[prev].index] / 2
            pier_y = lambda j: (scene.blocks[self.plan[j].index].pos[1] if self._placed(scene, j)
                                else self.plan[j].y)
            # The joints still to make are aligned together, from the last deck as it stands:
            # this joint's width also decides where every later hole falls.
            chain = decks[n:]
            lens = [self.lengths[self.plan[j].index] for j in chain]
            best = None
            for extra in itertools.product(EXTRAS, repeat=len(chain)):
                end, clear, first = prev_end, np.inf, None
                for m, (l_m, e) in enumerate(zip(lens, extra)):
                    g = (base if m == 0 else self.gap) + e
                    y_m = end + g + l_m / 2
                    if not self._supported(n + m, y_m, l_m, end, pier_y):
                        break
                    clear = min(clear, _ray_clearance(end, end + g, self.rays))
                    first = y_m if m == 0 else first
                    end = y_m + l_m / 2
                else:
                    score = (min(clear, RAY_CLEARANCE), -sum(extra))
                    if best is None or score > best[0]:
                        best = (score, first)
            y = best[1] if best else None
        elif role == "cover":
            c = self.covers.index(k)            # cover c closes the joint after deck c
            a, b = decks[c], decks[c + 1]
            if self._placed(scene, a) and self._placed(scene, b):
                y = (self._span(scene, a)[1] + self._span(scene, b)[0]) / 2
        if y is None or abs(y - p.y) > FOLLOW_MAX or abs(y - p.y) < 1e-6:   # as planned
            return p
        return Placement(p.index, float(y), p.z, p.theta)

    def _supported(self, n, y, ln, prev_end, pier_y, room=True) -> bool:
        """Deck n centred at y still rests on the pier under its joint, leaves the next deck
        room on the next pier, and (the last one) reaches onto cliff 1."""
        decks, piers = self.decks, self.piers
        if n - 1 < len(piers):
            sy = pier_y(piers[n - 1])
            if prev_end - (sy - PIER_W / 2) < MIN_OVERLAP or (sy + PIER_W / 2) - (y - ln / 2) < MIN_OVERLAP:
                return False
        if n < len(piers):
            sy, end = pier_y(piers[n]), y + ln / 2
            if end - (sy - PIER_W / 2) < MIN_OVERLAP or (sy + PIER_W / 2) - (end + self.gap * room) < MIN_OVERLAP:
                return False
        return n < len(decks) - 1 or y + ln / 2 >= self.faces[1] + MIN_OVERLAP

    def _rests_on(self, upper: Placement, lower: Placement) -> bool:
        return _rests_on(upper, lower, self.lengths)


class Expert:
    """The scripted designer asked about any state, for labelling the learned designer's own
    states (DAgger-style, imitate.py): the closed loop's next move
    from the scene as it is, with no memory of earlier tries. The layout depends on the
    blocks' lengths and the cliffs only, never on where the blocks lie, so each task's loop is
    made once. `label(scene)` -> Placement, or None (nothing to do, or the script would give
    up: something in place rests on a block out of place)."""

    def __init__(self, joint_gap: float | None = None, cache: int = 4096):
        self.gap, self.cache, self.loops = joint_gap, cache, {}

    def loop(self, scene: Scene) -> "ClosedLoop":
        key = (tuple(round(f, 5) for f in scene.faces), tuple(round(b.length, 5) for b in scene.blocks))
        if key not in self.loops:
            if len(self.loops) >= self.cache:
                self.loops.pop(next(iter(self.loops)))
            self.loops[key] = ClosedLoop(scene, self.gap)
        loop = self.loops[key]
        loop.forget()
        return loop

    def label(self, scene: Scene):
        return self.loop(scene).next(scene)[0]


def _rests_on(upper: Placement, lower: Placement, lengths) -> bool:
    """A later placement on or across an earlier one: the earlier cannot be re-placed."""
    def half_y(q):
        return 0.5 * (abs(math.cos(q.theta)) * lengths[q.index] + abs(math.sin(q.theta)) * PIER_W)
    return upper.z > lower.z and abs(upper.y - lower.y) < half_y(upper) + half_y(lower)
