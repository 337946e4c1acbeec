"""Films of closed-loop episodes: one map panel per planner on the same clock (map, agents, ego
trail, and at each replan the ego tree, the predicted scenario branches shaded by probability, the
policy's branches and the one taken), and strips of speed [m/s], clearance [m] and plan cost over
time with a cursor. One planner gives the single-panel film of `tpp sim --gif`."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from tpp.geometry import box_corners
from tpp.io import atomic_path
from tpp.metrics.rollout import GAP_CAP, clearance, collision_steps, offroad_steps
from tpp.types import Plan, Rollout, State
from tpp.viz.plot import (
    AGENT_COLOR,
    EGO_COLOR,
    POLICY_COLOR,
    draw_boxes,
    draw_ego_tree,
    draw_map,
    draw_policy,
    draw_scenarios,
    draw_trajectory,
    plan_legend_handles,
    policy_branches,
    pyplot,
)

HARD_BRAKE = -3.0  # [m/s^2] an applied acceleration below this is marked as a hard brake
FRAME_PX = (1500, 700)  # frame width and height [px]
DPI = 100
CAMERA_MARGIN = 3.0  # [m] around the ego and its tree
MIN_HALF_VIEW = (15.0, 6.0)  # [m] the camera shows at least this much either side of its centre
PLANNER_COLORS = ("tab:red", "tab:purple", "tab:brown", "tab:cyan", "tab:olive", "tab:pink")
TOP_BAND = 0.15  # share of the frame's height above the panels (title and legend)


@dataclass(frozen=True)
class Events:
    """When one episode's ego brakes hard (every onset of a run of steps below `HARD_BRAKE`) and
    when it first touches another road user, in seconds from the start (None: never)."""

    hard_brakes: np.ndarray
    collision: float | None

    def describe(self) -> str:
        parts = []
        if len(self.hard_brakes):
            times = ", ".join(f"{t:.1f}" for t in self.hard_brakes[:3])
            more = " ..." if len(self.hard_brakes) > 3 else ""
            parts.append(f"hard brake (< {HARD_BRAKE:g} m/s²) at {times}{more} s")
        if self.collision is not None:
            parts.append(f"collision at {self.collision:.1f} s")
        return "; ".join(parts) or "no hard brake, no collision"


def episode_events(rollout: Rollout) -> Events:
    """The marked moments of `rollout`: see `Events`."""
    hard = rollout.ego_accel < HARD_BRAKE
    onsets = np.flatnonzero(hard & ~np.r_[False, hard[:-1]])
    collided = np.flatnonzero(collision_steps(rollout))
    return Events(
        hard_brakes=onsets * rollout.dt,
        collision=float(collided[0] * rollout.dt) if len(collided) else None,
    )


def latest_plans(rollout: Rollout, steps: np.ndarray) -> list[Plan | None]:
    """The plan in force at each of `steps`: the latest kept replan at or before it."""
    plan_steps = np.array([step for step, _ in rollout.plans], dtype=int)
    if not len(plan_steps):
        return [None] * len(steps)
    index = np.searchsorted(plan_steps, steps, side="right") - 1
    return [rollout.plans[i][1] if i >= 0 else None for i in index]


def plan_points(plan: Plan | None) -> np.ndarray:
    """`(P, 2)` every point of the plan's ego tree (none without a plan)."""
    if plan is None:
        return np.zeros((0, 2))
    return np.concatenate([stage.states[..., :2].reshape(-1, 2) for stage in plan.ego_tree.stages])


def taken_branch(plan: Plan, driven: np.ndarray, dt: float) -> list[int]:
    """The policy's branch, one ego node per stage, nearest (mean distance over its times) to the
    path the ego drove from the replan on, `driven` `(S, 2)` at steps of `dt` [s]; each stage's
    node among the children of the previous one where the policy reaches any."""
    branches = policy_branches(plan)
    stages = plan.ego_tree.stages
    taken = [int(branches[0][0])]
    for stage, nodes in zip(stages[1:], branches[1:]):
        children = nodes[stage.parent[nodes] == taken[-1]]
        candidates = children if len(children) else nodes
        steps = np.rint(stage.times / dt).astype(int)
        seen = steps < len(driven)
        if not seen.any():
            taken.append(int(candidates[0]))
            continue
        gap = np.linalg.norm(stage.states[candidates][:, seen, :2] - driven[steps[seen]], axis=-1)
        taken.append(int(candidates[np.argmin(gap.mean(axis=1))]))
    return taken


