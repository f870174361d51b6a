"""Fixtures shared across test packages."""
import importlib.util
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "bench"


@pytest.fixture
def bench_script():
    """A research script from bench/ (not a package), imported by name without touching sys.path."""
    def load(name):
        spec = importlib.util.spec_from_file_location(f"bench_{name}", BENCH / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module
    return load


@pytest.fixture(scope="module")
def planner():
    """A pick-and-place planner on its own planning world (module-scoped: the world is costly)."""
    from cell.planner.pick_place import PickPlacePlanner
    pl = PickPlacePlanner(seed=0)
    yield pl
    pl.robot.world.close()
