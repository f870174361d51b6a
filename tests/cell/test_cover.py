"""A scanned bridge whose deck has a hole within a few millimetres of a success-test ray is
covered with a spare block before it is called verified: an estimate that far off the truth
would put the ray into the hole (the emulated real path's false verdict)."""
import math

import pytest

from cell.core.scene import BLOCK_HALF_W, CLIFF_X, Block, Scene, make_scene
from cell.designer.scripted import DECK_Z, cover_for, plan
from cell.runtime.bus import Bus
from cell.runtime.controller import COVER_MARGIN, Controller, holes_near_rays, verify
from cell.runtime.designer_node import DesignerService
from cell.runtime.planner_node import PlannerService
from cell.runtime.twin_node import serve_twin

TASK = ([0.2, 0.2, 0.25, 0.25, 0.25, 0.12, 0.14], 0.41)     # one pier, its hole 7.5 mm from a ray


def _two_decks(hole_lo: float, hole_w: float = 0.006) -> Scene:
    """A pier under a joint of two decks whose hole is [hole_lo, hole_lo + hole_w]; two spares."""
    s = make_scene([0.2, 0.25, 0.25, 0.12, 0.3], gap=0.4)
    lo, hi = s.faces
    flat = (0.0, 0.0, 0.0, 1.0)
    stand = (math.sin(math.pi / 4), 0.0, 0.0, math.cos(math.pi / 4))
    b = s.blocks
    b[0].pos, b[0].quat = (CLIFF_X, hole_lo + hole_w / 2, 0.1), stand
    b[1].pos, b[1].quat = (CLIFF_X, hole_lo - b[1].length / 2, DECK_Z), flat
    b[2].pos, b[2].quat = (CLIFF_X, hole_lo + hole_w + b[2].length / 2, DECK_Z), flat
    return s


def _ray_near(scene: Scene) -> float:
    from cell.core.scene import skyline_ray_ys
    return float(skyline_ray_ys(*scene.faces)[10])


def test_a_hole_near_a_ray_is_found_and_one_clear_of_it_is_not():
    probe = _two_decks(0.6)
    ray = _ray_near(probe)
    # decks of 25 cm from ~0.35 to ~0.85 m leave the rays between them hitting; the hole 1.5 mm
    # past a ray is found, the same hole 5 mm past it is not
    near = _two_decks(ray + 0.0015)
    holes = holes_near_rays(near, COVER_MARGIN)
    assert len(holes) == 1 and holes[0][0] == pytest.approx(ray + 0.0015, abs=0.0015)   # rays meet a box ~1 mm out
    assert holes_near_rays(_two_decks(ray + 0.005), COVER_MARGIN) == []


def test_the_cover_is_the_shortest_spare_long_enough_and_none_when_refused():
    s = _two_decks(0.6)
    p = cover_for(s, (0.6, 0.606))
    assert p.index == 3 and p.y == pytest.approx(0.603) and p.z > DECK_Z + BLOCK_HALF_W
    assert cover_for(s, (0.6, 0.606), refused={3}).index == 4
    assert cover_for(s, (0.6, 0.606), refused={3, 4}) is None
    s.blocks.append(Block(9, 0.05, (0.9, 1.2, BLOCK_HALF_W), (0, 0, 0, 1), 19))
    assert cover_for(s, (0.6, 0.606), refused={3, 4}) is None     # 5 cm cannot rest on both decks


class ShiftedScanner:
    """The twin's true scene, and once the bridge stands, as a camera `shift` m off in y on
    every block above the table would estimate it: a stand-in for perception's error at the
    verdict (earlier, the designer would lay the next deck against the shifted one)."""

    def __init__(self, twin, shift: float):
        self.twin, self.shift, self.truth, self.request = twin, shift, None, None

    def scan(self, step, prior=None, focus_y=None, full=False):
        with self.twin.lock:
            truth = self.twin.world.read_scene()
        self.truth = truth.to_dict()
        for b in truth.blocks if verify(truth).success else ():
            if b.pos[2] > 2 * BLOCK_HALF_W:
                b.pos = (b.pos[0], b.pos[1] + self.shift, b.pos[2])
        truth.meta["scan"] = {"views": [0, 1, 2, 3]}
        truth.meta["confidence"] = {str(b.id): 1.0 for b in truth.blocks}
        return truth

    @staticmethod
    def expect(scene, ins):
        return scene


def _build(shift: float, scanner=None):
    """TASK built by the scripted designer, scanned by `scanner` (ShiftedScanner) -> (report,
    whether the twin's bridge stands)."""
    scene = make_scene(*TASK)
    a, b = Bus.pair()
    services = []
    try:
        twin, _ = serve_twin(a, scene, low_level="teleport")
        services += [twin, PlannerService(a, low_level="teleport"), DesignerService(a, scripted=True)]
        # the estimate's holes against the truth's: the shift puts one near a ray
        ctl = Controller(a, scanner=(scanner or ShiftedScanner)(twin, shift), max_steps=12)
        rep = ctl.run()
        with twin.lock:
            return rep, verify(twin.world.read_scene()).success
    finally:
        for s in services:
            if hasattr(s, "close"):
                s.close()
        a.close()
        b.close()


