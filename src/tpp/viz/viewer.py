"""The episode viewer of `tpp view`: closed-loop episodes as one self-contained HTML page.

The page is made with Bokeh (`pip install 'tpp[view]'`): a sortable table of every episode, two
map panels (an episode and another planner's drive of the same scene, ego and seed), a time
slider with play / pause, layer toggles, the per-step metrics at the cursor and the cost terms of
the plan in force. Bokeh draws; `viewer.js` (shipped beside this module) moves the data in.

What an episode shows is turned into compact data here (`episode_data`, `map_data`): positions
rounded to 1 cm, predicted lines to 1 dm relative to the ego at the replan and thinned to every
`STRIDE`-th point (the ends kept), each ego-tree node's segment sent as its end state (the page
draws the cubic from its parent's end), a standing agent's track as one state, scenario branches
shown only above `MIN_BRANCH_PROB` and each agent's line kept once where several joint modes
predict the same one (probabilities summed). The data is JavaScript (`tppViewer.receive(id,
{...})`, `NaN` where an agent is absent), written into the page up to a size limit and into files
beside it (`FILE_files/ID.js`, loaded when the episode is picked) above it.
"""

from __future__ import annotations

import json
import math
import os
import re
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from tpp.geometry import circumradius
from tpp.io import atomic_path
from tpp.maps.polyline import project
from tpp.metrics.rollout import clearance, collision_steps, offroad_steps
from tpp.sampler.spline import hermite_basis
from tpp.types import Plan, Rollout, State
from tpp.viz.film import taken_branch
from tpp.viz.plot import MIN_BRANCH_PROB, policy_branches

DIGITS = 2  # positions and lengths rounded to 1 cm
LINE_DIGITS = 1  # predicted lines rounded to 1 dm
STRIDE = 3  # predicted lines keep every STRIDE-th point (and their last)
TREE_STRIDE = 2  # ego-tree segments sent as points keep every TREE_STRIDE-th
STILL = 0.3  # [m] a predicted line shorter than this (end to end) is not drawn
TREE_TOLERANCE = 0.05  # [m] ego-tree segments the end cubic gives this nearly are sent as cubics
AGENT_REACH = 80.0  # [m] agents never this near the ego are left out
MAP_MARGIN = 60.0  # [m] the map is clipped to the ego's drive and this much around it
MAP_TOLERANCE = 0.05  # [m] drivable-area outlines simplified to this
INLINE_BYTES = 3_000_000  # replay data up to this goes into the page, the rest beside it
PAYLOAD_NAME = re.compile(r"(ep|map)\d+\.js")  # the files beside a page
LAYERS = (  # the toggles, in order: (renderer name, label)
    ("tree", "ego tree"),
    ("scenarios", "scenario branches"),
    ("policy", "policy branches"),
    ("taken", "branch taken"),
    ("plan", "most likely plan"),
    ("trail", "ego trail"),
    ("agents", "road users"),
    ("lanes", "lanes"),
    ("crosswalks", "crosswalks"),
    ("route", "route"),
)
TABLE_COLUMNS = (  # (record field, header, number format or "" for text, relative width);
    # those some record has are shown
    ("planner", "planner", "", 60),
    ("predictor", "predictor", "", 70),
    ("scene", "scene", "", 200),
    ("ego", "ego", "", 50),
    ("seed", "seed", "0", 35),
    ("has_collision", "collision", "", 55),
    ("score", "score", "0.0", 50),
    ("collision_rate", "collision %", "0.0", 65),
    ("offroad_rate", "off-road %", "0.0", 65),
    ("progress_m", "progress [m]", "0.0", 70),
    ("min_clearance_m", "min gap [m]", "0.00", 70),
    ("mean_speed", "speed [m/s]", "0.0", 65),
    ("jerk_rms", "jerk rms", "0.0", 55),
    ("plan_ms_p50", "plan p50 [ms]", "0.0", 75),
    ("replay", "replay", "", 80),
)


