"""The episode viewer of `tpp view` (`tpp.viz.viewer`, `tpp.eval.view`): its data, the choice and
check of the episodes it replays, the command, and the page itself in a real browser (Debian's
chromium driven by Playwright; skipped without them unless TPP_REQUIRE_BROWSER=1)."""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from tpp.cli import main
from tpp.config import PlannerConfig
from tpp.data.sources import load_episode_log
from tpp.eval.resume import EPISODES_FILE, episode_settings
from tpp.eval.runner import evaluate
from tpp.eval.simulators import EvalConfig
from tpp.eval.view import (
    choose_replays,
    config_from_settings,
    record_differences,
    view_eval,
)
from tpp.maps.lanes import LaneMap
from tpp.registry import make_planner
from tpp.sim.closed_loop import SimConfig, Simulation, rollout
from tpp.types import EgoTree, Plan, ScenarioStage, ScenarioTree
from tpp.viz.viewer import (
    TREE_TOLERANCE,
    ego_tree_data,
    end_states,
    episode_data,
    map_data,
    payload_script,
    scenario_lines,
    thinned,
)
from trees import make_stage

SCENE = "contingency:cut-in?seed=6"
CHROMIUM = "/usr/bin/chromium"
BROWSER_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def test_thinned_keeps_every_stride_th_point_and_the_last() -> None:
    lines = np.arange(22, dtype=float).reshape(1, 11, 2)
    assert thinned(lines, 2)[0, :, 0].tolist() == [0, 4, 8, 12, 16, 20]
    assert thinned(lines[:, :10], 3)[0, :, 0].tolist() == [0, 6, 12, 18]
    assert thinned(lines, 3)[0, :, 0].tolist() == [0, 6, 12, 18, 20]


def one_stage_plan(prob: list[float], agent_states: np.ndarray) -> Plan:
    """A plan with one ego node and one scenario stage of `len(prob)` modes, the agents'
    predicted states `(modes, agents, steps, 4)`."""
    ego = np.zeros((1, 5, 4))
    ego[0, :, 0] = np.arange(5.0)
    tree = EgoTree(root=ego[0, 0], stages=(make_stage(np.zeros(1), ego),), dt=0.1)
    num_agents = agent_states.shape[1]
    scenarios = ScenarioTree(
        stages=(ScenarioStage(len(prob), agent_states[None], np.array([prob])),),
        agent_extent=np.full((num_agents, 2), [4.0, 2.0]),
        agent_kind=np.zeros(num_agents, int),
        agent_ids=tuple(str(i) for i in range(num_agents)),
        is_ego_conditioned=False,
    )
    return Plan("tpp", ego[0], [0], [0], tree, scenarios, None, 0.0, {}, {})


def test_scenario_lines_merge_an_agents_equal_predictions_and_drop_standing_ones() -> None:
    steps = np.arange(1, 5, dtype=float)
    states = np.zeros((2, 3, 4, 4))  # modes, agents, steps, state
    states[:, 0, :, 0] = 10 + steps  # agent 0: the same in both modes
    states[0, 1, :, 0] = 20 + steps  # agent 1: along x in mode 0, along y in mode 1
    states[1, 1, :, 0] = 20
    states[1, 1, :, 1] = steps
    states[:, 2, :, 0] = 30  # agent 2 stands
    lines = scenario_lines(one_stage_plan([0.7, 0.3], states), np.zeros(2), stride=1)
    assert sorted(lines["p"]) == [0.3, 0.7, 1.0]
    by_prob = dict(zip(lines["p"], lines["xs"]))
    assert by_prob[1.0] == [11.0, 12.0, 13.0, 14.0]
    assert by_prob[0.7] == [21.0, 22.0, 23.0, 24.0]
    assert lines["alpha"][lines["p"].index(1.0)] == 1.0


def test_scenario_lines_leave_out_unlikely_branches_and_are_relative_to_the_origin() -> None:
    states = np.zeros((2, 1, 4, 4))
    states[0, 0, :, 0] = np.arange(1, 5.0)
    states[1, 0, :, 1] = np.arange(1, 5.0)
    lines = scenario_lines(one_stage_plan([0.9995, 0.0005], states), np.array([1.0, 0.0]), 1)
    assert lines["p"] == [1.0]  # 0.9995 rounded
    assert lines["xs"] == [[0.0, 1.0, 2.0, 3.0]]


