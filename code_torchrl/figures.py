"""Trajectory figures like the paper's Fig. 6: one seeded scenario, policies side by side.

    code-figure                                   # E2Coop vs straight flight, 3U2O (or: python -m code_torchrl.figures)
    code-figure policies=[e2coop,runs/3u2o-ave/code/seed0/checkpoint.pt] times=[5,10,15] seed=3

Writes ``trajectories.png`` (one row per policy, one column per chosen time: the scene at
that time with the trajectories flown so far dashed) and ``trajectories.gif`` (every
step, policies side by side) to ``out_dir``. Axes are in metres; one legend below the
panels names the UAVs, obstacles, targets and planned paths. The renderer is a small
matplotlib one that reads the positions the environment records with ``record_trajectories=True``.
"""
from __future__ import annotations

import logging
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import hydra
import imageio.v2 as imageio
import matplotlib
import numpy as np
import torch
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Patch
from omegaconf import DictConfig
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

from code_torchrl.evaluate import EvalError, build_policy, check_policies, make_eval_env
from code_torchrl.planners import Policy


@dataclass
class Episode:
    """Recorded positions of one episode (``T + 1`` states including the start)."""

    label: str
    uav_pos: np.ndarray  # [T+1, n, 2]
    obs_pos: np.ndarray  # [T+1, m, 2]
    arrived: np.ndarray  # [T+1, n]
    collision: np.ndarray  # [T+1]
    start: np.ndarray  # [n, 2]
    waypoints: np.ndarray  # [n, W, 2]
    arena: tuple[float, float]
    dt: float
    d_obs: float
    d_v2v: float


@torch.no_grad()
def record_episode(cfg: Any, policy: Policy, seed: int, label: str | None = None) -> Episode:
    """Run ``policy`` on the first episode of ``seed`` (one environment) and keep its positions."""
    env = make_eval_env(cfg, 1, seed, policy, record=True)
    base = env.base_env
    env.set_seed(seed)
    td = env.reset()
    if getattr(policy, "needs_env", False):
        policy.bind(base)
    start, waypoints = base.start_pos[0].cpu().numpy().copy(), base.waypoints[0].cpu().numpy().copy()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(int(cfg.env.max_steps)):
            td = env.step(policy(td))
            done = bool(td.get(("next", "done")).reshape(-1)[0])
            td = step_mdp(td)
            if done:
                break
    hist = base.history
    stack = lambda key: torch.stack([h[key][0] for h in hist]).cpu().numpy()  # noqa: E731
    return Episode(
        label=label or getattr(policy, "name", "policy"), uav_pos=stack("uav_pos"), obs_pos=stack("obs_pos"),
        arrived=stack("arrived"), collision=stack("collision"), start=start, waypoints=waypoints,
        arena=tuple(base.arena), dt=base.dt, d_obs=base.d_obs, d_v2v=base.d_v2v,
    )


UAV_COLOURS = ["#d62728", "#ff7f0e", "#8c564b", "#e377c2", "#bcbd22", "#9467bd", "#7f7f7f", "#17becf"]


def view_box(episodes: list[Episode], margin: float = 25.0) -> tuple[float, float, float, float]:
    """A square (x0, x1, y0, y1) around everything the episodes recorded, inside the arena."""
    pts = np.concatenate([np.concatenate([ep.uav_pos.reshape(-1, 2), ep.obs_pos.reshape(-1, 2),
                                          ep.waypoints.reshape(-1, 2), ep.start]) for ep in episodes])
    W, L = episodes[0].arena
    lo, hi = pts.min(0) - margin, pts.max(0) + margin
    side = float(max(hi - lo))
    centre = (lo + hi) / 2
    x0 = float(np.clip(centre[0] - side / 2, 0, max(W - side, 0)))
    y0 = float(np.clip(centre[1] - side / 2, 0, max(L - side, 0)))
    return x0, min(x0 + side, W), y0, min(y0 + side, L)


def legend_handles(n_uavs: int) -> list:
    """Proxy artists for one figure legend: each UAV's colour, obstacles, targets, planned paths, safety discs."""
    uavs = [Line2D([], [], color=UAV_COLOURS[i % len(UAV_COLOURS)], ls="--", marker="o", ms=3,
                   label=f"UAV {i + 1} (flown)")
            for i in range(n_uavs)]
    return uavs + [
        Line2D([], [], color="#1f77b4", ls="--", marker="o", ms=3, label="obstacle (moved)"),
        Line2D([], [], color="0.55", ls="", marker="s", ms=5, label="target"),
        Line2D([], [], color="0.6", ls=":", label="planned path"),
        Patch(color="0.5", alpha=0.3, label="safety disc (d_v2v / 2, d_obs)"),
    ]


def _legend_below(fig, n_uavs: int) -> None:
    handles = legend_handles(n_uavs)
    fig.legend(handles=handles, loc="lower center", ncol=min(len(handles), 4), fontsize=7, frameon=False)