def camera_centres(rollout: Rollout, steps: np.ndarray, plans: list) -> tuple[np.ndarray, list]:
    """`(F, 2)` the middle of what each frame must show (the ego's box and its tree), smoothed
    over five frames, and the points of each frame that must be in view."""
    ego = rollout.ego[steps]
    corners = box_corners(ego[:, :2], ego[:, State.YAW], rollout.ego_extent)  # (F, 4, 2)
    points = [np.concatenate([box, plan_points(plan)]) for box, plan in zip(corners, plans)]
    raw = np.array([(p.min(0) + p.max(0)) / 2 for p in points])
    padded = np.pad(raw, ((2, 2), (0, 0)), mode="edge")
    smooth = np.mean([padded[i : i + len(raw)] for i in range(5)], axis=0)
    return smooth, points


def content_reach(centres: list, points: list) -> np.ndarray:
    """`(2,)` [m] the farthest any frame's points lie from its centre, along x and y, over every
    planner's frames."""
    reach = [
        np.abs(p - c).max(axis=0)
        for centre, frames in zip(centres, points)
        for c, p in zip(centre, frames)
    ]
    return np.max(reach, axis=0)


def fit_aspect(half: np.ndarray, aspect: float) -> np.ndarray:
    """`half` grown along one axis to the width / height ratio `aspect`."""
    return np.maximum(half, [half[1] * aspect, half[0] / aspect])


@dataclass(frozen=True)
class Film:
    """One film's figure and what changes per frame. `names`: the planners; `maps`: one axis per planner; `strips`: the
    speed, clearance and cost axes; `centres`: per planner `(F, 2)` camera centres; `half`: `(2,)`
    [m] the view's half width and height; `steps`: `(F,)` the simulated step of each frame."""

    fig: object
    names: tuple[str, ...]
    maps: tuple
    strips: tuple
    cursors: tuple
    clock: object
    rollouts: tuple[Rollout, ...]
    plans: tuple[list, ...]
    centres: tuple[np.ndarray, ...]
    half: np.ndarray
    steps: np.ndarray
    collided: tuple[np.ndarray, ...]
    offroad: tuple[np.ndarray, ...]


def film_figure(
    results: Mapping[str, Rollout], every: int = 2, size_px: tuple[int, int] = FRAME_PX
) -> Film:
    """The figure of a film of `results` (planner name -> its rollout of the same episode), one
    frame every `every` simulated steps, `size_px` pixels; its static parts drawn."""
    if not results:
        raise ValueError("a film needs at least one rollout")
    rollouts = tuple(results.values())
    num_steps = min(r.num_steps for r in rollouts)
    steps = np.arange(0, num_steps + 1, every)
    plans = tuple(latest_plans(r, steps) for r in rollouts)
    framed = [camera_centres(r, steps, p) for r, p in zip(rollouts, plans)]
    reach = content_reach([c for c, _ in framed], [p for _, p in framed])
    half = np.maximum(reach + CAMERA_MARGIN, MIN_HALF_VIEW)
    plt = pyplot()
    fig = plt.figure(figsize=(size_px[0] / DPI, size_px[1] / DPI), dpi=DPI)
    maps, strips = _layout(fig, len(rollouts), reach[0] / max(reach[1], 1.0))
    colors = [PLANNER_COLORS[i % len(PLANNER_COLORS)] for i in range(len(rollouts))]
    width, height = fig.get_size_inches()
    for ax, rollout, name, color in zip(maps, rollouts, results, colors):
        draw_map(ax, rollout.lane_map)
        if rollout.route is not None:
            ax.plot(*rollout.route.T, color="tab:purple", linewidth=0.8, alpha=0.4, zorder=1)
        box = ax.get_position()
        half = fit_aspect(half, (box.width * width) / (box.height * height))
        ax.set_title(
            f"{name.upper()}: {episode_events(rollout).describe()}",
            fontsize=10,
            color=color,
            loc="left",
        )
        ax.set_xlabel("x [m]", fontsize=8, labelpad=1)
        ax.set_ylabel("y [m]", fontsize=8)
        ax.tick_params(labelsize=7)
    for ax in maps:
        ax.set_aspect("equal", adjustable="box")
    _draw_strips(strips, rollouts, tuple(results), colors)
    cursors = tuple(ax.axvline(0.0, color="black", linewidth=1.0, zorder=5) for ax in strips)
    fig.legend(
        handles=_legend_handles(),
        loc="upper center",
        bbox_to_anchor=(0.5, 1 - 0.045),
        ncol=6,
        fontsize=8,
        frameon=False,
    )
    clock = fig.suptitle(rollouts[0].name, fontsize=12, y=0.995)
    return Film(
        fig=fig,
        names=tuple(results),
        maps=tuple(maps),
        strips=tuple(strips),
        cursors=cursors,
        clock=clock,
        rollouts=rollouts,
        plans=plans,
        centres=tuple(c for c, _ in framed),
        half=half,
        steps=steps,
        collided=tuple(collision_steps(r) for r in rollouts),
        offroad=tuple(offroad_steps(r) for r in rollouts),
    )