@pytest.fixture(scope="module")
def cut_in_rollout():
    simulation = Simulation.create(
        load_episode_log(SCENE), SimConfig(duration=1.0, keep_plans=True, spawn=0)
    )
    return rollout(simulation, make_planner("tpp", "kinematic", PlannerConfig()))


def hermite(start: np.ndarray, end: np.ndarray, duration: float, s: np.ndarray) -> np.ndarray:
    """`(n, len(s), 2)` the cubic the page draws between `start` and `end` `(n, 4)`."""
    h00, h10 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s
    h01, h11 = -2 * s**3 + 3 * s**2, s**3 - s**2
    return (
        h00[None, :, None] * start[:, None, :2]
        + (h10 * duration)[None, :, None] * start[:, None, 2:]
        + h01[None, :, None] * end[:, None, :2]
        + (h11 * duration)[None, :, None] * end[:, None, 2:]
    )


def test_the_ego_tree_drawn_from_its_end_states_is_the_planned_tree(cut_in_rollout) -> None:
    step, plan = cut_in_rollout.plans[2]
    data = episode_data(cut_in_rollout)["plans"][2]
    assert data["step"] == step
    origin = np.array(data["origin"])
    starts = np.array([data["tree"]["root"]])
    for stage, sent in zip(plan.ego_tree.stages, data["tree"]["stages"]):
        ends = np.array(sent["end"])
        assert sent["parent"] == stage.parent.tolist()
        s = (stage.times - stage.times[0]) / sent["duration"]
        drawn = hermite(starts[sent["parent"]], ends, sent["duration"], s) + origin
        fitted = np.setdiff1d(np.arange(stage.num_nodes), sent["lines"]["nodes"])
        assert len(fitted) > 0
        gap = np.abs(drawn[fitted] - stage.states[fitted, :, :2]).max()
        assert gap <= TREE_TOLERANCE + 0.02  # rounding to 1 cm and 1 cm/s
        starts = ends
    assert np.allclose(
        end_states(plan.ego_tree.root)[:2], origin + data["tree"]["root"][:2], atol=0.01
    )


def test_a_node_the_cubic_misses_comes_with_its_points() -> None:
    times = np.arange(11) * 0.1  # one stage of 1 s
    straight = np.zeros((11, 4))
    straight[:, 0], straight[:, 2] = 10.0 * times, 10.0  # 10 m/s along x: its own cubic
    bent = straight.copy()
    bent[1:-1, 1] += 0.5  # off the cubic between the same ends
    tree = EgoTree(straight[0], (make_stage(np.zeros(2), np.stack([straight, bent])),), 0.1)
    sent = ego_tree_data(replace(one_stage_plan([1.0], np.zeros((1, 0, 1, 4))), ego_tree=tree),
                         np.array([1.0, 2.0]))["stages"][0]  # fmt: skip
    assert sent["lines"]["nodes"] == [1]
    assert sent["end"] == [[9.0, -2.0, 10.0, 0.0], [9.0, -2.0, 10.0, 0.0]]
    assert sent["lines"]["ys"][0] == [-2.0, -1.5, -1.5, -1.5, -1.5, -2.0]  # every 0.2 s


def test_episode_data_has_every_step_and_replan(cut_in_rollout) -> None:
    data = episode_data(cut_in_rollout)
    steps = cut_in_rollout.num_steps + 1
    assert data["steps"] == steps
    assert len(data["ego"]["x"]) == len(data["metrics"]["clearance"]) == steps
    assert [p["step"] for p in data["plans"]] == [s for s, _ in cut_in_rollout.plans]
    assert all(len(xs) == steps for xs in data["agents"]["x"])
    assert data["plans"][0]["cost"].keys() == cut_in_rollout.plans[0][1].cost_terms.keys()


def test_map_data_keeps_what_lies_within_the_bounds() -> None:
    near = np.array([[0.0, 0.0], [50.0, 0.0]])
    far = np.array([[500.0, 0.0], [550.0, 0.0]])
    crossing = np.array([[20.0, -4.0], [24.0, -4.0], [24.0, 4.0], [20.0, 4.0]])
    lane_map = LaneMap.from_centerlines([near, far], 4.0, crosswalks=[crossing])
    data = map_data(lane_map, (-10.0, -10.0, 60.0, 10.0))
    (lane,) = data["lanes"]["xs"]  # the far lane left out
    assert (lane[0], lane[-1]) == (0.0, 50.0)
    assert data["crosswalks"]["xs"] == [[20.0, 24.0, 24.0, 20.0]]
    (outline,) = data["drivable"]["xs"][0][0]  # one polygon, no hole
    assert min(outline) >= -10.0 and max(outline) <= 60.0
    assert map_data(None, (0.0, 0.0, 1.0, 1.0))["drivable"] == {"xs": [], "ys": []}


