"""Pictures of a planning call: map, agents, ego tree, scenario branches and the chosen policy.

The `draw_*` helpers each add a few collections to an axis and return the artists they added, so
that an animation can remove them again (`tpp.viz.film`)."""

from __future__ import annotations

import numpy as np

from tpp.geometry import box_corners
from tpp.io import atomic_path
from tpp.types import Plan, Scene, State

MIN_BRANCH_PROB = 1e-3  # scenario branches less likely than this are not drawn
EGO_COLOR = "tab:red"
AGENT_COLOR = "tab:blue"
TREE_COLOR = "0.55"
SCENARIO_COLOR = "tab:green"
POLICY_COLOR = "tab:orange"


def pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def draw_map(ax, lane_map) -> None:
    """The drivable area (grey), crosswalks (hatched) and lane centrelines (dashed), as a
    collection each (fast on big maps)."""
    if lane_map is None:
        return
    import shapely
    from matplotlib.collections import LineCollection, PatchCollection
    from matplotlib.patches import PathPatch, Polygon
    from matplotlib.path import Path

    patches = []
    for polygon in shapely.get_parts(lane_map.drivable):
        if not isinstance(polygon, shapely.Polygon) or polygon.is_empty:
            continue
        rings = [np.asarray(polygon.exterior.coords)] + [
            np.asarray(r.coords) for r in polygon.interiors
        ]
        codes = [
            np.r_[Path.MOVETO, np.full(len(r) - 2, Path.LINETO), Path.CLOSEPOLY] for r in rings
        ]
        patches.append(PathPatch(Path(np.concatenate(rings), np.concatenate(codes))))
    ax.add_collection(PatchCollection(patches, facecolor="0.92", edgecolor="none", zorder=0))
    crosswalks = [Polygon(outline, closed=True) for outline in lane_map.crosswalks]
    if crosswalks:
        ax.add_collection(
            PatchCollection(
                crosswalks, facecolor="none", edgecolor="0.6", hatch="////", lw=0.5, zorder=0.5
            )
        )
    ax.add_collection(
        LineCollection(
            list(lane_map.centerlines), colors="0.75", linewidths=0.6, linestyles="--", zorder=1
        )
    )


def draw_box(ax, center, yaw, extent, **style) -> None:
    corners = box_corners(np.asarray(center), np.asarray(yaw), np.asarray(extent))
    ax.fill(corners[:, 0], corners[:, 1], **style)


def draw_boxes(ax, states: np.ndarray, extent: np.ndarray, **style):
    """Boxes of `states` `(N, 4)` with `extent` `(N, 2)` [m], as one collection."""
    from matplotlib.collections import PolyCollection

    corners = box_corners(states[:, :2], states[:, State.YAW], extent)
    return ax.add_collection(PolyCollection(corners, **style))


def draw_ego_tree(ax, plan: Plan, **style):
    """Every node's segment of the ego tree, as one collection (light grey unless `style` says)."""
    from matplotlib.collections import LineCollection

    lines = [line for stage in plan.ego_tree.stages for line in stage.states[..., :2]]
    style = {"colors": TREE_COLOR, "linewidths": 0.4, "alpha": 0.6, "zorder": 2} | style
    return ax.add_collection(LineCollection(lines, **style))


def draw_scenarios(ax, plan: Plan) -> list:
    """Predicted agent motion per scenario node along the chosen ego path, alpha ~ the branch's
    probability (the product of the conditional probabilities from the root)."""
    from matplotlib.collections import LineCollection
    from matplotlib.colors import to_rgba

    artists = []
    path_prob = np.ones(1)
    for k, stage in enumerate(plan.scenario_tree.stages):
        node = plan.stage_nodes[k] if stage.states.shape[0] > 1 else 0
        path_prob = np.repeat(path_prob, stage.branching) * stage.prob[node]
        states = stage.states[node]  # (M, A, T, 4)
        shown = path_prob >= MIN_BRANCH_PROB
        if not shown.any() or states.shape[1] == 0:
            continue
        lines = states[shown, ..., :2].reshape(-1, states.shape[2], 2)  # (M' * A, T, 2)
        alpha = np.repeat(np.clip(0.15 + 0.85 * path_prob[shown], 0, 1), states.shape[1])
        colors = np.tile(to_rgba(SCENARIO_COLOR), (len(alpha), 1))
        colors[:, 3] = alpha
        artists.append(
            ax.add_collection(LineCollection(lines, colors=colors, linewidths=1.2, zorder=3))
        )
    return artists