def rounded(values: np.ndarray, digits: int = DIGITS) -> list:
    """`values` as nested lists rounded to `digits` decimals (NaN stays NaN)."""
    return np.round(np.asarray(values, dtype=float), digits).tolist()


def thinned(lines: np.ndarray, stride: int = STRIDE) -> np.ndarray:
    """`lines` `(..., T, 2)` at every `stride`-th point along T, the last one kept."""
    num_points = lines.shape[-2]
    keep = np.unique(np.r_[np.arange(0, num_points, stride), num_points - 1])
    return lines[..., keep, :]


def line_columns(lines: np.ndarray, digits: int = DIGITS) -> dict[str, list]:
    """Bokeh multi-line columns `xs`, `ys` of `lines` `(N, T, 2)`, rounded to `digits`."""
    lines = np.asarray(lines, dtype=float).reshape(-1, *np.shape(lines)[-2:])
    return {"xs": rounded(lines[..., 0], digits), "ys": rounded(lines[..., 1], digits)}


def end_states(states: np.ndarray) -> np.ndarray:
    """`(..., 4)` `[x, y, vx, vy]` [m, m/s] of packed states `(..., 4)`."""
    speed, yaw = states[..., State.V], states[..., State.YAW]
    return np.stack([states[..., 0], states[..., 1], speed * np.cos(yaw), speed * np.sin(yaw)], -1)


def ego_tree_data(plan: Plan, origin: np.ndarray) -> dict:
    """The plan's ego tree, stage by stage: each node's parent, its `[x, y, vx, vy]` at its end
    relative to `origin` and the stage's duration [s], from which the page draws each node's
    segment as the cubic between its parent's end and its own; a node whose points that cubic
    misses by more than `TREE_TOLERANCE` also has every `TREE_STRIDE`-th of its points (`lines`:
    `nodes`, `xs`, `ys`, relative to `origin`)."""
    tree = plan.ego_tree
    shift = np.r_[origin, 0.0, 0.0]
    starts = end_states(tree.root)[None]  # (1, 4)
    stages = []
    for stage in tree.stages:
        ends = end_states(stage.states[:, -1])  # (n, 4)
        duration = float(stage.times[-1] - stage.times[0])
        missed = (
            cubic_gaps(starts[stage.parent], ends, stage) > TREE_TOLERANCE
            if duration > 0
            else np.ones(stage.num_nodes, dtype=bool)
        )
        nodes = np.flatnonzero(missed)
        stages.append({
            "parent": stage.parent.astype(int).tolist(),
            "duration": round(duration, 3),
            "end": rounded(ends - shift),
            "lines": {"nodes": nodes.tolist(),
                      **line_columns(thinned(stage.states[nodes, :, :2], TREE_STRIDE) - origin,
                                    LINE_DIGITS)},
        })  # fmt: skip
        starts = ends
    return {"root": rounded(end_states(tree.root) - shift), "stages": stages}


def cubic_gaps(starts: np.ndarray, ends: np.ndarray, stage) -> np.ndarray:
    """`(n,)` [m] the farthest each node's points of `stage` lie from the cubic between its
    `starts` and `ends` `(n, 4)` `[x, y, vx, vy]` (its segment's ends)."""
    times = stage.times - stage.times[0]
    basis = hermite_basis(float(times[-1]), times)[0]  # (4, T + 1)
    # rows [p0, v0, p1, v1] of each node's cubic, per coordinate: (n, 4, 2)
    boundary = np.stack([starts, ends], axis=1).reshape(-1, 4, 2)
    fitted = np.einsum("nid,it->ntd", boundary, basis)  # (n, T + 1, 2)
    return np.abs(fitted - stage.states[..., :2]).max(axis=(1, 2), initial=0.0)