def draw_scene(ax, ep: Episode, step: int, box: tuple[float, float, float, float] | None = None) -> None:
    """The scene of ``ep`` at ``step`` on a matplotlib axis: paths, trajectories so far, objects."""
    step = int(min(max(step, 0), len(ep.uav_pos) - 1))
    W, L = ep.arena
    x0, x1, y0, y1 = box if box is not None else (0.0, W, 0.0, L)
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.tick_params(labelsize=7)
    ax.set_xlabel("x (m)", fontsize=7)
    ax.set_ylabel("y (m)", fontsize=7)
    for i in range(ep.uav_pos.shape[1]):
        colour = UAV_COLOURS[i % len(UAV_COLOURS)]
        path = np.vstack([ep.start[i], ep.waypoints[i]])
        ax.plot(path[:, 0], path[:, 1], ":", color="0.6", lw=0.8)
        ax.plot(*ep.waypoints[i, -1], "s", color="0.55", ms=5)
        traj = ep.uav_pos[: step + 1, i]
        ax.plot(traj[:, 0], traj[:, 1], "--", color=colour, lw=1.2)
        ax.add_patch(Circle(tuple(traj[-1]), ep.d_v2v / 2, color=colour, alpha=0.35))
        ax.plot(*traj[-1], "o", color=colour, ms=3)
    for j in range(ep.obs_pos.shape[1]):
        traj = ep.obs_pos[: step + 1, j]
        ax.plot(traj[:, 0], traj[:, 1], "--", color="#1f77b4", lw=1.0)
        ax.add_patch(Circle(tuple(traj[-1]), ep.d_obs, color="#1f77b4", alpha=0.25))
        ax.plot(*traj[-1], "o", color="#1f77b4", ms=3)
    t = step * ep.dt
    last = len(ep.uav_pos) - 1
    status = " — collision" if bool(ep.collision[step]) else (" — all arrived" if bool(ep.arrived[step].all()) else "")
    ended = f" (ended at {last * ep.dt:g} s)" if step == last and status == "" and last * ep.dt < t + 1e-9 else ""
    ax.set_title(f"{ep.label} (t = {t:g} s){status}{ended}", fontsize=8)


def save_figure(episodes: list[Episode], times: list[float], path: str | Path, zoom: bool = True) -> Path:
    """PNG: one row per episode, one column per time (``zoom``: crop to where things happen)."""
    matplotlib.use("Agg")  # headless; chosen before pyplot loads, so pyplot is imported here
    import matplotlib.pyplot as plt

    rows, cols = len(episodes), len(times)
    box = view_box(episodes) if zoom else None
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 3.2 * rows), squeeze=False)
    for r, ep in enumerate(episodes):
        for c, t in enumerate(times):
            draw_scene(axes[r][c], ep, round(t / ep.dt), box)
    _legend_below(fig, episodes[0].uav_pos.shape[1])
    fig.tight_layout(rect=(0, 0.7 / (3.2 * rows), 1, 1))  # room for the legend below the panels
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def save_gif(episodes: list[Episode], path: str | Path, fps: int = 4, zoom: bool = True) -> Path:
    """Animated GIF of all steps, the episodes side by side (a finished one holds its last frame)."""
    matplotlib.use("Agg")  # headless; chosen before pyplot loads, so pyplot is imported here
    import matplotlib.pyplot as plt

    steps = max(len(ep.uav_pos) for ep in episodes)
    box = view_box(episodes) if zoom else None
    fig, axes = plt.subplots(1, len(episodes), figsize=(3.6 * len(episodes), 4.0), squeeze=False)
    _legend_below(fig, episodes[0].uav_pos.shape[1])
    frames = []
    for s in range(steps):
        for ax, ep in zip(axes[0], episodes):
            ax.clear()
            draw_scene(ax, ep, s, box)
        fig.tight_layout(rect=(0, 0.12, 1, 1))
        fig.canvas.draw()
        frames.append(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy())
    plt.close(fig)
    path = Path(path)
    imageio.mimsave(path, frames, duration=1.0 / max(fps, 1), loop=0)
    return path


def make_figures(cfg: Any) -> dict[str, str]:
    """Record every policy of ``cfg`` on the scenario of ``cfg.seed`` and write the PNG (and GIF)."""
    probe = type("C", (), {})()
    (probe.policies, probe.env, probe.episodes,
     probe.batch_envs, probe.threads) = cfg.policies, cfg.env, 1, 1, cfg.threads
    probe.shield_buffer, probe.shield_other_turns = cfg.shield_buffer, cfg.shield_other_turns
    check_policies(probe)
    torch.set_num_threads(int(cfg.threads))
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    episodes = []
    for spec in cfg.policies:
        policy = build_policy(spec, cfg)
        label = getattr(policy, "name", spec)
        episodes.append(record_episode(cfg, policy, int(cfg.seed), label=label.split(":")[0]))
    written = {"png": str(save_figure(episodes, list(cfg.times), out / "trajectories.png", zoom=bool(cfg.zoom)))}
    if cfg.gif:
        written["gif"] = str(save_gif(episodes, out / "trajectories.gif", fps=int(cfg.fps), zoom=bool(cfg.zoom)))
    return written


@hydra.main(version_base="1.3", config_path="pkg://code_torchrl.conf", config_name="figure")
def main(cfg: DictConfig) -> None:
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    try:
        written = make_figures(cfg)
    except (EvalError, ValueError, FileNotFoundError, RuntimeError) as err:
        print(f"code-figure: error: {err}", file=sys.stderr)
        sys.exit(2)
    print("code-figure: wrote " + " and ".join(written.values()))


if __name__ == "__main__":
    main()
