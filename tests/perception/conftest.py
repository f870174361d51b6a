"""Shared twin fixtures: one full world (seed 3: 7 blocks) and its camera."""
import pytest

from cell.perception import PerceptionConfig
from cell.sim_twin.camera import Noise, TwinCamera
from cell.sim_twin.world import REFERENCE, World
from cell.tasks import task_from_seed


@pytest.fixture(scope="session")
def twin():
    world = World(task_from_seed(3), REFERENCE, full=True, seed=3)
    cam = TwinCamera(world, noise=Noise(), seed=3)
    yield world, cam
    cam.close()
    world.close()


@pytest.fixture
def fast_config():
    cfg = PerceptionConfig()
    cfg.median_frames = 3        # keep the tests short; the bench uses the reference's 10
    return cfg