def scenario_lines(plan: Plan, origin: np.ndarray, stride: int = STRIDE) -> dict[str, list]:
    """The predicted motion of every agent in each scenario branch along the plan's ego path
    (as `tpp.viz.plot.draw_scenarios` draws it), thinned and relative to `origin`, with `p`, the
    probability of the branch from the root; an agent's line predicted alike by several branches
    is kept once with their probabilities summed; branches below `MIN_BRANCH_PROB` and lines
    shorter than `STILL` (a standing agent: its box shows it) are left out."""
    xs, ys, probs = [], [], []
    path_prob = np.ones(1)
    for k, stage in enumerate(plan.scenario_tree.stages):
        node = plan.stage_nodes[k] if stage.states.shape[0] > 1 else 0
        path_prob = np.repeat(path_prob, stage.branching) * stage.prob[node]
        shown = path_prob >= MIN_BRANCH_PROB
        states = stage.states[node][shown]  # (M', A, T, 4)
        if not shown.any() or states.shape[1] == 0 or states.shape[2] == 0:
            continue
        lines = np.round(thinned(states[..., :2], stride) - origin, LINE_DIGITS)  # (M', A, T', 2)
        num_modes, num_agents = lines.shape[:2]
        by_agent = lines.transpose(1, 0, 2, 3).reshape(num_agents * num_modes, -1)
        agent = np.repeat(np.arange(num_agents), num_modes)
        unique, inverse = np.unique(np.column_stack([agent, by_agent]), axis=0, return_inverse=True)
        summed = np.bincount(inverse.reshape(-1), weights=np.tile(path_prob[shown], num_agents))
        points = unique[:, 1:].reshape(len(unique), -1, 2)
        moving = np.linalg.norm(points[:, -1] - points[:, 0], axis=-1) >= STILL
        xs += points[moving, :, 0].tolist()
        ys += points[moving, :, 1].tolist()
        probs += summed[moving].tolist()
    p = np.round(np.minimum(probs, 1.0), 3)
    return {"xs": xs, "ys": ys, "p": p.tolist(), "alpha": np.round(0.15 + 0.85 * p, 2).tolist()}


def leaf_probabilities(plan: Plan) -> list[float]:
    """The probabilities of the scenario leaves along the plan's ego path, most likely first."""
    path_prob = np.ones(1)
    for k, stage in enumerate(plan.scenario_tree.stages):
        node = plan.stage_nodes[k] if stage.states.shape[0] > 1 else 0
        path_prob = np.repeat(path_prob, stage.branching) * stage.prob[node]
    return np.round(np.sort(path_prob)[::-1], 3).tolist()


def policy_nodes(plan: Plan) -> list[list[int]]:
    """The ego nodes of the policy's branches per stage (`policy_branches`); none for a plan
    without a policy, whose choice is its most likely plan."""
    if plan.policy is None or plan.ego_tree.num_stages < 2:
        return []
    return [nodes.astype(int).tolist() for nodes in policy_branches(plan)]


def taken_nodes(plan: Plan, rollout: Rollout, step: int) -> list[int]:
    """The ego node per stage of the policy's branch nearest the path the ego then drove
    (`taken_branch`); none for a plan without a policy."""
    if plan.policy is None or plan.ego_tree.num_stages < 2:
        return []
    return [int(node) for node in taken_branch(plan, rollout.ego[step:, :2], rollout.dt)]


def plan_data(plan: Plan, rollout: Rollout, step: int) -> dict:
    """What the viewer draws and lists of the replan at `step`: the ego tree, scenario branches,
    policy and taken branch (node indices into the tree) relative to `origin` (the ego there)."""
    origin = np.round(plan.ego_tree.root[:2], DIGITS)
    trajectory = plan.trajectory[:, :2]
    return {
        "step": int(step),
        "origin": origin.tolist(),
        "tree": ego_tree_data(plan, origin),
        "scenarios": scenario_lines(plan, origin),
        "policy": policy_nodes(plan),
        "taken": taken_nodes(plan, rollout, step),
        "plan": {"x": rounded(trajectory[:, 0]), "y": rounded(trajectory[:, 1])},
        "cost": {name: round(float(value), 3) for name, value in plan.cost_terms.items()},
        "value": round(float(plan.value), 3),
        "leaves": leaf_probabilities(plan),
        "ms": round(float(plan.timing_ms.get("total", math.nan)), 2),
    }


