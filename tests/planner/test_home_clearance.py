"""The way home keeps its distance from the blocks: a placed block settles where physics puts
it, a millimetre from where it was planned, and a path planned to graze it hits it."""

from cell.planner.pick_place import HOME_CLEARANCE, PickPlacePlanner

PILLAR = (0, (1.3, 0.6, 0.1), (0.7071068, 0.0, 0.0, 0.7071068))


def _nearest(ck, q) -> float:
    ck.collision(q)
    return min([HOME_CLEARANCE, *(c[8] for b in ck.w.blocks for c in ck.p.getClosestPoints(ck.body, b, HOME_CLEARANCE))])


def test_the_home_path_never_comes_closer_to_a_block_than_its_start_or_the_clearance(simple_scene):
    from ompl import util as ou
    planner = PickPlacePlanner(seed=0)
    try:
        for shift in (0, 17, 5):           # OMPL draws from one process-wide stream: other paths
            for r in [ou.RNG() for _ in range(shift)]:
                r.uniform01()
            plan = planner.plan(simple_scene, PILLAR, q_start=planner.robot.home_q())
            assert plan.ok, plan.detail
            home = next(s for s in plan.segments if s.name == "home").trajectory
            ck = planner.checker
            ck.sync(simple_scene)
            ck.detach()
            ck.set_block_pose(0, *plan.placed)
            floor = _nearest(ck, home.q[0])
            nearest = min(_nearest(ck, q) for q in home.q)
            assert nearest >= floor - 2e-4, (shift, nearest, floor)
    finally:
        planner.robot.world.close()


def _towards_the_table(planner, q, dz):
    T = planner.robot.fk(q)
    T[2, 3] -= dz
    return planner.robot.ik(T, seeds=[q])


def test_keep_clear_refuses_what_comes_nearer_than_the_start_and_allows_moving_away(simple_scene):
    planner = PickPlacePlanner(seed=0)
    try:
        ck = planner.checker
        ck.sync(simple_scene)
        home = planner.robot.home_q()
        start = _towards_the_table(planner, home, 0.2)      # the hand 18 cm from the nearest block
        nearer = _towards_the_table(planner, home, 0.3)     # 9 cm
        assert ck.collision(start) is None and ck.collision(nearer) is None
        ck.keep_clear(start, 0.5)                # more than the hand has there: its distance holds
        assert ck.collision(start) is None       # where it starts stays allowed
        assert ck.collision(home) is None        # and moving away
        assert "within" in (ck.collision(nearer) or "")
        ck.keep_clear(start, HOME_CLEARANCE)     # the planner's clearance: 9 cm is far enough
        assert ck.collision(nearer) is None
        ck.keep_clear(start, 0.5)
        ck.release_clear()
        assert ck.collision(nearer) is None
    finally:
        planner.robot.world.close()
