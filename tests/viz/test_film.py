"""The side-by-side film of closed-loop episodes (`tpp.viz.film`)."""

from dataclasses import dataclass, replace

import numpy as np
import pytest
from PIL import Image

from tpp.config import PlannerConfig
from tpp.data.sources import load_episode_log
from tpp.geometry import box_corners
from tpp.registry import make_planner
from tpp.sim.closed_loop import SimConfig, Simulation, rollout
from tpp.types import State
from tpp.viz.film import (
    FRAME_PX,
    draw_frame,
    episode_events,
    film_figure,
    plan_points,
    save_side_by_side,
    taken_branch,
)
from tpp.viz.plot import policy_branches, pyplot

SCENE = "contingency:cut-in?seed=6"
PLANNERS = ("tpp", "ncr", "ncg")


@pytest.fixture(scope="module")
def results():
    """Each planner's 1 s episode of the same scene, plans kept."""
    out = {}
    for name in PLANNERS:
        simulation = Simulation.create(
            load_episode_log(SCENE), SimConfig(duration=1.0, keep_plans=True, spawn=0)
        )
        out[name] = rollout(simulation, make_planner(name, "kinematic", PlannerConfig()))
    return out


@pytest.fixture()
def film(results):
    film = film_figure(results)
    yield film
    pyplot().close(film.fig)


def test_the_film_is_written_frame_by_frame_at_its_size(results, tmp_path):
    path = tmp_path / "film.gif"
    assert save_side_by_side(results, str(path), every=2) == 6  # steps 0, 2, ..., 10
    with Image.open(path) as gif:
        assert gif.n_frames == 6 and gif.size == FRAME_PX


def test_one_panel_per_planner_titled_with_a_legend_and_units(film):
    assert len(film.maps) == 3 and len(film.strips) == 3
    titles = [ax.get_title(loc="left") for ax in film.maps]
    assert [title.split(":")[0] for title in titles] == ["TPP", "NCR", "NCG"]
    assert all(ax.get_xlabel() == "x [m]" and ax.get_ylabel() == "y [m]" for ax in film.maps)
    labels = {text.get_text() for legend in film.fig.legends for text in legend.get_texts()}
    assert {"ego tree", "predicted agents", "policy branches", "policy branch taken"} <= labels
    assert [ax.get_ylabel() for ax in film.strips] == ["speed [m/s]", "clearance [m]", "plan cost"]


def test_the_camera_holds_the_ego_and_its_tree_at_every_frame(film, results):
    artists = []
    for frame, t in enumerate(film.steps):
        for artist in artists:
            artist.remove()
        artists = draw_frame(film, frame)
        assert film.cursors[0].get_xdata()[0] == pytest.approx(t * 0.1)
        for ax, result in zip(film.maps, results.values()):
            plan = [plan for step, plan in result.plans if step <= t][-1]
            ego = result.ego[t]
            points = np.concatenate(
                [box_corners(ego[:2], ego[State.YAW], result.ego_extent), plan_points(plan)]
            )
            (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
            assert (points[:, 0] > x0).all() and (points[:, 0] < x1).all()
            assert (points[:, 1] > y0).all() and (points[:, 1] < y1).all()
    # framed on the horizon, not the whole map: a view no wider than the tree's reach needs
    assert film.half[0] < 100.0


def test_hard_brakes_and_collisions_are_marked(results):
    tpp = results["tpp"]
    accel = tpp.ego_accel.copy()
    accel[3:5] = -5.0
    agents = tpp.agents.copy()
    agents[0, 7:] = tpp.ego[7:]  # a road user on top of the ego from step 7
    valid = tpp.agent_valid.copy()
    valid[0] = True
    braking = replace(tpp, ego_accel=accel, agents=agents, agent_valid=valid)
    events = episode_events(braking)
    assert events.hard_brakes == pytest.approx([0.3]) and events.collision == pytest.approx(0.7)
    assert episode_events(replace(tpp, ego_accel=np.zeros_like(accel))).hard_brakes.size == 0
    film = film_figure({"tpp": braking})
    try:
        title = film.maps[0].get_title(loc="left")
        assert "hard brake (< -3 m/s²) at 0.3 s" in title and "collision at 0.7 s" in title
        marked = [line for line in film.strips[0].get_lines() if line.get_marker() in ("v", "X")]
        assert sorted(line.get_marker() for line in marked) == ["X", "v"]
    finally:
        pyplot().close(film.fig)


@dataclass(frozen=True)
class TwoWayPolicy:
    choice: list


def test_the_branch_taken_is_the_one_driven(results):
    plan = results["tpp"].plans[0][1]
    tree = plan.ego_tree
    first = plan.stage_nodes[0]
    children = np.flatnonzero(tree.stages[1].parent == first)[:2]
    choice = np.full((tree.stages[0].num_nodes, plan.scenario_tree.stages[0].num_modes), 0)
    choice[first] = children[0]
    choice[first, 1] = children[1]  # the second scenario branch gets the other child
    plan = replace(plan, stage_nodes=[first, int(children[0])], policy=TwoWayPolicy([choice]))
    assert [list(nodes) for nodes in policy_branches(plan)] == [[first], sorted(children)]
    for child in children:
        driven = tree.path_states([first, int(child)])[:, :2]
        assert taken_branch(plan, driven, tree.dt) == [first, child]
        assert taken_branch(plan, driven[:5], tree.dt)[0] == first  # only the start seen


def test_one_planner_gives_one_panel(results):
    film = film_figure({"tpp": results["tpp"]})
    try:
        assert len(film.maps) == 1 and film.maps[0].get_title(loc="left").startswith("TPP")
    finally:
        pyplot().close(film.fig)
