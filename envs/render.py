"""Pictures of a :class:`~code_torchrl.envs.SwarmAvoidanceEnv`: frames, trajectory figures, GIFs.

Everything draws with Matplotlib's object API on an Agg canvas (no ``pyplot`` state,
no display needed), so it works in tests, on servers and inside data loaders.

Colours follow the paper's environment figure: UAVs red, obstacles blue, targets grey,
pre-planned paths dashed. Safety circles: around each obstacle the collision distance
``d_obs`` (a UAV centre inside it collides), around each UAV half of ``d_v2v`` (two
touching circles are a UAV–UAV collision).
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
import torch

UAV_COLOR = "#d62728"
OBSTACLE_COLOR = "#1f77b4"
TARGET_COLOR = "#7f7f7f"


def _episode_start(history: list[dict[str, torch.Tensor]], env_index: int, upto: int) -> int:
    """Index of the snapshot where ``env_index``'s episode shown at ``upto`` began."""
    for t in range(upto, -1, -1):
        steps = history[t].get("steps")
        if steps is None or int(steps[env_index]) == 0:
            return t
    return 0


def _scene_data(env, env_index: int, time_index: int | None) -> dict[str, np.ndarray]:
    """Positions (current or at ``time_index``) and the trajectories up to then, as numpy arrays."""
    B = env.batch_size[0]
    if not 0 <= env_index < B:
        raise ValueError(f"render: env_index={env_index} is invalid; allowed: 0 <= env_index < {B}")
    history = getattr(env, "history", [])
    if time_index is not None:
        if not history:
            raise ValueError("render: time_index needs a recorded episode; "
                             "allowed: construct the env with record_trajectories=True and step it")
        if time_index < 0:
            time_index += len(history)
        if not 0 <= time_index < len(history):
            raise ValueError(f"render: time_index={time_index} is invalid; allowed: 0 <= time_index < {len(history)}")
    snap_index = time_index if time_index is not None else (len(history) - 1 if history else None)
    if time_index is not None:
        snap = history[time_index]
        uav = snap["uav_pos"][env_index]
        obs = snap["obs_pos"][env_index]
        heading = snap["uav_heading"][env_index] if "uav_heading" in snap else env.uav_heading[env_index]
        arrived = snap["arrived"][env_index]
    else:
        uav = env.uav_pos[env_index]
        obs = env.obs_pos[env_index]
        heading = env.uav_heading[env_index]
        arrived = env.arrived[env_index]
    out = {
        "uav": uav.detach().cpu().numpy(), "obs": obs.detach().cpu().numpy(),
        "heading": heading.detach().cpu().numpy(), "arrived": arrived.detach().cpu().numpy().astype(bool),
        "obs_vel": env.obs_vel[env_index].detach().cpu().numpy(),
        "start": env.start_pos[env_index].detach().cpu().numpy(),
        "waypoints": env.waypoints[env_index].detach().cpu().numpy(),
    }
    if snap_index is not None and history:
        first = _episode_start(history, env_index, snap_index)
        out["uav_traj"] = torch.stack([h["uav_pos"][env_index] for h in history[first: snap_index + 1]]).cpu().numpy()
        out["obs_traj"] = torch.stack([h["obs_pos"][env_index] for h in history[first: snap_index + 1]]).cpu().numpy()
        out["t"] = snap_index - first
    return out


