"""SwarmAvoidanceEnv: specs, configuration errors, swept collisions, scenario difficulty, rendering."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from code_torchrl.envs import METRIC_KEYS, SwarmAvoidanceEnv
from code_torchrl.envs.physics import swept_distance
from code_torchrl.envs.render import render_scene, save_episode_gif

SCENARIOS = [(1, 1), (2, 1), (3, 2), (5, 3)]


# ----------------------------------------------------------------------------- specs and keys
@pytest.mark.parametrize("B", [1, 64])
@pytest.mark.parametrize("n,m", SCENARIOS)
def test_check_env_specs(n, m, B):
    env = SwarmAvoidanceEnv(n, m, batch_size=B, seed=0)
    check_env_specs(env, seed=0)


@pytest.mark.parametrize("n,m", [(3, 2), (2, 0), (1, 0)])
def test_keys_shapes_dtypes(n, m):
    B, V = 4, n + m
    env = SwarmAvoidanceEnv(n, m, batch_size=B, seed=1)
    assert (env.n_uavs, env.n_obstacles, env.n_objects, env.state_dim) == (n, m, V, 6 * n + 4 * m)
    td = env.reset()
    td["agents", "action"] = torch.zeros(B, n, 1)
    nxt = env.step(td)["next"]
    for out in (td, nxt):
        assert out["agents", "observation"].shape == (B, n, V, 4, 2)
        assert out["agents", "observation"].dtype == torch.float32
        assert out["agents", "observation"].is_contiguous()
        assert out["agents", "visible"].shape == (B, n, V) and out["agents", "visible"].dtype == torch.bool
        assert bool(out["agents", "visible"][..., 0].all())  # the ego row is always sensed
        assert out["state"].shape == (B, 6 * n + 4 * m)
        for key in ("done", "terminated", "truncated"):
            assert out[key].shape == (B, 1) and out[key].dtype == torch.bool
        assert set(out["metrics"].keys()) == set(METRIC_KEYS)
    assert nxt["agents", "reward"].shape == (B, n, 1)
    assert nxt["agents", "individual_reward"].shape == (B, n, 1)
    # the team reward is shared
    assert torch.equal(nxt["agents", "reward"], nxt["agents", "reward"][:, :1].expand(B, n, 1))
    assert env.path_following_action().shape == (B, n, 1)


@pytest.mark.parametrize("B,scalar", [(8, False), (256, False), (1, False), (1, True)])
def test_outputs_are_never_written_again(B, scalar):
    """Tensors handed out (kept by rollouts and buffers) keep their values after later steps and resets."""
    env = SwarmAvoidanceEnv(3, 2, batch_size=B, seed=2)
    env.use_scalar_step = scalar
    td = env.reset()
    kept = []
    for _ in range(15):
        td["agents", "action"] = env.path_following_action()
        td, td_ = env.step_and_maybe_reset(td)
        kept.append((td["next"], td["next"].clone()))
        td = td_
    for live, frozen in kept:
        assert (live == frozen).all()


def test_observation_layout_and_normalisation():
    env = SwarmAvoidanceEnv(2, 1, batch_size=1, seed=0, fov_deg=360.0)
    env.reset()
    env.uav_pos = torch.tensor([[[60.0, 150.0], [60.0, 180.0]]])
    env.uav_heading = torch.tensor([[0.0, 0.0]])
    env.obs_pos = torch.tensor([[[110.0, 150.0]]])
    env.obs_vel = torch.tensor([[[-5.0, 0.0]]])
    td = env.observe()
    obs = td["agents", "observation"][0]
    W, L = env.arena
    # UAV 0: row 0 ego, row 1 the other UAV, row 2 the obstacle
    assert torch.allclose(obs[0, 0, 0], torch.tensor([60.0 / W, 150.0 / L]), atol=1e-6)
    assert torch.allclose(obs[0, 0, 1], torch.tensor([1.0, 0.0]), atol=1e-6)  # velocity / UAV speed
    target = env.waypoints[0, 0, 0]
    assert torch.allclose(obs[0, 0, 2], (target - torch.tensor([60.0, 150.0])) / torch.tensor([W, L]), atol=1e-6)
    assert torch.allclose(obs[0, 0, 3].norm(), torch.tensor(1.0), atol=1e-6)  # unit direction of the path segment
    assert torch.allclose(obs[0, 1, 0], torch.tensor([0.0, 30.0]) / env.sensing_range, atol=1e-6)
    assert torch.allclose(obs[0, 2, 0], torch.tensor([50.0, 0.0]) / env.sensing_range, atol=1e-6)
    assert torch.allclose(obs[0, 2, 1], torch.tensor([-0.5, 0.0]), atol=1e-6)
    assert (obs[:, 1:, 2:] == 0).all()  # target and original velocity only for the ego


def test_invisible_rows_are_zero():
    env = SwarmAvoidanceEnv(1, 2, batch_size=1, seed=0, fov_deg=90.0)
    env.reset()
    env.uav_pos = torch.tensor([[[100.0, 100.0]]])
    env.uav_heading = torch.tensor([[0.0]])
    env.obs_pos = torch.tensor([[[150.0, 100.0], [50.0, 100.0]]])  # ahead, behind
    env.obs_vel = torch.zeros(1, 2, 2)
    td = env.observe()
    vis, obs = td["agents", "visible"][0, 0], td["agents", "observation"][0, 0]
    assert vis.tolist() == [True, True, False]
    assert (obs[2] == 0).all() and (obs[1] != 0).any()


# ----------------------------------------------------------------------------- configuration errors
BAD = [
    (dict(n_uavs=0), "n_uavs=0 is invalid; allowed: an integer >= 1"),
    (dict(n_uavs=-2), "n_uavs=-2 is invalid; allowed: an integer >= 1"),
    (dict(n_obstacles=-1), "n_obstacles=-1 is invalid; allowed: an integer >= 0"),
    (dict(d_obs=0.0), "d_obs=0.0 is invalid; allowed: a finite number > 0"),
    (dict(d_obs=-3.0), "d_obs=-3.0 is invalid; allowed: a finite number > 0"),
    (dict(fov_deg=0.0), "fov_deg=0.0 is invalid; allowed: a number in (0, 360]"),
    (dict(fov_deg=361.0), "fov_deg=361.0 is invalid; allowed: a number in (0, 360]"),
    (dict(max_turn_deg=0.0), "max_turn_deg=0.0 is invalid; allowed: a number in (0, 180]"),
    (dict(max_turn_deg=200.0), "max_turn_deg=200.0 is invalid; allowed: a number in (0, 180]"),
    (dict(dt=0.0), "dt=0.0 is invalid; allowed: a finite number > 0"),
    (dict(dt=-1.0), "dt=-1.0 is invalid; allowed: a finite number > 0"),
    (dict(reward="median"), "reward='median' is invalid; allowed: ave | min"),
    (dict(reward_direction="north"), "reward_direction='north' is invalid; allowed: target | original"),
    (dict(batch_size=0), "batch_size=(0,) is invalid; allowed: a single positive integer"),
]


@pytest.mark.parametrize("kwargs,message", BAD)
def test_bad_configuration_raises_one_line(kwargs, message):
    with pytest.raises(ValueError) as info:
        SwarmAvoidanceEnv(**kwargs)
    text = str(info.value)
    assert message in text and "\n" not in text


def test_nan_action_raises_and_out_of_range_is_clamped():
    env = SwarmAvoidanceEnv(2, 1, batch_size=3, seed=0)
    td = env.reset()
    td["agents", "action"] = torch.tensor([[[0.0], [float("nan")]]] * 3)
    with pytest.raises(ValueError, match="NaN or inf"):
        env.step(td)
    td["agents", "action"] = torch.full((3, 2, 1), float("inf"))
    with pytest.raises(ValueError, match="NaN or inf"):
        env.step(td)
    a, b = SwarmAvoidanceEnv(2, 1, batch_size=3, seed=4), SwarmAvoidanceEnv(2, 1, batch_size=3, seed=4)
    ta, tb = a.reset(), b.reset()
    ta["agents", "action"] = torch.tensor([[[5.0], [-7.0]]] * 3)
    tb["agents", "action"] = torch.tensor([[[1.0], [-1.0]]] * 3)
    assert (a.step(ta)["next"] == b.step(tb)["next"]).all()


@pytest.mark.parametrize("B", [1, 4])  # B = 1 takes the scalar step path, B > 1 the batched one
@pytest.mark.parametrize("extra", [1, -1])
def test_action_of_the_wrong_shape_raises_one_line(B, extra):
    from tensordict import TensorDict

    n = 3
    env = SwarmAvoidanceEnv(n, 2, batch_size=B, seed=0)
    td = env.reset().exclude("agents")
    td["agents"] = TensorDict({"action": torch.zeros(B, n + extra, 1)}, batch_size=[B])
    with pytest.raises(ValueError, match=rf"has shape \[{B}, {n + extra}, 1\]; allowed: \[{B}, {n}, 1\]"):
        env.step(td)


# ----------------------------------------------------------------------------- swept collisions
def _crossing():
    """Two points that pass 5 m apart mid-step but are 11.2 m apart at both step ends."""
    p_a, v_a = torch.tensor([100.0, 100.0]), torch.tensor([10.0, 0.0])
    p_b, v_b = torch.tensor([110.0, 105.0]), torch.tensor([-10.0, 0.0])
    return p_a, v_a, p_b, v_b


def test_swept_distance_sees_a_crossing_the_step_ends_miss():
    p_a, v_a, p_b, v_b = _crossing()
    swept = swept_distance(p_a, v_a, p_b, v_b, 1.0)
    assert torch.isclose(swept, torch.tensor(5.0))
    start, end = (p_a - p_b).norm(), (p_a + v_a - p_b - v_b).norm()
    assert start > 10 and end > 10  # a check at the step ends alone would report no collision


@pytest.mark.parametrize("other", ["uav", "obstacle"])
def test_env_reports_a_crossing_collision(other):
    p_a, v_a, p_b, v_b = _crossing()
    if other == "uav":
        env = SwarmAvoidanceEnv(2, 0, batch_size=1, seed=0, fov_deg=360.0)
    else:
        env = SwarmAvoidanceEnv(1, 1, batch_size=1, seed=0, obstacle_speed=10.0)
    td = env.reset()
    if other == "uav":
        env.uav_pos = torch.stack([p_a, p_b]).unsqueeze(0)
        env.uav_heading = torch.tensor([[0.0, math.pi]])
        env.waypoints = torch.tensor([[[[250.0, 100.0]] * 3, [[250.0, 105.0]] * 3]])  # far ahead
    else:
        env.uav_pos = p_a.view(1, 1, 2)
        env.uav_heading = torch.tensor([[0.0]])
        env.obs_pos = p_b.view(1, 1, 2)
        env.obs_vel = v_b.view(1, 1, 2)
        env.waypoints = torch.tensor([[[[250.0, 100.0]] * 3]])
    before = torch.cat([env.uav_pos, env.obs_pos], 1)[0]
    td["agents", "action"] = torch.zeros(1, env.n_uavs, 1)
    nxt = env.step(td)["next"]
    after = torch.cat([env.uav_pos, env.obs_pos], 1)[0]
    assert (before[0] - before[1]).norm() > 10 and (after[0] - after[1]).norm() > 10
    assert bool(nxt["terminated"]) and bool(nxt["metrics", "collision"])
    key = "min_dist_u2u" if other == "uav" else "min_dist_u2o"
    assert abs(float(nxt["metrics", key]) - 5.0) < 1e-3
    assert float(nxt["agents", "reward"][0, 0, 0]) < -5  # r_collide


@pytest.mark.parametrize("B", [1, 3])  # B = 1: the scalar kernel, B = 3: the batched one
def test_uav_speed_scale_scales_each_step_and_its_swept_checks(B):
    def head_on(scale):
        """A UAV at (100, 100) heading east, an obstacle 25 m ahead coming at 10 m/s; one step."""
        env = SwarmAvoidanceEnv(1, 1, batch_size=B, seed=0, obstacle_speed=10.0)
        td = env.reset()
        assert torch.equal(env.uav_speed_scale, torch.ones(B, 1))
        env.uav_pos = torch.tensor([[[100.0, 100.0]]])
        env.uav_heading = torch.zeros(1, 1)
        env.obs_pos = torch.tensor([[[125.0, 100.0]]])
        env.obs_vel = torch.tensor([[[-10.0, 0.0]]])
        env.waypoints = torch.tensor([[[[250.0, 100.0]] * 3]])
        if scale is not None:
            env.uav_speed_scale = torch.full((B, 1), scale)
        td["agents", "action"] = torch.zeros(B, 1, 1)
        return env, env.step(td)["next"]

    env, full = head_on(None)
    assert env.uav_speed * env.dt == 10.0 and env.d_obs > 5.0
    assert float(full["metrics", "min_dist_u2o"].max()) == pytest.approx(5.0, abs=1e-4)  # 10 m each: 5 m apart
    assert bool(full["metrics", "collision"].all())
    for scale, gap in ((0.0, 15.0), (0.5, 10.0)):
        env, nxt = head_on(scale)
        assert torch.allclose(env.uav_pos[..., 0], torch.full((B, 1), 100.0 + 10.0 * scale))
        assert torch.allclose(nxt["metrics", "path_length"], torch.full((B, 1), 10.0 * scale))
        assert torch.allclose(nxt["metrics", "min_dist_u2o"], torch.full((B,), gap), atol=1e-4)
        assert bool(nxt["metrics", "collision"].any()) == (gap < env.d_obs)
        assert torch.equal(env.uav_speed_scale, torch.full((B, 1), scale))
    env.reset()
    assert torch.equal(env.uav_speed_scale, torch.ones(B, 1))  # a new episode flies the env's speed
    with pytest.raises(ValueError, match=r"uav_speed_scale=.*-1.0.* is invalid; allowed: finite numbers >= 0"):
        env.uav_speed_scale = torch.full((B, 1), -1.0)


# ----------------------------------------------------------------------------- waypoints, arrival, episodes
def test_arrived_uavs_hover_and_leave_the_checks():
    env = SwarmAvoidanceEnv(2, 0, batch_size=1, seed=3)
    td = env.reset()
    arrived_at = None
    for t in range(60):
        a = env.path_following_action()
        a[:, 1] = 0.3  # UAV 1 circles, UAV 0 flies home
        td["agents", "action"] = a
        pos_before = env.uav_pos.clone()
        td = env.step(td)
        if arrived_at is not None:
            assert torch.equal(env.uav_pos[0, 0], pos_before[0, 0])  # hovering
            assert not bool(td["next", "agents", "visible"][0, 1, 1])  # not sensed any more
            assert float(td["next", "agents", "individual_reward"][0, 0, 0]) == 1.0
        if bool(env.arrived[0, 0]) and arrived_at is None:
            arrived_at = t
        if bool(td["next", "done"]):
            break
        td = env.step_mdp(td)
    assert arrived_at is not None


@pytest.mark.parametrize("n,m", [(2, 1), (3, 2)])
def test_straight_flight_collides_mostly(n, m):
    env = SwarmAvoidanceEnv(n, m, batch_size=256, seed=7)
    collided = _first_episode(env, "collision")
    assert collided.float().mean() >= 0.8


@pytest.mark.parametrize("n", [1, 3, 5])
def test_straight_flight_without_obstacles_always_arrives(n):
    env = SwarmAvoidanceEnv(n, 0, batch_size=128, seed=8)
    assert bool(_first_episode(env, "success").all())


def _first_episode(env, key):
    td = env.reset()
    B = env.batch_size[0]
    out = torch.zeros(B, dtype=torch.bool)
    seen = torch.zeros(B, dtype=torch.bool)
    for _ in range(env.max_steps):
        td["agents", "action"] = env.path_following_action()
        td = env.step(td)
        done = td["next", "done"].squeeze(-1) & ~seen
        out = torch.where(done, td["next", "metrics", key], out)
        seen |= done
        if bool(seen.all()):
            return out
        td = env.step_mdp(td)
    raise AssertionError("episodes did not finish")


def test_truncation_at_max_steps():
    env = SwarmAvoidanceEnv(1, 0, batch_size=2, seed=0, max_steps=5)
    td = env.reset()
    for t in range(5):
        td["agents", "action"] = torch.full((2, 1, 1), 1.0)  # turn in circles
        td = env.step(td)
        assert bool(td["next", "truncated"].all()) == (t == 4)
        td = env.step_mdp(td)
    assert not bool(td["terminated"].any())


def test_rollout_break_when_all_done_freezes_finished_envs():
    """rollout(break_when_all_done=True) passes "_step": finished environments keep their final metrics."""
    env = SwarmAvoidanceEnv(2, 1, batch_size=8, seed=5)
    r = env.rollout(60, break_when_any_done=False, break_when_all_done=True)
    done = r["next", "done"].squeeze(-1)
    first = done.float().argmax(1)
    steps = r["next", "metrics", "steps"][torch.arange(8), first]
    assert torch.equal(steps, first + 1)
    assert torch.equal(env.step_count, steps)  # nobody advanced past its end


# ----------------------------------------------------------------------------- rendering
def test_render_returns_rgb_image_and_time_index():
    env = SwarmAvoidanceEnv(3, 2, batch_size=2, seed=0, record_trajectories=True)
    td = env.reset()
    for _ in range(4):
        td["agents", "action"] = env.path_following_action()
        td = env.step_mdp(env.step(td))
    img = env.render(env_index=1)
    assert img.ndim == 3 and img.shape[2] == 3 and img.dtype == np.uint8 and img.std() > 0
    early = env.render(time_index=1, dpi=40)
    assert early.shape[2] == 3 and early.dtype == np.uint8
    with pytest.raises(ValueError, match="time_index"):
        env.render(time_index=99)
    plain = SwarmAvoidanceEnv(2, 1, seed=0)
    plain.reset()
    assert render_scene(plain, dpi=30).dtype == np.uint8


def test_gif_writer(tmp_path):
    import imageio.v2 as imageio
    from PIL import Image

    env = SwarmAvoidanceEnv(2, 1, batch_size=1, seed=0, record_trajectories=True)
    td = env.reset()
    for _ in range(3):
        td["agents", "action"] = env.path_following_action()
        td = env.step_mdp(env.step(td))
    path = save_episode_gif(env, tmp_path / "episode.gif", fps=4, dpi=30)
    frames = imageio.mimread(path)
    assert len(frames) == 4
    with Image.open(path) as im:
        assert im.format == "GIF" and im.n_frames == 4
    two = [np.zeros((8, 8, 3), np.uint8), np.full((8, 8, 3), 200, np.uint8)]  # (identical frames get merged)
    path2 = save_episode_gif(two, tmp_path / "two.gif")
    assert len(imageio.mimread(path2)) == 2