def test_a_build_covers_a_hole_its_estimate_puts_near_a_ray_then_verifies():
    scene = make_scene(*TASK)
    placed = plan(scene)
    assert len(placed) >= 4, "the task needs a pier and a joint"
    from cell.core.scene import skyline_ray_ys
    rays = skyline_ray_ys(*scene.faces)
    # the scripted plan's first joint hole, and the shift that brings its edge 1 mm from a ray
    decks = [p for p in placed if abs(p.theta) < 1e-6 and p.z < DECK_Z + BLOCK_HALF_W]
    end = decks[0].y + scene.blocks[decks[0].index].length / 2
    gap = next(p.y for p in decks[1:]) - scene.blocks[decks[1].index].length / 2 - end
    k = int((rays > end).argmax())
    left, right = end - rays[k - 1], rays[k] - (end + gap)
    shift = float(rays[k - 1] + 0.001 - end) if left < right else float(rays[k] - 0.001 - end - gap)
    plain, _ = _build(0.0)
    assert plain.verified and plain.covers == 0
    shifted, _ = _build(shift)
    assert shifted.verified and shifted.covers >= 1
    assert shifted.moves == plain.moves + shifted.covers


def test_with_nothing_to_cover_it_and_no_better_deck_pose_the_scanned_verdict_stands():
    global TASK
    saved, TASK = TASK, ([0.2, 0.25, 0.25], 0.41)       # a pier and two decks: nothing left over;
    try:                                                 # the hole is the narrowest, 1.5 mm from a ray
        rep, _ = _build(0.0005)
        assert rep.verified and rep.covers == 0 and rep.moves == 3
        assert holes_near_rays(rep.final_scene)           # it was judged near a ray, and left
    finally:
        TASK = saved


def test_a_later_scan_looks_again_at_bridge_blocks_out_of_its_view(monkeypatch):
    """A scan after a placement whose view misses a block on the bridge (kept as last scanned)
    takes one more view centred on it; blocks still in their slots need none."""
    import numpy as np

    from cell.core.messages import CaptureRequest
    from cell.runtime.scanner import Scanner

    class Captured:
        joints, truth = [0.0] * 7, None

    scene = make_scene(*TASK)
    far = scene.blocks[1]
    far.pos = (CLIFF_X, 0.85, far.pos[2])
    shots, estimates = [], []

    def estimate(shots_now, prior):
        s = Scene.from_dict(scene.to_dict())
        out_of_view = len(shots_now) == 1
        s.meta = {"confidence": {str(b.id): 1.0 for b in s.blocks},
                  "blocks": {str(b.id): ({"kept": "marker not in view: as last scanned"}
                                         if out_of_view and b.id in (far.id, 2) else {}) for b in s.blocks}}
        estimates.append(len(shots_now))
        return s

    sc = Scanner(lambda suffix, msg: Captured() if isinstance(msg, CaptureRequest) else None, np.eye(4))
    monkeypatch.setattr(sc, "_shoot", lambda step, k, name, T, prior: shots.append((name, T)) or (name, None, T, 0.0))
    monkeypatch.setattr(sc, "_estimate", estimate)
    sc.scan(1, prior=scene, focus_y=0.40)
    assert [n for n, _ in shots] == ["view at y 0.40", "view at y 0.85"]   # block 2 is in its slot
    assert estimates == [1, 2]


class PartialShiftedScanner(ShiftedScanner):
    """One view after each placement, off by `shift` once the bridge stands; the whole table
    (four views) as it truly is."""

    def scan(self, step, prior=None, focus_y=None, full=False):
        s = super().scan(step, prior, focus_y, full)
        if full:
            with self.twin.lock:
                s = self.twin.world.read_scene()
            s.meta["scan"] = {"views": [0, 1, 2, 3]}
            s.meta["confidence"] = {str(b.id): 1.0 for b in s.blocks}
        elif step:
            s.meta["scan"] = {"views": [0]}
        return s


def test_with_nothing_left_to_place_on_a_partial_scan_the_whole_table_is_judged_before_giving_up():
    from cell.core.scene import skyline_ray_ys
    global TASK
    saved, TASK = TASK, ([0.2, 0.25, 0.25], 0.41)        # a pier and two decks: nothing left over
    try:
        scene = make_scene(*TASK)
        placed = plan(scene)
        decks = sorted((p for p in placed if abs(p.theta) < 1e-6), key=lambda p: p.y)
        end = decks[0].y + scene.blocks[decks[0].index].length / 2
        start = decks[1].y - scene.blocks[decks[1].index].length / 2
        rays = skyline_ray_ys(*scene.faces)
        k = int((rays > end).argmax())
        # the one view's estimate moves the joint's hole over the ray beside it
        shift = float(rays[k] - (end + start) / 2) if rays[k] - start < end - rays[k - 1] else \
            float(rays[k - 1] - (end + start) / 2)
        rep, stands = _build(shift, PartialShiftedScanner)
        assert stands and rep.verified and not rep.nothing_left, rep
        assert len(rep.final_scene.meta["scan"]["views"]) == 4
    finally:
        TASK = saved
