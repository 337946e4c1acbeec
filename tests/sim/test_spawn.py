"""Agents spawned around the ego."""

import numpy as np

from tpp.data.sources import log_from_scene
from tpp.data.synthetic import make_scene
from tpp.sim.closed_loop import SimConfig, Simulation
from tpp.types import State


def test_spawned_agents_stand_on_lanes_near_the_ego_without_overlap():
    from tpp.geometry import boxes_overlap
    from tpp.sim.spawn import spawn_agents

    log = log_from_scene(make_scene("intersection", seed=3))
    step = log.num_steps - 1
    spawned = spawn_agents(log, step, count=4, seed=1)
    extra = spawned.num_tracks - log.num_tracks
    assert 1 <= extra <= 4
    assert spawn_agents(log, step, count=4, seed=1).states.tobytes() == spawned.states.tobytes()
    new = spawned.states[log.num_tracks :, step]
    assert spawned.lane_map.is_drivable(new[:, :2]).all()
    ego = spawned.states[spawned.ego_index, step]
    distance = np.linalg.norm(new[:, :2] - ego[:2], axis=1)
    assert (distance > 8).all() and (distance < 35).all()
    present = spawned.valid[:, step]
    others = spawned.states[present, step]
    extents = spawned.extent[present]
    overlap = boxes_overlap(
        new[:, None, :2],
        new[:, None, 3],
        spawned.extent[log.num_tracks :, None],
        others[None, :, :2],
        others[None, :, 3],
        extents[None],
    )
    assert overlap.sum() == extra  # each overlaps only itself
    simulation = Simulation.create(log, SimConfig(duration=1.0, spawn=4, seed=1))
    assert len(simulation.tracks) == spawned.num_tracks - 1


def test_no_car_is_spawned_in_the_ego_way_too_slow_for_it_to_stop_behind():
    from tpp.sim.spawn import COMFORT_DECEL, EGO_WAY_HALF_WIDTH, MIN_SPACING, spawn_agents

    log = log_from_scene(make_scene("highway", seed=0, num_agents=2))
    step = log.num_steps - 1
    ego = log.states[log.ego_index, step]
    forward = np.array([np.cos(ego[State.YAW]), np.sin(ego[State.YAW])])
    in_the_way = 0
    for seed in range(20):
        spawned = spawn_agents(log, step, count=8, seed=seed)
        new = spawned.states[log.num_tracks :, step]
        offset = new[:, :2] - ego[:2]
        along = offset @ forward
        across = offset @ np.array([-forward[1], forward[0]])
        ahead = (along > 0) & (np.abs(across) < EGO_WAY_HALF_WIDTH)
        in_the_way += ahead.sum()
        closing = np.maximum(ego[State.V] - new[ahead, State.V], 0.0)
        room = 2 * COMFORT_DECEL * (along[ahead] - MIN_SPACING / 2)
        assert (closing**2 <= room + 1e-9).all()
    assert in_the_way > 0
