"""Simulations shared by the simulator tests: a short run of a synthetic scene, and a log of
cars driving one lane at constant speeds."""

import numpy as np

from tpp.data.sources import log_from_scene
from tpp.data.synthetic import make_scene
from tpp.sim.closed_loop import SimConfig, Simulation
from tpp.types import AgentType, Rollout, SceneLog, State

CAR_LENGTH = 4.5  # [m] every car's of `lane_log`


def short_sim(name="highway", seed=0, **config):
    scene = make_scene(name, seed=seed)
    return Simulation.create(log_from_scene(scene), SimConfig(duration=2.0, **config))


def lane_log(ego: np.ndarray, cars, lane_map, num_steps: int, dt: float, **fields) -> SceneLog:
    """A log of `num_steps` steps of `dt` [s]: the ego's states `ego` `(num_steps, 4)` and one car
    per `(x, speed)` of `cars` driving along +x at y = 0 at its speed, on `lane_map`; `fields`
    go to `SceneLog` (traffic lights, a name)."""
    t = np.arange(num_steps) * dt
    states = np.zeros((1 + len(cars), num_steps, 4))
    states[0] = ego
    for i, (x, speed) in enumerate(cars, start=1):
        states[i, :, State.X] = x + speed * t
        states[i, :, State.V] = speed
    return SceneLog(
        states=states,
        valid=np.ones(states.shape[:2], bool),
        extent=np.tile([CAR_LENGTH, 2.0], (len(states), 1)),
        kind=np.full(len(states), int(AgentType.VEHICLE)),
        ids=tuple(f"car{i}" for i in range(len(states))),
        ego_index=0,
        lane_map=lane_map,
        dt=dt,
        **fields,
    )


def lone_ego_rollout(ego: np.ndarray, lane_map, dt: float, traffic_lights=None) -> Rollout:
    """A rollout of the ego's states `ego` `(num_steps, 4)` alone on `lane_map` (no other road
    user, no plans), its acceleration the speed's difference, for the metrics' tests."""
    steps = len(ego)
    return Rollout(
        ego=ego,
        ego_extent=np.array([4.0, 2.0]),
        ego_accel=np.diff(ego[:, State.V]) / dt,
        ego_yaw_rate=np.zeros(steps - 1),
        agents=np.zeros((0, steps, 4)),
        agent_valid=np.zeros((0, steps), bool),
        agent_extent=np.zeros((0, 2)),
        agent_kind=np.zeros(0, int),
        dt=dt,
        lane_map=lane_map,
        route=None,
        plan_ms=np.zeros(0),
        traffic_lights=traffic_lights,
    )
