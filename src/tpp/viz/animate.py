"""Animations of closed-loop episodes: agents, trails, and at each replan the ego tree, the
predicted branches and the chosen plan."""

from __future__ import annotations

import numpy as np

from tpp.geometry import box_corners
from tpp.io import atomic_path
from tpp.metrics.rollout import collision_steps, offroad_steps
from tpp.types import Rollout, State
from tpp.viz.plot import draw_map, pyplot


def save_rollout_gif(
    rollout: Rollout, path: str, every: int = 2, window: float = 45.0, fps: int = 10
) -> None:
    """Write an animated GIF of `rollout`, one frame every `every` steps, a `window`-metre view
    that follows the ego. Plans are drawn when the rollout kept them (`SimConfig.keep_plans`)."""
    from PIL import Image

    plt = pyplot()
    plans = dict(rollout.plans)
    plan_steps = sorted(plans)
    collided = collision_steps(rollout)
    offroad = offroad_steps(rollout)
    frames = []
    fig, ax = plt.subplots(figsize=(7, 5), dpi=80)
    draw_map(ax, rollout.lane_map)  # the static background, drawn once
    if rollout.route is not None:
        ax.plot(
            rollout.route[:, 0], rollout.route[:, 1], color="tab:purple", linewidth=0.8, alpha=0.4
        )
    ax.set_aspect("equal")
    dynamic: list = []
    for t in range(0, rollout.num_steps + 1, every):
        for artist in dynamic:
            artist.remove()
        ego = rollout.ego[t]
        recent = [s for s in plan_steps if s <= t]
        plan = plans[recent[-1]] if recent else None
        dynamic = _frame_artists(ax, rollout, t, plan, collided[t], offroad[t])
        ax.set_xlim(ego[0] - window, ego[0] + window)
        ax.set_ylim(ego[1] - window * 0.7, ego[1] + window * 0.7)
        ax.set_title(
            f"{rollout.name}  {rollout.planner}  t={t * rollout.dt:4.1f}s  v={ego[State.V]:4.1f} m/s",
            fontsize=9,
        )
        fig.canvas.draw()
        frames.append(Image.fromarray(np.asarray(fig.canvas.buffer_rgba())[..., :3]))
    plt.close(fig)
    with atomic_path(path) as tmp:
        frames[0].save(
            tmp,
            format="GIF",
            save_all=True,
            append_images=frames[1:],
            duration=int(1000 * every * rollout.dt),
            loop=0,
        )


def _frame_artists(
    ax, rollout: Rollout, t: int, plan, is_collision: bool, is_offroad: bool
) -> list:
    """The moving parts of one frame, as a few collections: the ego tree, predicted branches and
    plan of the latest replan, agent boxes, the ego's trail and box."""
    from matplotlib.collections import LineCollection, PolyCollection

    artists = []
    if plan is not None:
        tree = [stage.states[..., :2] for stage in plan.ego_tree.stages]
        artists.append(
            ax.add_collection(
                LineCollection(np.concatenate(tree), colors="0.6", linewidths=0.4, alpha=0.5)
            )
        )
        for k, stage in enumerate(plan.scenario_tree.stages):
            row = plan.stage_nodes[k] if stage.states.shape[0] > 1 else 0
            lines = stage.states[row, ..., :2].reshape(-1, stage.states.shape[3], 2)
            artists.append(
                ax.add_collection(
                    LineCollection(lines, colors="tab:green", linewidths=0.8, alpha=0.25)
                )
            )
        artists += ax.plot(
            plan.trajectory[:, 0], plan.trajectory[:, 1], color="tab:red", linewidth=1.8
        )
    valid = rollout.agent_valid[:, t]
    agents = rollout.agents[valid, t]
    boxes = box_corners(agents[:, :2], agents[:, State.YAW], rollout.agent_extent[valid])
    artists.append(ax.add_collection(PolyCollection(boxes, facecolors="tab:blue", alpha=0.8)))
    trail = rollout.ego[: t + 1]
    artists += ax.plot(trail[:, 0], trail[:, 1], color="tab:red", alpha=0.5, linewidth=1)
    ego = rollout.ego[t]
    color = "black" if is_collision else ("tab:orange" if is_offroad else "tab:red")
    ego_box = box_corners(ego[:2], ego[State.YAW], rollout.ego_extent)
    artists.append(ax.add_collection(PolyCollection([ego_box], facecolors=color, zorder=6)))
    return artists