def near_agents(rollout: Rollout, reach: float = AGENT_REACH) -> np.ndarray:
    """`(num_agents,)` bool: the agent is present and within `reach` [m] of the ego at some step."""
    if rollout.agents.shape[0] == 0:
        return np.zeros(0, dtype=bool)
    gap = np.linalg.norm(rollout.agents[..., :2] - rollout.ego[None, :, :2], axis=-1)
    return (rollout.agent_valid & (gap <= reach + circumradius(rollout.agent_extent)[:, None])).any(
        axis=1
    )


def agent_tracks(agents: np.ndarray, extent: np.ndarray) -> dict[str, list]:
    """`x`, `y`, `yaw` per agent over the steps of `agents` `(A, T + 1, 4)` (NaN where absent),
    one value for an agent standing all along (present throughout and not moving by 1 cm or
    0.001 rad), and `extent` `(A, 2)` [m]."""
    x, y, yaw = (
        np.round(agents[..., State.X], DIGITS),
        np.round(agents[..., State.Y], DIGITS),
        np.round(agents[..., State.YAW], 3),
    )
    standing = np.all(
        [np.isfinite(v).all(axis=1) & (v == v[:, :1]).all(axis=1) for v in (x, y, yaw)], axis=0
    )

    def tracks(values: np.ndarray) -> list:
        return [row[:1] if still else row for row, still in zip(values.tolist(), standing)]

    return {"x": tracks(x), "y": tracks(y), "yaw": tracks(yaw), "extent": rounded(extent)}


def step_progress(rollout: Rollout) -> np.ndarray:
    """`(num_steps + 1,)` [m] progress along the route from the start to each step (distance
    driven without a route)."""
    xy = rollout.ego[:, :2]
    if rollout.route is None:
        return np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))]
    s, _, _ = project(xy, rollout.route)
    return s - s[0]


def episode_data(rollout: Rollout) -> dict:
    """One episode as the viewer replays it: the ego and the agents near it at every step, the
    per-step metrics and every kept replan (`Rollout.plans`)."""
    ego = rollout.ego
    keep = near_agents(rollout)
    agents = np.where(rollout.agent_valid[keep][..., None], rollout.agents[keep], np.nan)
    accel = np.r_[rollout.ego_accel, rollout.ego_accel[-1:] if len(rollout.ego_accel) else 0.0]
    return {
        "dt": float(rollout.dt),
        "steps": int(rollout.num_steps + 1),
        "planner": rollout.planner,
        "ego": {
            "x": rounded(ego[:, State.X]),
            "y": rounded(ego[:, State.Y]),
            "yaw": rounded(ego[:, State.YAW], 3),
            "v": rounded(ego[:, State.V]),
            "a": rounded(accel),
            "extent": rounded(rollout.ego_extent),
        },
        "agents": agent_tracks(agents, rollout.agent_extent[keep]),
        "metrics": {
            "clearance": rounded(clearance(rollout)),
            "collision": collision_steps(rollout).astype(int).tolist(),
            "offroad": offroad_steps(rollout).astype(int).tolist(),
            "progress": rounded(step_progress(rollout), 1),
        },
        "route": None if rollout.route is None else line_columns(rollout.route[None]),
        "plans": [plan_data(plan, rollout, step) for step, plan in rollout.plans],
    }


def drive_bounds(rollout: Rollout, margin: float = MAP_MARGIN) -> tuple[float, ...]:
    """`(xmin, ymin, xmax, ymax)` [m] of the ego's drive, `margin` around it."""
    xy = rollout.ego[:, :2]
    low, high = xy.min(axis=0) - margin, xy.max(axis=0) + margin
    return (float(low[0]), float(low[1]), float(high[0]), float(high[1]))