def test_payload_script_cannot_close_its_script_element() -> None:
    script = payload_script("ep0", {"name": "</script><b>", "x": float("nan")})
    assert "</script>" not in script
    assert script.startswith('tppViewer.receive("ep0",') and "NaN" in script


def test_settings_json_gives_back_the_config() -> None:
    planner = PlannerConfig()
    config = EvalConfig(
        sim=SimConfig(duration=3.0, start_step=None, brake_seconds=(0.5, 2.0)),
        planner=replace(planner, cost=replace(planner.cost, collision=800.0)),
    )
    assert config_from_settings(episode_settings(config)) == (config, ())
    settings = episode_settings(config)
    settings["sim"]["gone"] = 1  # a setting this version lacks
    assert config_from_settings(settings) == (config, ("sim.gone",))


def record(key: str, group: str, collision: bool = False, score: float = 90.0) -> dict:
    source, seed = group.split("/")
    return {
        "key": key, "source": source, "ego": "", "planner": key, "predictor": "cv",
        "seed": int(seed), "sim": "builtin", "has_collision": collision, "score": score,
    }  # fmt: skip


def test_choose_replays_takes_whole_groups_worst_first() -> None:
    records = [
        record("a", "s1/0", score=95.0),
        record("b", "s1/0", score=96.0),
        record("c", "s2/0", score=50.0),
        record("d", "s2/0", score=99.0),
        record("e", "s3/0", collision=True),
        record("f", "s3/0"),
        {**record("g", "s4/0"), "error": "ValueError: boom"},
    ]
    assert [r["key"] for r in choose_replays(records, limit=3)] == ["e", "f"]
    assert [r["key"] for r in choose_replays(records, limit=4)] == ["e", "f", "c", "d"]
    assert len(choose_replays(records, limit=6)) == 6  # all replayable
    assert [r["key"] for r in choose_replays(records, named=("b",))] == ["a", "b"]
    with pytest.raises(ValueError, match="no episode 'zz'"):
        choose_replays(records, named=("zz",))
    with pytest.raises(ValueError, match="boom"):
        choose_replays(records, named=("g",))


def test_record_differences_name_what_a_replay_does_not_reproduce() -> None:
    stored = {"key": "k", "score": 80.0, "plan_ms": [3.0], "plan_ms_p50": 3.0, "breaches": []}
    same = {**stored, "score": 80.0 + 1e-9, "plan_ms": [9.0], "plan_ms_p50": 9.0}
    assert record_differences(stored, same) == ()
    assert record_differences(stored, {**same, "score": 70.0}) == ("score 80 -> 70",)


@pytest.fixture(scope="module")
def small_eval(tmp_path_factory) -> Path:
    """Two planners on one 2 s contingency episode, kinematic predictor."""
    out = tmp_path_factory.mktemp("eval")
    evaluate([SCENE], ["tpp", "ncr"], "kinematic", out, EvalConfig(sim=SimConfig(duration=2.0)))
    return out


def test_view_eval_replays_the_stored_episodes_exactly(small_eval, tmp_path) -> None:
    page = tmp_path / "view.html"
    report = view_eval(small_eval, page)
    assert (report["episodes"], report["replayed"], report["mismatched"]) == (2, 2, 0)
    assert report["files"] == 0 and page.stat().st_size == report["page_bytes"]
    html = page.read_text()
    assert 'tppViewer.receive("ep0"' in html and 'tppViewer.receive("map0"' in html


