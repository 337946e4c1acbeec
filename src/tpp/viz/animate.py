"""Animations of closed-loop episodes: agents, trails, and at each replan the ego tree, the
predicted branches and the chosen plan."""

from __future__ import annotations

import numpy as np

from tpp.types import Rollout, Scene, State
from tpp.viz.plot import _pyplot, draw_box, draw_map


def save_rollout_gif(
    rollout: Rollout, path: str, every: int = 2, window: float = 45.0, fps: int = 10
) -> None:
    """Write an animated GIF of `rollout`, one frame every `every` steps, a `window`-metre view
    that follows the ego. Plans are drawn when the rollout kept them (`SimConfig.keep_plans`)."""
    from PIL import Image

    from tpp.io import atomic_path
    from tpp.metrics.rollout import collision_steps, offroad_steps

    plt = _pyplot()
    plans = dict(rollout.plans)
    plan_steps = sorted(plans)
    collided = collision_steps(rollout)
    offroad = offroad_steps(rollout)
    scene_stub = Scene.__new__(Scene)
    object.__setattr__(scene_stub, "lane_map", rollout.lane_map)
    frames = []
    fig, ax = plt.subplots(figsize=(7, 5), dpi=80)
    for t in range(0, rollout.num_steps + 1, every):
        ax.clear()
        draw_map(ax, scene_stub)
        if rollout.route is not None:
            ax.plot(
                rollout.route[:, 0],
                rollout.route[:, 1],
                color="tab:purple",
                linewidth=0.8,
                alpha=0.4,
            )
        recent = [s for s in plan_steps if s <= t]
        if recent:
            plan = plans[recent[-1]]
            for stage in plan.ego_tree.stages:
                xy = stage.states[..., :2]
                ax.plot(xy[..., 0].T, xy[..., 1].T, color="0.6", linewidth=0.4, alpha=0.5)
            for k, stage in enumerate(plan.scenario_tree.stages):
                row = plan.stage_nodes[k] if stage.states.shape[0] > 1 else 0
                for m in range(stage.num_modes):
                    xy = stage.states[row, m, :, :, :2]
                    ax.plot(
                        xy[..., 0].T, xy[..., 1].T, color="tab:green", alpha=0.25, linewidth=0.8
                    )
            ax.plot(plan.trajectory[:, 0], plan.trajectory[:, 1], color="tab:red", linewidth=1.8)
        for i in np.flatnonzero(rollout.agent_valid[t]):
            state = rollout.agents[t, i]
            draw_box(
                ax,
                state[:2],
                state[State.YAW],
                rollout.agent_extent[i],
                color="tab:blue",
                alpha=0.8,
            )
        trail = rollout.ego[: t + 1]
        ax.plot(trail[:, 0], trail[:, 1], color="tab:red", alpha=0.5, linewidth=1)
        ego = rollout.ego[t]
        color = "black" if collided[t] else ("tab:orange" if offroad[t] else "tab:red")
        draw_box(ax, ego[:2], ego[State.YAW], rollout.ego_extent, color=color)
        ax.set_xlim(ego[0] - window, ego[0] + window)
        ax.set_ylim(ego[1] - window * 0.7, ego[1] + window * 0.7)
        ax.set_aspect("equal")
        ax.set_title(
            f"{rollout.name}  {rollout.planner}  t={t * rollout.dt:4.1f}s  v={ego[State.V]:4.1f} m/s"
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