def map_data(lane_map, bounds: tuple[float, ...]) -> dict:
    """The drivable area (Bokeh multi-polygon columns, holes kept), the lane centrelines and the
    crosswalks of `lane_map` within `bounds` `(xmin, ymin, xmax, ymax)` [m]; empty without a
    map."""
    empty = {name: {"xs": [], "ys": []} for name in ("drivable", "lanes", "crosswalks")}
    if lane_map is None:
        return empty
    import shapely

    area = shapely.clip_by_rect(lane_map.drivable, *bounds).simplify(MAP_TOLERANCE)
    polygons = [p for p in shapely.get_parts(area) if isinstance(p, shapely.Polygon) and p.area]
    drivable_xs, drivable_ys = [], []
    for polygon in polygons:
        rings = [np.asarray(polygon.exterior.coords)]
        rings += [np.asarray(ring.coords) for ring in polygon.interiors]
        drivable_xs.append([[rounded(ring[:, 0]) for ring in rings]])
        drivable_ys.append([[rounded(ring[:, 1]) for ring in rings]])
    low, high = np.array(bounds[:2]), np.array(bounds[2:])
    lanes = [
        line for line in lane_map.centerlines if ((line >= low) & (line <= high)).all(axis=1).any()
    ]
    crosswalks = [
        outline for outline in lane_map.crosswalks
        if ((outline >= low) & (outline <= high)).all(axis=1).any()
    ]  # fmt: skip
    return {
        "drivable": {"xs": drivable_xs, "ys": drivable_ys},
        "lanes": {"xs": [rounded(line[:, 0]) for line in lanes],
                  "ys": [rounded(line[:, 1]) for line in lanes]},
        "crosswalks": {"xs": [rounded(c[:, 0]) for c in crosswalks],
                       "ys": [rounded(c[:, 1]) for c in crosswalks]},
    }  # fmt: skip


@dataclass(frozen=True)
class ViewerEpisode:
    """One replayed episode of the page: its id (`ep0`, ...), the table row it belongs to, the
    comparison group (same scene, ego and seed), its map's id, its data (`episode_data`) and
    the differences between its replayed and stored records (empty when they agree)."""

    id: str
    key: str
    planner: str
    group: str
    map_id: str
    data: dict
    mismatch: tuple[str, ...] = ()


@dataclass(frozen=True)
class ViewerPage:
    """What `write_viewer` writes: a title, the table rows (dicts of `TABLE_COLUMNS` fields plus
    `key`, `ep`, the id of its replay or "", and `note`, why it was not replayed), the replayed
    episodes, their maps by id, notes shown above the table and how to replay a row that was
    not (`replay_hint`, with `{key}`)."""

    title: str
    rows: list[dict]
    episodes: list[ViewerEpisode]
    maps: dict[str, dict]
    notes: list[str] = field(default_factory=list)
    replay_hint: str = ""


def payload_script(item_id: str, data: dict) -> str:
    """JavaScript that hands `data` to the page under `item_id`."""
    return f"tppViewer.receive({json.dumps(item_id)},{_script_json(data)});\n"


def _script_json(data: object) -> str:
    """`data` as a JavaScript literal safe inside a `<script>` element (NaN allowed)."""
    return json.dumps(data, separators=(",", ":"), allow_nan=True).replace("</", "<\\/")


def table_columns(rows: list[dict]) -> list[tuple[str, str, str, int]]:
    """The `TABLE_COLUMNS` some row has."""
    present = {name for row in rows for name in row}
    return [column for column in TABLE_COLUMNS if column[0] in present]


