"""Fixtures shared across test packages."""
import pytest


@pytest.fixture(scope="module")
def planner():
    """A pick-and-place planner on its own planning world (module-scoped: the world is costly)."""
    from cell.planner.pick_place import PickPlacePlanner
    pl = PickPlacePlanner(seed=0)
    yield pl
    pl.robot.world.close()
