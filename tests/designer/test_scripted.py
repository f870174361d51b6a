"""The scripted designer's closed loop: every step starts from the scene as it is."""
import numpy as np
import pytest

from cell.core.scene import make_scene, skyline_ray_ys
from cell.designer import scripted
from cell.designer.scripted import MAX_ATTEMPTS, ClosedLoop, in_place

# 7 blocks over a 0.40 m gap: one standing pier, two decks meeting on it, a cover over the joint
LENGTHS = [0.20, 0.20, 0.20, 0.12, 0.14, 0.23, 0.24]
GAP = 0.40


def put(scene, p, dy=0.0, dz=0.0):
    """Leave block p.index where placement p (shifted) puts it, as a settled twin would."""
    b = scene.blocks[p.index]
    b.pos = (p.pos[0], p.y + dy, p.z + dz)
    b.quat = tuple(p.quat)


@pytest.fixture
def scene():
    s = make_scene(LENGTHS, GAP)
    assert scripted.plan(s), "the fixture must have a scripted layout"
    return s


def test_in_place_tolerates_a_settled_block_and_rejects_a_moved_one(scene):
    p = scripted.plan(scene)[0]                       # a standing pier
    put(scene, p, dy=0.01, dz=-0.001)                 # settled, crept a centimetre
    assert in_place(scene.blocks[p.index], p)
    put(scene, p, dy=0.04)
    assert not in_place(scene.blocks[p.index], p)
    b = scene.blocks[p.index]                         # lying flat instead of standing
    put(scene, p)
    b.quat = (0.0, 0.0, 0.0, 1.0)
    assert not in_place(b, p)


def test_carried_out_as_planned_it_issues_the_plan_in_order_then_stops(scene):
    loop = ClosedLoop(scene)
    issued = []
    for _ in range(len(loop.plan) + 2):
        p, note = loop.next(scene)
        if p is None:
            assert note == ""
            break
        assert note == ""
        issued.append(p)
        put(scene, p)
    assert issued == loop.plan


def test_a_placement_that_did_not_take_is_tried_again_then_given_up(scene):
    loop = ClosedLoop(scene)
    first, _ = loop.next(scene)
    for attempt in range(2, MAX_ATTEMPTS + 1):        # the block never moves (failed plans)
        p, note = loop.next(scene)
        assert p == first and f"try {attempt}" in note
    p, note = loop.next(scene)
    assert p is None and "gave up" in note and str(scene.blocks[first.index].id) in note
    assert loop.next(scene) == (None, "")             # said once


def test_a_deck_is_laid_against_its_neighbour_as_it_stands(scene):
    loop = ClosedLoop(scene)
    roles = loop.roles
    p, _ = loop.next(scene)
    while roles[loop.plan.index(p)] != "deck":        # piers as planned
        put(scene, p)
        p, _ = loop.next(scene)
    put(scene, p, dy=0.004)                           # the first deck crept 4 mm along the gap
    nxt, note = loop.next(scene)
    k = loop.plan.index(next(q for q in loop.plan if q.index == nxt.index))
    assert roles[k] == "deck"
    assert "laid against its neighbour" in note
    # the joint is measured from the block as it stands, and its hole kept clear of the rays
    prev = scene.blocks[p.index]
    a = prev.pos[1] + prev.length / 2
    b = nxt.y - scene.blocks[nxt.index].length / 2
    assert loop.gap - 1e-9 <= b - a <= loop.gap + scripted.EXTRAS[-1] + 1e-9
    rays = skyline_ray_ys(*scene.faces)                # never closer to a ray than the plain joint
    plain = min(scripted._ray_clearance(a, a + loop.gap, rays), scripted.RAY_CLEARANCE)
    assert scripted._ray_clearance(a, b, rays) >= plain - 1e-9


def test_a_block_knocked_out_from_under_another_ends_the_design(scene):
    loop = ClosedLoop(scene)
    placed = []
    for _ in range(3):                                # the pier and both decks
        p, _ = loop.next(scene)
        put(scene, p)
        placed.append(p)
    deck = next(p for p in placed if loop.roles[loop.plan.index(p)] == "deck")
    pier = next(p for p in placed if loop.roles[loop.plan.index(p)] == "pier"
                and abs(p.y - deck.y) < scene.blocks[deck.index].length / 2 + 0.03)
    b = scene.blocks[pier.index]
    b.pos = (b.pos[0] + 0.05, b.pos[1], b.pos[2])     # the pier was pushed out under the deck
    p, note = loop.next(scene)
    assert p is None and "out of place under block" in note