def table_data(rows: list[dict]) -> dict[str, list]:
    """The table's columns: every `TABLE_COLUMNS` field present (NaN where a row lacks a number,
    "" a text), `key`, `ep` and `note`."""
    data: dict[str, list] = {}
    for name, _, number_format, _ in table_columns(rows):
        blank = math.nan if number_format else ""
        values = [row.get(name, blank) for row in rows]
        if name == "has_collision":
            values = ["yes" if value else "no" for value in values]
        data[name] = [blank if value is None else value for value in values]
    for name in ("key", "ep", "note"):
        data[name] = [row.get(name, "") for row in rows]
    return data


def write_viewer(page: ViewerPage, path: str | Path, inline_bytes: int = INLINE_BYTES) -> dict:
    """Write the viewer page of `page` at `path` (`.html`); replay data beyond `inline_bytes`
    goes into `PATH_files/` beside it. Returns `{"page_bytes", "files_bytes", "files"}`."""
    try:
        from bokeh.embed import file_html
        from bokeh.resources import INLINE
    except ImportError as error:
        raise ImportError("tpp view needs Bokeh: pip install 'tpp[view]'") from error
    path = Path(path)
    files_dir = path.with_name(path.stem + "_files")
    scripts = [(map_id, payload_script(map_id, data)) for map_id, data in page.maps.items()]
    scripts += [(episode.id, payload_script(episode.id, episode.data)) for episode in page.episodes]
    inline, beside, total = [], [], 0
    for item_id, script in scripts:
        total += len(script)
        (inline if total <= inline_bytes else beside).append((item_id, script))
    manifest = {
        "files": files_dir.name,
        "title": page.title,
        "hint": page.replay_hint,
        "notes": page.notes,
        "episodes": {
            e.id: {
                "key": e.key,
                "planner": e.planner,
                "group": e.group,
                "map": e.map_id,
                "mismatch": list(e.mismatch),
            }
            for e in page.episodes
        },
        "layers": [name for name, _ in LAYERS],
    }
    assets = resources.files("tpp.viz")
    head = (
        f"<style>{assets.joinpath('viewer.css').read_text()}</style>\n"
        f"<script>{assets.joinpath('viewer.js').read_text()}</script>\n"
        f"<script>tppViewer.setup({_script_json(manifest)});\n"
        + "".join(script for _, script in inline)
        + "</script>\n"
    )
    template = "{% block postamble %}{{ viewer_head | safe }}{% endblock %}\n"
    html = file_html(
        _layout(page),
        INLINE,
        page.title,
        template=template,
        template_variables={"viewer_head": head},
    )
    written = {f"{item_id}.js" for item_id, _ in beside}
    if files_dir.is_dir():  # a previous page's data, not this one's
        for stale in files_dir.glob("*.js"):
            if stale.name not in written and PAYLOAD_NAME.fullmatch(stale.name):
                stale.unlink()
    for item_id, script in beside:
        files_dir.mkdir(exist_ok=True)
        _write_text(files_dir / f"{item_id}.js", script)
    _write_text(path, html)
    files_bytes = sum(len(script.encode()) for _, script in beside)
    return {"page_bytes": len(html.encode()), "files_bytes": files_bytes, "files": len(beside)}


def _write_text(path: Path, text: str) -> None:
    """`text` written atomically at `path`, readable by all (a page to share)."""
    with atomic_path(path) as tmp:
        Path(tmp).write_text(text)
        os.chmod(tmp, 0o644)