def _layout(fig, num_panels: int, content_aspect: float) -> tuple[list, list]:
    """Map axes (one per planner) and three strip axes: the maps stacked on the left with the
    strips on the right, or the maps side by side above the strips, whichever gives map panels
    nearer the shape of what they show."""
    width, height = fig.get_size_inches()
    body = 1 - TOP_BAND
    stacked = (0.62 * width) / (body * height / num_panels)
    side_by_side = (width / num_panels) / (0.6 * body * height)
    if abs(np.log(stacked / content_aspect)) <= abs(np.log(side_by_side / content_aspect)):
        grid = fig.add_gridspec(
            1, 2, width_ratios=(0.66, 0.34), left=0.05, right=0.98, bottom=0.07, top=body,
            wspace=0.12,
        )  # fmt: skip
        maps = [fig.add_subplot(g) for g in grid[0].subgridspec(num_panels, 1, hspace=0.4)]
        strips = [fig.add_subplot(g) for g in grid[1].subgridspec(3, 1, hspace=0.4)]
        for ax in strips[:-1]:
            ax.sharex(strips[-1])
            ax.tick_params(labelbottom=False)
    else:
        grid = fig.add_gridspec(
            2, 1, height_ratios=(0.62, 0.38), left=0.05, right=0.98, bottom=0.08, top=body,
            hspace=0.3,
        )  # fmt: skip
        maps = [fig.add_subplot(g) for g in grid[0].subgridspec(1, num_panels, wspace=0.25)]
        strips = [fig.add_subplot(g) for g in grid[1].subgridspec(1, 3, wspace=0.3)]
    return maps, strips


def _draw_strips(strips, rollouts: tuple, names: tuple, colors: list) -> None:
    """Speed, clearance and the chosen plan's cost over time, one line per planner; a hard brake
    (triangle) and the first collision (cross) marked on each line."""
    speed_ax, gap_ax, cost_ax = strips
    for order, (rollout, name, color) in enumerate(zip(rollouts, names, colors)):
        line = {"color": color, "linewidth": 1.4, "zorder": 3 - order / len(rollouts)}
        time = np.arange(rollout.num_steps + 1) * rollout.dt
        speed = rollout.ego[:, State.V]
        gap = clearance(rollout)
        speed_ax.plot(time, speed, label=name.upper(), **line)
        gap_ax.plot(time, gap, **line)
        if rollout.plans:
            plan_time = np.array([step for step, _ in rollout.plans]) * rollout.dt
            cost = [sum(plan.cost_terms.values()) for _, plan in rollout.plans]
            cost_ax.step(plan_time, cost, where="post", **line)
        events = episode_events(rollout)
        brake_steps = np.rint(events.hard_brakes / rollout.dt).astype(int)
        for ax, values in ((speed_ax, speed), (gap_ax, gap)):
            ax.plot(time[brake_steps], values[brake_steps], "v", color=color, markersize=7)
            if events.collision is not None:
                step = round(events.collision / rollout.dt)
                ax.plot(time[step], values[step], "X", color=color, markersize=9, mec="black")
    speed_ax.set_ylabel("speed [m/s]", fontsize=8)
    gap_ax.set_ylabel("clearance [m]", fontsize=8)
    gap_ax.set_ylim(-0.3, GAP_CAP + 0.5)
    gap_ax.set_title(f"gap to the nearest road user (capped at {GAP_CAP:g} m)", fontsize=8)
    cost_ax.set_ylabel("plan cost", fontsize=8)
    cost_ax.set_title("the chosen plan's cost at each replan (sum of its terms)", fontsize=8)
    speed_ax.set_title("ego speed (▼ hard brake, ✕ collision)", fontsize=8)
    speed_ax.legend(fontsize=7, loc="lower left", ncol=len(rollouts))
    for ax in strips:
        if ax.xaxis.get_tick_params().get("labelbottom", True):
            ax.set_xlabel("time [s]", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)


def _legend_handles() -> list:
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    return [
        Patch(facecolor="0.92", edgecolor="0.8", label="drivable area"),
        Line2D([], [], color="0.75", linestyle="--", linewidth=0.8, label="lane centreline"),
        Patch(facecolor=AGENT_COLOR, alpha=0.8, label="road user"),
        Patch(facecolor=EGO_COLOR, label="ego (black: in collision)"),
        Line2D([], [], color=EGO_COLOR, alpha=0.5, linewidth=1.0, label="ego trail"),
        *plan_legend_handles()[:3],
        Line2D([], [], color=POLICY_COLOR, linewidth=5.0, label="policy branch taken"),
        plan_legend_handles()[3],
        Line2D([], [], color="tab:purple", alpha=0.4, linewidth=0.8, label="route"),
    ]