def test_view_eval_notes_a_replay_that_differs_and_pages_data_beside(small_eval, tmp_path) -> None:
    tampered = tmp_path / "eval"
    shutil.copytree(small_eval, tampered)
    lines = (tampered / EPISODES_FILE).read_text().splitlines()
    first = json.loads(lines[0])
    lines[0] = json.dumps({**first, "progress_m": first["progress_m"] + 1.0})
    (tampered / EPISODES_FILE).write_text("\n".join(lines) + "\n")
    page = tmp_path / "view.html"
    report = view_eval(tampered, page, inline_bytes=0)
    assert report["mismatched"] == 1
    assert report["files"] == 3  # two episodes and their map
    assert sorted(p.name for p in (tmp_path / "view_files").iterdir()) == [
        "ep0.js",
        "ep1.js",
        "map0.js",
    ]
    html = page.read_text()
    assert "1 of 2 replays differ from their stored records" in html
    view_eval(tampered, page)  # all in the page now: the files beside it go
    assert list((tmp_path / "view_files").iterdir()) == []
    assert f"progress_m {first['progress_m'] + 1.0:.4g} -> {first['progress_m']:.4g}" in html


def test_tpp_view_command(small_eval, tmp_path, capsys) -> None:
    page = tmp_path / "v.html"
    assert main(["view", str(small_eval), "--out", str(page), "--device", "cpu"]) == 0
    assert "2 episodes, 2 replayed" in capsys.readouterr().out  # where it runs may change
    assert main(["view", str(small_eval), "--scene", SCENE, "--out", str(page)]) == 2
    assert main(["view", str(small_eval), "--out", str(page), "--duration", "3"]) == 2
    assert main(["view", str(small_eval), "--out", str(page), "--episode", "nope"]) == 2
    errors = [line for line in capsys.readouterr().err.splitlines() if "error" in line]
    assert len(errors) == 3
    assert errors[0].startswith("tpp view: error: give an eval folder")
    assert "settings (sim.duration) apply to --scene" in errors[1]
    assert errors[2] == "tpp view: error: no episode 'nope' in this evaluation"


def test_tpp_view_runs_fresh_episodes(tmp_path, capsys) -> None:
    page = tmp_path / "fresh.html"
    command = ["view", "--scene", SCENE, "--planner", "tpp,ncr", "--predictor", "kinematic"]
    assert main([*command, "--duration", "1", "--out", str(page)]) == 0
    assert "2 episodes, 2 replayed" in capsys.readouterr().out
    assert page.read_text().count('tppViewer.receive("') == 3  # two episodes and their map


def test_episodes_of_other_simulators_are_listed_not_replayed(small_eval, tmp_path) -> None:
    eval_dir = tmp_path / "eval"
    shutil.copytree(small_eval, eval_dir)
    sumo = {**record("ncg", "x.xml/0"), "key": "x.xml||ncg|cv|0|sumo", "sim": "sumo"}
    with open(eval_dir / EPISODES_FILE, "a") as handle:
        handle.write(json.dumps(sumo) + "\n")
    report = view_eval(eval_dir, tmp_path / "v.html")
    assert (report["episodes"], report["replayed"]) == (3, 2)
    assert (
        "replay is supported on the builtin simulator only, not sumo"
        in (tmp_path / "v.html").read_text()
    )


# --- the page in a real browser ------------------------------------------------------------------


@pytest.fixture(scope="module")
def browser():
    """A headless Debian chromium driven by Playwright (skipped without them unless
    TPP_REQUIRE_BROWSER=1)."""
    missing = []
    if not Path(CHROMIUM).exists():
        missing.append(f"{CHROMIUM} (apt-get install chromium)")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        missing.append("the playwright package (pip install playwright)")
    if missing:
        message = "no browser for the viewer test: " + ", ".join(missing)
        if os.environ.get("TPP_REQUIRE_BROWSER") == "1":
            pytest.fail(message + " (TPP_REQUIRE_BROWSER=1)")
        pytest.skip(message)
    profile = tempfile.mkdtemp(prefix="tpp-chromium-")
    with sync_playwright() as playwright:
        context = playwright.chromium.launch_persistent_context(
            profile,
            executable_path=CHROMIUM,
            headless=True,
            args=BROWSER_ARGS,
            viewport={"width": 1300, "height": 1100},
        )
        yield context
        context.close()
    shutil.rmtree(profile, ignore_errors=True)


def open_page(browser, path: Path):
    """The page at `path` once its first episode is drawn, and the errors it raised."""
    page = browser.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda error: errors.append(f"page error: {error}"))
    page.on(
        "console",
        lambda message: (
            errors.append(f"console: {message.text}") if message.type == "error" else None
        ),
    )
    page.goto(path.as_uri())
    try:
        page.wait_for_function(
            "() => window.tppViewer && tppViewer.sides.a && tppViewer.sides.b", timeout=30_000
        )
    except Exception as error:  # Playwright's timeout: say what the page said
        raise AssertionError(f"the page drew no episode: {error}; {errors}") from None
    return page, errors