def _layout(page: ViewerPage):
    """The page's Bokeh models: notes, the episode table, the two map panels, the controls, the
    strips of speed and clearance and the readout of the cursor."""
    from bokeh.document import Document
    from bokeh.layouts import column, row
    from bokeh.models import (
        Button,
        CheckboxGroup,
        ColumnDataSource,
        CustomJS,
        DataTable,
        Div,
        InlineStyleSheet,
        NumberFormatter,
        Range1d,
        Select,
        Slider,
        Span,
        StringFormatter,
        TableColumn,
        Toggle,
    )
    from bokeh.plotting import figure

    call = lambda code: CustomJS(code=f"window.tppViewer.{code}")  # noqa: E731
    table_source = ColumnDataSource(table_data(page.rows), name="table_source")
    columns = [
        TableColumn(
            field=name,
            title=title,
            width=width,
            formatter=NumberFormatter(format=fmt, nan_format="–") if fmt else StringFormatter(),
        )
        for name, title, fmt, width in table_columns(page.rows)
    ]
    table = DataTable(
        source=table_source,
        columns=columns,
        name="table",
        sortable=True,
        selectable=True,
        index_position=None,
        width=1260,
        height=min(260, 28 + 25 * max(len(page.rows), 1)),
        autosize_mode="force_fit",
        reorderable=False,
    )
    table_source.selected.js_on_change("indices", call("pick(cb_obj.indices)"))
    x_range, y_range = Range1d(-30, 30, name="x_range"), Range1d(-20, 20, name="y_range")
    panels = [_map_panel(side, x_range, y_range, figure, ColumnDataSource) for side in "ab"]
    slider = Slider(start=0, end=1, value=0, step=1, title="step", name="cursor", width=600)
    slider.js_on_change("value", call("seek(cb_obj.value)"))
    play = Toggle(label="▶ play / ❚❚ pause", name="play", width=150)
    play.js_on_change("active", call("play(cb_obj.active)"))
    back = Button(label="◀ step", name="back", width=70)
    back.js_on_event("button_click", call("nudge(-1)"))
    forward = Button(label="step ▶", name="forward", width=70)
    forward.js_on_event("button_click", call("nudge(1)"))
    layers = CheckboxGroup(
        labels=[label for _, label in LAYERS],
        active=list(range(len(LAYERS))),
        inline=True,
        name="layers",
    )
    layers.js_on_change("active", call("layers(cb_obj.active)"))
    follow = CheckboxGroup(labels=["follow the ego"], active=[0], name="follow", inline=True)
    follow.js_on_change("active", call("seek()"))
    compare = Select(
        title="compare with", options=["none"], value="none", name="compare", width=260
    )
    compare.js_on_change("value", call("compare(cb_obj.value)"))
    strips = [_strip(name, label, figure, Span, ColumnDataSource) for name, label in
              (("speed", "speed [m/s]"), ("clearance", "gap to nearest [m]"))]  # fmt: skip
    style = [InlineStyleSheet(css=resources.files("tpp.viz").joinpath("viewer.css").read_text())]
    notes = Div(text="", name="notes", width=1260, stylesheets=style)
    status = Div(text="Pick an episode in the table.", name="status", width=1260, stylesheets=style)
    readout = Div(text="", name="readout", width=625, stylesheets=style)
    costs = Div(text="", name="costs", width=625, stylesheets=style)
    layout = column(
        Div(text=f"<h2>{_escape(page.title)}</h2>", width=1260),
        notes,
        table,
        status,
        row(slider, back, play, forward, compare),
        row(layers, follow),
        row(*panels),
        row(readout, costs),
        row(*strips),
    )
    document = Document()
    document.add_root(layout)
    document.js_on_event(
        "document_ready",
        CustomJS(args={"slider": slider}, code="window.tppViewer.init(slider.document)"),
    )
    return document