def draw_scene(ax, env, env_index: int = 0, *, time_index: int | None = None, show_paths: bool = True,
               show_safety: bool = True, show_velocity: bool = True, show_sensing: bool = False,
               show_trajectories: bool = True) -> None:
    """Draw one environment's scene on a Matplotlib ``Axes`` (for composing figures)."""
    from matplotlib.patches import Circle, Rectangle

    d = _scene_data(env, env_index, time_index)
    W, L = env.arena
    ax.add_patch(Rectangle((0, 0), W, L, fill=False, edgecolor="black", linewidth=1.0))
    n, m = env.n_uavs, env.n_obstacles
    if show_paths:
        for i in range(n):
            path = np.concatenate([d["start"][i: i + 1], d["waypoints"][i]], axis=0)
            ax.plot(path[:, 0], path[:, 1], linestyle="--", color=UAV_COLOR, alpha=0.45, linewidth=1.0)
    targets = d["waypoints"][:, -1]
    ax.scatter(targets[:, 0], targets[:, 1], marker="s", s=60, color=TARGET_COLOR, zorder=3, label="target")
    for i in range(n):
        ax.add_patch(Circle(tuple(targets[i]), env.target_radius, fill=False, edgecolor=TARGET_COLOR,
                            linewidth=0.6, linestyle=":"))
    if show_trajectories and "uav_traj" in d:
        for i in range(n):
            ax.plot(d["uav_traj"][:, i, 0], d["uav_traj"][:, i, 1], color=UAV_COLOR, linewidth=1.6)
        for j in range(m):
            ax.plot(d["obs_traj"][:, j, 0], d["obs_traj"][:, j, 1], color=OBSTACLE_COLOR, linewidth=1.2, alpha=0.8)
    uav, obs = d["uav"], d["obs"]
    ax.scatter(uav[:, 0], uav[:, 1], marker="s", s=45, color=UAV_COLOR, zorder=4, label="UAV")
    if m:
        ax.scatter(obs[:, 0], obs[:, 1], marker="s", s=45, color=OBSTACLE_COLOR, zorder=4, label="obstacle")
    if show_safety:
        for i in range(n):
            ax.add_patch(Circle(tuple(uav[i]), env.d_v2v / 2, fill=False, edgecolor=UAV_COLOR, linewidth=0.8))
        for j in range(m):
            ax.add_patch(Circle(tuple(obs[j]), env.d_obs, fill=False, edgecolor=OBSTACLE_COLOR, linewidth=0.8))
    if show_sensing:
        for i in range(n):
            ax.add_patch(Circle(tuple(uav[i]), env.sensing_range, fill=False, edgecolor=UAV_COLOR,
                                linewidth=0.5, alpha=0.3))
    if show_velocity:
        scale = 2.0  # arrows show the motion over 2 s
        vel = np.stack([np.cos(d["heading"]), np.sin(d["heading"])], -1) * env.uav_speed * (~d["arrived"])[:, None]
        ax.quiver(uav[:, 0], uav[:, 1], vel[:, 0] * scale, vel[:, 1] * scale, angles="xy", scale_units="xy",
                  scale=1, color="grey", width=0.004, zorder=5)
        if m:
            ax.quiver(obs[:, 0], obs[:, 1], d["obs_vel"][:, 0] * scale, d["obs_vel"][:, 1] * scale, angles="xy",
                      scale_units="xy", scale=1, color="grey", width=0.004, zorder=5)
    pad = 0.03 * max(W, L)
    ax.set_xlim(-pad, W + pad)
    ax.set_ylim(-pad, L + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def render_scene(env, env_index: int = 0, *, time_index: int | None = None, size: tuple[float, float] = (5.0, 5.0),
                 dpi: int = 80, title: str | None = None, **draw_kwargs) -> np.ndarray:
    """RGB image ``[H, W, 3]`` uint8 of environment ``env_index``.

    ``time_index=None`` draws the current state (and, with ``record_trajectories=True``,
    the trajectories flown so far in the current episode); ``time_index=t`` draws the
    recorded scene after step ``t`` of the recording (0 = the reset state, negative
    values count from the end) with the trajectories up to then. Further keyword
    arguments go to :func:`draw_scene` (``show_paths``, ``show_safety``, ...).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, dpi=dpi)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    draw_scene(ax, env, env_index, time_index=time_index, **draw_kwargs)
    if title is None:
        t = time_index if time_index is not None else int(env.step_count[env_index])
        title = f"{env.n_uavs}U{env.n_obstacles}O  t = {t * env.dt:g} s"
    ax.set_title(title)
    fig.tight_layout()
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def episode_frames(env, env_index: int = 0, **kwargs) -> list[np.ndarray]:
    """One frame per recorded snapshot of ``env.history`` (needs ``record_trajectories=True``)."""
    if not getattr(env, "history", None):
        raise ValueError("episode_frames: nothing recorded; allowed: an env built with record_trajectories=True "
                         "that has been reset and stepped")
    return [render_scene(env, env_index, time_index=t, **kwargs) for t in range(len(env.history))]


def save_episode_gif(frames_or_env, path: str | Path, *, fps: float = 5.0, env_index: int = 0, **kwargs) -> Path:
    """Write an animated GIF from a list of ``[H, W, 3]`` uint8 frames or from an env's recorded history.

    Returns the path written. Extra keyword arguments go to :func:`render_scene` when
    an environment is given.
    """
    import imageio.v2 as imageio

    if isinstance(frames_or_env, (list, tuple)):
        frames: Sequence[np.ndarray] = frames_or_env
    else:
        frames = episode_frames(frames_or_env, env_index, **kwargs)
    if not frames:
        raise ValueError("save_episode_gif: no frames; "
                         "allowed: a non-empty list of [H, W, 3] uint8 arrays or a recorded env")
    for f in frames:
        if not (isinstance(f, np.ndarray) and f.ndim == 3 and f.shape[-1] == 3 and f.dtype == np.uint8):
            raise ValueError("save_episode_gif: every frame must be an [H, W, 3] uint8 numpy array")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    imageio.mimsave(path, list(frames), format="GIF", duration=1000.0 / fps, loop=0)
    return path