def policy_branches(plan: Plan) -> list[np.ndarray]:
    """The ego nodes the policy can reach at each stage, stage 1 first: the chosen first node,
    then its choices under every scenario branch (whatever the number of stages). The plan's own
    path alone for a plan without a policy."""
    if plan.policy is None:
        return [np.array([node]) for node in plan.stage_nodes]
    first = plan.stage_nodes[0]
    reached = [np.array([first])]
    # (ego node, scenario node) pairs the policy can reach at stage k, stage 1 first
    nodes = np.full(plan.scenario_tree.stages[0].num_modes, first)
    modes = np.arange(len(nodes))
    for k in range(1, plan.ego_tree.num_stages):
        chosen = plan.policy.choice[k - 1][nodes, modes]
        reached.append(np.unique(chosen))
        branching = plan.scenario_tree.stages[k].branching
        nodes = np.repeat(chosen, branching)
        modes = (modes[:, None] * branching + np.arange(branching)).reshape(-1)
    return reached


def draw_policy(ax, plan: Plan) -> list:
    """The policy's first node (solid orange) and its contingent branches at every later stage
    (dashed orange); nothing for a plan without a policy."""
    from matplotlib.collections import LineCollection

    if plan.policy is None or plan.ego_tree.num_stages < 2:
        return []
    branches = policy_branches(plan)
    stages = plan.ego_tree.stages
    first = stages[0].states[branches[0], :, :2]
    later = [
        line
        for stage, nodes in zip(stages[1:], branches[1:])
        for line in stage.states[nodes, :, :2]
    ]
    return [
        ax.add_collection(LineCollection(first, colors=POLICY_COLOR, linewidths=1.6, zorder=5)),
        ax.add_collection(
            LineCollection(
                later,
                colors=POLICY_COLOR,
                linewidths=2.0,
                linestyles="--",
                zorder=8,
            )
        ),
    ]


def draw_trajectory(ax, plan: Plan) -> list:
    """The most likely plan (thick red)."""
    trajectory = plan.trajectory
    return ax.plot(trajectory[:, 0], trajectory[:, 1], color=EGO_COLOR, linewidth=2.2, zorder=7)


def plan_legend_handles() -> list:
    """Legend entries for what `draw_ego_tree`, `draw_scenarios`, `draw_policy` and
    `draw_trajectory` draw."""
    from matplotlib.lines import Line2D

    return [
        Line2D([], [], color=TREE_COLOR, linewidth=0.8, label="ego tree"),
        Line2D([], [], color=SCENARIO_COLOR, linewidth=1.2, label="predicted agents"),
        Line2D([], [], color=POLICY_COLOR, linewidth=2.0, linestyle="--", label="policy branches"),
        Line2D([], [], color=EGO_COLOR, linewidth=2.2, label="most likely plan"),
    ]


def draw_plan(ax, scene: Scene, plan: Plan) -> None:
    """Everything on one axis: see `save_plan_png`."""
    draw_map(ax, scene.lane_map)
    agents = scene.agents
    for i in range(agents.num_agents):
        history = agents.states[i][agents.valid[i]]
        if len(history):
            ax.plot(
                history[:, 0], history[:, 1], color=AGENT_COLOR, linewidth=1, alpha=0.6, zorder=3
            )
    present = agents.is_present
    draw_boxes(
        ax,
        agents.current[present],
        agents.extent[present],
        facecolors=AGENT_COLOR,
        alpha=0.8,
        zorder=4,
    )
    draw_ego_tree(ax, plan)
    draw_scenarios(ax, plan)
    draw_policy(ax, plan)
    ego = scene.ego
    draw_box(ax, [ego.x, ego.y], ego.yaw, ego.extent, color=EGO_COLOR, zorder=6)
    draw_trajectory(ax, plan)


def save_plan_png(scene: Scene, plan: Plan, path: str, title: str | None = None) -> None:
    """Lanes and drivable area, agents with their history, the whole ego tree (grey), predicted
    scenario branches along the plan (green, shaded by probability), the policy's contingent
    branches (orange) and the most likely plan (red)."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(10, 6), dpi=110)
    draw_plan(ax, scene, plan)
    tree = np.concatenate([stage.states[..., :2].reshape(-1, 2) for stage in plan.ego_tree.stages])
    agents = scene.agents.current[scene.agents.is_present, :2]
    near = agents[np.linalg.norm(agents - tree[0], axis=1) < 50.0]
    points = np.concatenate([tree, near])
    center = (points.min(0) + points.max(0)) / 2
    half = np.maximum((points.max(0) - points.min(0)) / 2 + 10.0, np.array([25.0, 15.0]))
    half = np.maximum(half, half[::-1] * np.array([10 / 6, 6 / 10]))  # the 10:6 figure
    ax.set_xlim(center[0] - half[0], center[0] + half[0])
    ax.set_ylim(center[1] - half[1], center[1] + half[1])
    ax.set_aspect("equal")
    ax.legend(handles=plan_legend_handles(), loc="upper left", fontsize=8)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title or f"{scene.name}: {plan.planner} plan, value {plan.value:.1f}")
    fig.tight_layout()

    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
