"""A short built-in simulation of a synthetic scene, shared by the simulator tests."""

from tpp.data.sources import log_from_scene
from tpp.data.synthetic import make_scene
from tpp.sim.closed_loop import SimConfig, Simulation


def short_sim(name="highway", seed=0, **config):
    scene = make_scene(name, seed=seed)
    return Simulation.create(log_from_scene(scene), SimConfig(duration=2.0, **config))