def test_no_layout_says_why_once():
    s = make_scene([0.10, 0.10, 0.10], 0.75)
    loop = ClosedLoop(s)
    p, note = loop.next(s)
    assert p is None and note.startswith("no scripted layout")
    assert loop.next(s) == (None, "")


def test_a_deck_that_did_not_take_is_retried_with_a_wider_joint(scene):
    loop = ClosedLoop(scene)
    p, _ = loop.next(scene)
    while loop.roles[loop.plan.index(p)] != "deck":
        put(scene, p)
        p, _ = loop.next(scene)
    put(scene, p)                                     # the first deck, as planned
    second, note = loop.next(scene)                   # the second deck: its transfer fails
    assert note == ""
    again, note = loop.next(scene)
    assert again.index == second.index and "try 2" in note
    prev = scene.blocks[p.index]
    joint = lambda q: (q.y - scene.blocks[q.index].length / 2) - (prev.pos[1] + prev.length / 2)
    assert joint(again) >= loop.gap + scripted.RETRY_WIDEN - 1e-9 and again.y > second.y


@pytest.mark.parametrize("seed", range(12))
def test_joint_holes_fall_between_the_success_tests_rays(seed):
    # headline tasks: the joints the plan leaves open keep clear of the 2 cm rays, never
    # closer than the plain layout's (6 mm joints, 2 cm onto cliff 0) would be
    from cell.core.tasks import HEADLINE, TaskConfig, task_from_seed
    s = task_from_seed(seed, TaskConfig(n_choices=(7,), gap_range=HEADLINE["gap_range"]))
    lay = scripted.layout(s)
    if lay is None or not lay[0]:
        pytest.skip("no layout with joints for this task")
    rays = skyline_ray_ys(*s.faces)

    def clearances(lay):
        decks = [(s.blocks[i].length, y) for i, y in lay[1]]
        return [(ya + la / 2, yb - lb / 2) for (la, ya), (lb, yb) in zip(decks, decks[1:])]
    holes = clearances(lay)
    for a, b in holes:
        assert scripted.JOINT_GAP - 1e-9 <= b - a <= scripted.JOINT_GAP + scripted.MAX_EXTRA_GAP + 1e-9
    aligned = min(scripted._ray_clearance(a, b, rays) for a, b in holes)
    plain = scripted._fit(s, *s.faces, [i for i, _ in lay[0]], [i for i, _ in lay[1]], scripted.JOINT_GAP)
    plain = min(scripted._ray_clearance(a, b, rays) for a, b in clearances(plain))
    assert aligned > 0 and aligned >= min(plain, scripted.RAY_CLEARANCE) - 1e-12


def test_a_ray_in_a_joint_left_by_creep_gets_that_deck_laid_again():
    from cell.core.tasks import HEADLINE, TaskConfig, task_from_seed
    cfg = TaskConfig(n_choices=(7,), gap_range=HEADLINE["gap_range"])
    s = next(t for t in (task_from_seed(i, cfg) for i in range(50))
             if scripted.layout(t) and len(scripted.layout(t)[1]) == 4)       # no spare block: no covers
    loop = ClosedLoop(s)
    assert "cover" not in loop.roles
    for _ in loop.plan:
        p, _ = loop.next(s)
        put(s, p)
    assert loop.next(s) == (None, "")                 # as planned: every hole clears the rays
    rays = skyline_ray_ys(*s.faces)
    decks = [p for p, r in zip(loop.plan, loop.roles) if r == "deck"]
    last, before = decks[-1], decks[-2]
    end = s.blocks[before.index].pos[1] + s.blocks[before.index].length / 2
    ray = rays[np.searchsorted(rays, end + 0.001)]     # the last deck crept until a ray is in its joint
    put(s, last, dy=(ray + 0.002 + s.blocks[last.index].length / 2) - last.y)
    p, note = loop.next(s)
    assert p is not None and p.index == last.index and "laid again" in note
    start = p.y - s.blocks[p.index].length / 2
    assert scripted._ray_clearance(end, start, rays) > 0 and start - end >= scripted.JOINT_GAP - 1e-9


class _Bus:
    """Just what DesignerService touches of cell.runtime.bus.Bus: serve, declare_alive, publish."""

    def __init__(self):
        self.logs = []

    def serve(self, *_):
        pass

    def declare_alive(self, *_):
        pass

    def publish(self, key, msg):
        if key == "log":
            self.logs.append(msg)