def source(page, name: str) -> dict:
    """The columns of the page's Bokeh data source `name`."""
    return page.evaluate(
        "(name) => { const d = Bokeh.documents[0].get_model_by_name(name).data;"
        " const out = {}; for (const k of Object.keys(d)) out[k] = Array.from(d[k]); return out; }",
        name,
    )


def model_value(page, name: str, attribute: str):
    return page.evaluate(
        "([name, attribute]) => Bokeh.documents[0].get_model_by_name(name)[attribute]",
        [name, attribute],
    )


def map_pixels(page) -> np.ndarray:
    """The two map panels' pixels, as drawn."""
    from io import BytesIO

    from PIL import Image

    box = page.locator(".bk-Figure").first.bounding_box()
    shot = page.screenshot(
        clip={"x": box["x"], "y": box["y"], "width": 1260, "height": box["height"]}
    )
    return np.asarray(Image.open(BytesIO(shot)).convert("RGB"), dtype=int)


@pytest.mark.parametrize("inline_mb", ["3", "0"], ids=["inline", "files-beside"])
def test_the_page_in_a_browser(browser, small_eval, tmp_path, inline_mb) -> None:
    path = tmp_path / "view.html"
    assert main(["view", str(small_eval), "--out", str(path), "--inline-mb", inline_mb]) == 0
    page, errors = open_page(browser, path)
    page.wait_for_timeout(500)
    ego_start = source(page, "a_ego_src")["x"]
    trees_start = source(page, "a_tree_src")["xs"]
    before = map_pixels(page)

    handle = page.locator(".noUi-handle").first  # the time slider, moved by keyboard
    handle.focus()
    for _ in range(12):
        handle.press("ArrowRight")
    page.wait_for_timeout(500)
    assert model_value(page, "cursor", "value") > 0
    assert source(page, "a_ego_src")["x"][0] > ego_start[0] + 5.0  # the ego drove on
    assert source(page, "a_tree_src")["xs"] != trees_start  # a later replan's tree
    assert len(source(page, "a_trail_src")["x"]) > 1
    after = map_pixels(page)
    assert np.abs(after - before).sum(axis=-1).astype(bool).mean() > 0.01

    page.evaluate("() => { Bokeh.documents[0].get_model_by_name('cursor').value = 0; }")
    play = page.get_by_role("button", name="▶ play / ❚❚ pause")
    play.click()
    page.wait_for_function(
        "() => Bokeh.documents[0].get_model_by_name('cursor').value >= 3", timeout=10_000
    )
    play.click()  # pause
    paused_at = model_value(page, "cursor", "value")
    page.wait_for_timeout(500)
    assert model_value(page, "cursor", "value") == paused_at

    tree_pixels = map_pixels(page)
    page.get_by_text("ego tree", exact=True).click()  # a layer toggle
    page.wait_for_timeout(300)
    assert model_value(page, "a_tree", "visible") is False
    assert np.abs(map_pixels(page) - tree_pixels).sum() > 0
    page.get_by_text("ego tree", exact=True).click()

    first_cell = page.locator(".slick-row").first.locator(".slick-cell").first
    assert first_cell.inner_text() == "ncr"  # equal scores: by key
    header = page.locator(".slick-header-column", has_text="planner")
    header.click()
    header.click()  # descending
    assert first_cell.inner_text() == "tpp"
    header.click()

    first_key = page.evaluate("() => tppViewer.sides.a.info.key")
    page.locator(".slick-row").nth(1).locator(".slick-cell").first.click()  # pick the other episode
    page.wait_for_function(f"() => tppViewer.sides.a.info.key !== {json.dumps(first_key)}")
    assert page.evaluate("() => tppViewer.sides.b.info.key") == first_key  # and compare with it
    readout = model_value(page, "readout", "text")
    costs = model_value(page, "costs", "text")
    assert "speed [m/s]" in readout and "cost terms of the plan in force" in costs
    assert "progress" in costs

    screenshot = tmp_path / "viewer.png"
    page.screenshot(path=str(screenshot), full_page=True)
    assert screenshot.stat().st_size > 10_000
    if os.environ.get("TPP_VIEWER_SCREENSHOT") and inline_mb == "3":
        shutil.copy(screenshot, os.environ["TPP_VIEWER_SCREENSHOT"])
    page.close()
    assert errors == []