def _map_panel(side: str, x_range, y_range, figure, ColumnDataSource):
    """One map panel: every layer a renderer named `SIDE_LAYER` with its source `SIDE_LAYER_src`."""
    from bokeh.models import HoverTool

    panel = figure(
        width=625,
        height=440,
        x_range=x_range,
        y_range=y_range,
        match_aspect=True,
        tools="pan,wheel_zoom,box_zoom,reset,save",
        active_scroll="wheel_zoom",
        name=f"{side}_map",
        title=" ",
        x_axis_label="x [m]",
        y_axis_label="y [m]",
        output_backend="canvas",
    )
    panel.grid.grid_line_alpha = 0.3

    def source(layer: str, **columns) -> object:
        return ColumnDataSource(columns, name=f"{side}_{layer}_src")

    lines = {"xs": [], "ys": []}
    panel.multi_polygons(
        source=source("drivable", **lines), fill_color="#ebebeb", line_color=None,
        name=f"{side}_drivable",
    )  # fmt: skip
    panel.patches(
        source=source("crosswalks", **lines), fill_color=None, line_color="#999999",
        line_width=0.6, hatch_pattern="/", hatch_color="#aaaaaa", hatch_alpha=0.6,
        hatch_scale=6, name=f"{side}_crosswalks",
    )  # fmt: skip
    panel.multi_line(
        source=source("lanes", **lines), line_color="#bfbfbf", line_dash="dashed",
        line_width=0.8, name=f"{side}_lanes",
    )  # fmt: skip
    panel.multi_line(
        source=source("route", **lines), line_color="purple", line_alpha=0.35, line_width=1.2,
        name=f"{side}_route",
    )  # fmt: skip
    panel.multi_line(
        source=source("tree", **lines), line_color="#8c8c8c", line_alpha=0.5, line_width=0.6,
        name=f"{side}_tree",
    )  # fmt: skip
    scenarios = panel.multi_line(
        source=source("scenarios", **lines, p=[], alpha=[]), line_color="green",
        line_alpha="alpha", line_width=1.4, name=f"{side}_scenarios",
    )  # fmt: skip
    panel.multi_line(
        source=source("taken", **lines), line_color="orange", line_alpha=0.45, line_width=6,
        name=f"{side}_taken",
    )  # fmt: skip
    panel.multi_line(
        source=source("policy", **lines), line_color="darkorange", line_dash="dashed",
        line_width=2, name=f"{side}_policy",
    )  # fmt: skip
    panel.line(
        "x", "y", source=source("plan", x=[], y=[]), line_color="red", line_width=2.4,
        name=f"{side}_plan",
    )  # fmt: skip
    panel.line(
        "x", "y", source=source("trail", x=[], y=[]), line_color="red", line_alpha=0.5,
        name=f"{side}_trail",
    )  # fmt: skip
    panel.rect(
        "x", "y", "length", "width", angle="yaw", source=source(
            "agents", x=[], y=[], length=[], width=[], yaw=[]),
        fill_color="#1f77b4", fill_alpha=0.8, line_color="#12476c", name=f"{side}_agents",
    )  # fmt: skip
    panel.rect(
        "x", "y", "length", "width", angle="yaw", source=source(
            "ego", x=[], y=[], length=[], width=[], yaw=[], color=[]),
        fill_color="color", line_color="black", name=f"{side}_ego",
    )  # fmt: skip
    panel.add_tools(
        HoverTool(renderers=[scenarios], tooltips=[("branch probability", "@p{0.000}")])
    )
    return panel


def _strip(name: str, label: str, figure, Span, ColumnDataSource):
    """A strip over time with a line per panel and the cursor."""
    from bokeh.models import Range1d

    strip = figure(
        width=625, height=170, name=f"{name}_strip", x_axis_label="time [s]", y_axis_label=label,
        tools="xpan,xwheel_zoom,reset", x_range=Range1d(0, 1, name=f"{name}_x"),
        y_range=Range1d(0, 1, name=f"{name}_y"),
    )  # fmt: skip
    for side, color in (("a", "red"), ("b", "purple")):
        strip.line(
            "t", "v", source=ColumnDataSource({"t": [], "v": []}, name=f"{side}_{name}_src"),
            line_color=color, line_width=1.6, legend_label=f"panel {side.upper()}",
        )  # fmt: skip
    strip.legend.location = "bottom_left"
    strip.legend.label_text_font_size = "8pt"
    strip.add_layout(
        Span(location=0, dimension="height", line_color="black", name=f"{name}_cursor")
    )
    return strip


def _escape(text: str) -> str:
    return text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