def test_the_designer_service_re_designs_from_each_scan_and_logs_the_departures(scene):
    from cell.core.messages import SceneMsg
    from cell.runtime.designer_node import DesignerService
    bus = _Bus()
    service = DesignerService(bus, scripted=True)
    plan = scripted.plan(scene)
    for step in range(len(plan)):
        scene.meta["step"] = step
        ins = service.design(SceneMsg.of(scene, stage="design", source="twin"))
        assert not ins.done and ins.index == plan[step].index and ins.source == "scripted"
        p = next(q for q in plan if q.index == ins.index)
        put(scene, p, dy=0.004 if step == 1 else 0.0)     # the first deck lands 4 mm along the gap
    redesigns = [m.text for m in bus.logs if m.source == "designer"]
    assert redesigns and all(t.startswith("re-design at step") for t in redesigns)
    assert any("laid against its neighbour" in t for t in redesigns)
    scene.meta["step"] = len(plan)
    assert service.design(SceneMsg.of(scene, stage="design", source="twin")).done


def test_the_controller_ends_a_build_when_the_scripted_designer_has_nothing_further():
    """A scripted no-op is final: the controller stops at that step instead of asking again
    until the step limit (the planner and twin are on the bus but never asked to move)."""
    from cell.core.messages import SceneMsg
    from cell.runtime.bus import Bus
    from cell.runtime.controller import Controller
    from cell.runtime.designer_node import DesignerService
    hopeless = make_scene([0.10, 0.10, 0.10], 0.75)
    a, b = Bus.pair()
    try:
        DesignerService(a, scripted=True)
        moves = []
        a.serve("rpc/scan", lambda _: SceneMsg.of(hopeless, stage="scan", source="twin"))
        a.serve("rpc/plan", lambda ins: moves.append(ins))
        for name in ("planner", "twin"):
            a.declare_alive(name)
        rep = Controller(b, max_steps=30).run()
    finally:
        b.close()
        a.close()
    assert rep.fault is None and not rep.verified
    assert rep.steps == 0 and rep.moves == 0 and not moves


def test_the_expert_names_the_first_planned_block_not_in_place_from_any_state(scene):
    """scripted.Expert labels a state with the script's next move; the state need not be one
    the script reached (DAgger-style labels of the learned designer's own states)."""
    plan = scripted.plan(scene)
    ex = scripted.Expert()
    assert ex.label(scene) == plan[0]
    put(scene, plan[0])
    assert ex.label(scene) == plan[1]
    start = scene.blocks[plan[2].index].pos
    put(scene, plan[2])                      # a later block already where it belongs: skipped
    assert ex.label(scene) == plan[1]
    put(scene, plan[0], dy=0.05)             # the pier knocked out of place under a deck in place:
    assert ex.label(scene) is None           # the script would give up here, so no label
    scene.blocks[plan[2].index].pos = start  # the deck back in its slot: the pier is asked for again
    assert ex.label(scene) == plan[0]
    for p in plan:
        put(scene, p)
    assert ex.label(scene) is None           # nothing left to do
    assert len(ex.loops) == 1                # one layout per task, whatever the blocks' poses


def test_a_joint_hole_near_a_ray_with_no_cover_left_has_its_deck_laid_again(scene):
    loop = ClosedLoop(scene)
    rays = skyline_ray_ys(*scene.faces)
    for k in loop.piers + loop.decks:
        put(scene, loop.plan[k])
    first, second = loop.decks[0], loop.decks[1]
    end = loop.plan[first].y + LENGTHS[loop.plan[first].index] / 2
    start = loop.plan[second].y - LENGTHS[loop.plan[second].index] / 2
    clear = scripted._ray_clearance(end, start, rays)
    assert clear >= 0.0025 and loop.relay_near_ray(scene, 0.0025) == (None, "")     # clear: left alone
    # the second deck settled so that its joint's hole comes 1 mm from the ray past it
    ray = rays[np.searchsorted(rays, start)]
    put(scene, loop.plan[second], dy=ray - 0.001 - start)
    near = scripted._ray_clearance(end, scene.blocks[loop.plan[second].index].pos[1]
                                   - LENGTHS[loop.plan[second].index] / 2, rays)
    assert 0 <= near < 0.0025
    p, note = loop.relay_near_ray(scene, 0.0025)
    assert p is not None and p.index == loop.plan[second].index and "laid again" in note
    new = scripted._ray_clearance(end, p.y - LENGTHS[p.index] / 2, rays)
    assert new > near
    assert loop.relay_near_ray(scene, 0.0) == (None, "")     # no margin: a hole that clears is clear