def draw_frame(film: Film, frame: int) -> list:
    """Draw frame `frame` of `film` (its moving parts) and return the artists added."""
    artists = []
    t = int(film.steps[frame])
    for index, (ax, rollout, plans) in enumerate(zip(film.maps, film.rollouts, film.plans)):
        plan = plans[frame]
        if plan is not None:
            artists.append(draw_ego_tree(ax, plan, alpha=0.35))
            artists += draw_scenarios(ax, plan)
            artists += draw_policy(ax, plan)
            if plan.policy is not None and plan.ego_tree.num_stages > 1:
                artists += _draw_taken(ax, plan, rollout, t)
            artists += draw_trajectory(ax, plan)
        valid = rollout.agent_valid[:, t]
        artists.append(
            draw_boxes(
                ax,
                rollout.agents[valid, t],
                rollout.agent_extent[valid],
                facecolors=AGENT_COLOR,
                alpha=0.8,
                zorder=4,
            )
        )
        trail = rollout.ego[: t + 1]
        artists += ax.plot(trail[:, 0], trail[:, 1], color=EGO_COLOR, alpha=0.5, linewidth=1)
        color = (
            "black"
            if film.collided[index][t]
            else ("tab:orange" if film.offroad[index][t] else EGO_COLOR)
        )
        artists.append(
            draw_boxes(
                ax, rollout.ego[t, None], rollout.ego_extent[None], facecolors=color, zorder=9
            )
        )
        centre = film.centres[index][frame]
        ax.set_xlim(centre[0] - film.half[0], centre[0] + film.half[0])
        ax.set_ylim(centre[1] - film.half[1], centre[1] + film.half[1])
    time = t * film.rollouts[0].dt
    for cursor in film.cursors:
        cursor.set_xdata([time, time])
    speeds = ", ".join(
        f"{name.upper()} {r.ego[t, State.V]:.1f} m/s" for name, r in zip(film.names, film.rollouts)
    )
    film.clock.set_text(f"{film.rollouts[0].name}    t = {time:4.1f} s    {speeds}")
    return artists


def _draw_taken(ax, plan: Plan, rollout: Rollout, t: int) -> list:
    """The policy's branch nearest the path the ego then drove (a thick orange band under the
    most likely plan, which it often is)."""
    from matplotlib.collections import LineCollection

    nodes = taken_branch(plan, rollout.ego[t:, :2], rollout.dt)
    stages = plan.ego_tree.stages
    lines = [stage.states[node, :, :2] for stage, node in zip(stages[1:], nodes[1:])]
    return [
        ax.add_collection(LineCollection(lines, colors=POLICY_COLOR, linewidths=5.0, zorder=6.5))
    ]


def film_frames(film: Film):
    """Every frame of `film` as an `(H, W, 3)` uint8 image, in order."""
    artists: list = []
    for frame in range(len(film.steps)):
        for artist in artists:
            artist.remove()
        artists = draw_frame(film, frame)
        film.fig.canvas.draw()
        yield np.asarray(film.fig.canvas.buffer_rgba())[..., :3].copy()


def save_side_by_side(
    results: Mapping[str, Rollout],
    path: str,
    every: int = 2,
    size_px: tuple[int, int] = FRAME_PX,
) -> int:
    """Write the film of `results` (planner name -> its rollout of the same episode; plans are
    drawn where the rollout kept them, `SimConfig.keep_plans`) as an animated GIF at `path`, one
    frame every `every` simulated steps, in real time. Returns the number of frames."""
    from PIL import Image

    film = film_figure(results, every, size_px)
    try:
        frames = [Image.fromarray(image) for image in film_frames(film)]
    finally:
        pyplot().close(film.fig)
    dt = film.rollouts[0].dt
    with atomic_path(path) as tmp:
        frames[0].save(
            tmp,
            format="GIF",
            save_all=True,
            append_images=frames[1:],
            duration=int(1000 * every * dt),
            loop=0,
        )
    return len(frames)


def save_frame_png(results: Mapping[str, Rollout], path: str, frame: int, every: int = 2) -> None:
    """One frame of the film of `results` as a PNG."""
    film = film_figure(results, every)
    try:
        draw_frame(film, frame)
        with atomic_path(path) as tmp:
            film.fig.savefig(tmp, format="png", dpi=DPI)
    finally:
        pyplot().close(film.fig)
