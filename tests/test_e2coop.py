"""E2Coop's step variants and the authors' test scenario (code_torchrl.envs.presets)."""
from __future__ import annotations

import math
import sys
from pathlib import Path

import pytest
import torch
from torchrl.envs.utils import step_mdp

from code_torchrl.envs import SwarmAvoidanceEnv
from code_torchrl.envs.presets import E2COOP_AUTHORS, E2CoopAuthorsEpisode, e2coop_authors_env, e2coop_authors_geometry
from code_torchrl.planners import E2CoopPolicy, make_planner
from code_torchrl.planners.e2coop import GRID, STEP_CHOICES, VARIANTS, E2CoopSteps

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))


pytestmark = pytest.mark.usefixtures("one_torch_thread")


# ---------------------------------------------------------------------- the preset
@pytest.mark.parametrize("speed", [0.0, 3.0, 8.0])
def test_preset_rebuilds_the_authors_geometry(speed):
    ep = E2CoopAuthorsEpisode.make(speed)
    ep.reset()
    env = ep.env
    pos = env.uav_pos[0]
    assert torch.allclose((pos - torch.tensor([95.0, 95.0])).norm(dim=-1), torch.full((3,), 20.0), atol=1e-4)
    angles = torch.atan2(pos[:, 1] - 95, pos[:, 0] - 95)
    assert torch.allclose(torch.sort(torch.rad2deg(angles)).values, torch.tensor([-180.0, -60.0, 60.0]), atol=1e-3) or \
        torch.allclose(torch.sort(torch.rad2deg(angles)).values, torch.tensor([-60.0, 60.0, 180.0]), atol=1e-3)
    assert torch.allclose(env.uav_heading[0], torch.full((3,), math.pi / 4), atol=1e-6)
    assert torch.allclose(env.obs_pos[0, 0], torch.tensor([180.0, 180.0]))
    h = math.radians(-135.0)
    assert torch.allclose(env.obs_vel[0, 0], speed * torch.tensor([math.cos(h), math.sin(h)]), atol=1e-5)
    assert env.uav_speed == max(speed, 5.0) and env.dt == 1.0 and env.arena == (300.0, 300.0)
    # targets: the formation slots with the virtual centre (40 m ahead of the circle's centre) at (250, 250)
    centre = torch.tensor([95.0, 95.0]) + 40.0 * torch.tensor([1.0, 1.0]) / math.sqrt(2)
    assert torch.allclose(env.waypoints[0, :, -1], pos - centre + torch.tensor([250.0, 250.0]), atol=1e-4)
    assert float(env.metric["min_dist_u2o"][0]) == pytest.approx(float((pos - 180.0).norm(dim=-1).min()), abs=1e-4)


def test_preset_bad_speed_names_the_value():
    with pytest.raises(ValueError, match=r"speed=-1\.0 is invalid; allowed: a finite number >= 0"):
        e2coop_authors_geometry(-1.0)
    with pytest.raises(ValueError, match="n_uavs=2"):
        E2CoopAuthorsEpisode(SwarmAvoidanceEnv(2, 1, n_waypoints=1), 3.0).reset()


def test_formation_rule_sends_passed_uavs_to_their_slots():
    ep = E2CoopAuthorsEpisode.make(5.0)
    ep.reset()
    env = ep.env
    ep.before_step()  # intruder ahead of everyone: the centre moves, the targets stay
    assert not bool(ep.stopped[0])
    assert torch.allclose(env.waypoints[0, :, -1], ep.targets)
    env.obs_pos = torch.tensor([[[10.0, 10.0]]])  # now behind every UAV
    ep.before_step()
    assert bool(ep.stopped[0])
    assert torch.allclose(env.waypoints[0, :, -1], ep.centre[0] + ep.offsets)
    centre = ep.centre.clone()
    ep.before_step()
    assert torch.equal(ep.centre, centre)  # stopped


# ---------------------------------------------------------------------- options
def test_variants_and_overrides():
    assert E2CoopPolicy().steps == VARIANTS["authors"] == E2CoopSteps()
    assert E2CoopPolicy().name == "e2coop"
    project = E2CoopPolicy("project")
    assert project.steps == E2CoopSteps("closing", "members", "relative", "penalised", "constricted", "heading")
    assert project.name == "e2coop[project]"
    mixed = E2CoopPolicy(pso="adaptive")
    assert (mixed.steps.pso == "adaptive" and mixed.steps.field == "authors"
            and mixed.name == "e2coop[authors:pso=adaptive]")
    assert set(STEP_CHOICES) == {"trigger", "field", "arc", "cost", "pso", "init"}


@pytest.mark.parametrize("kwargs, message", [
    ({"variant": "matlab"}, "variant='matlab' is invalid; allowed: authors | project"),
    ({"field": "image"}, "field='image' is invalid; allowed: authors | members"),
    ({"pso": "fast"}, "pso='fast' is invalid; allowed: authors | adaptive | constricted"),
])
def test_bad_option_is_one_clear_line(kwargs, message):
    with pytest.raises(ValueError, match=message.replace("|", r"\|")):
        E2CoopPolicy(**kwargs)


def _bound(speed: float = 5.0, **kwargs) -> tuple[E2CoopAuthorsEpisode, E2CoopPolicy]:
    ep = E2CoopAuthorsEpisode.make(speed)
    ep.reset()
    return ep, E2CoopPolicy(**kwargs).bind(ep.env)


def test_authors_trigger_intruder_ahead_within_start_distance_only():
    ep, planner = _bound(4.0)
    env = ep.env
    # start distance 50 + 10 + 4 = 64 m; put the intruder 60 m ahead of UAV 0 and far from the others
    ahead = env.uav_pos[0, 0] + 60.0 * torch.tensor([math.cos(math.pi / 4), math.sin(math.pi / 4)])
    env.obs_pos = ahead.view(1, 1, 2)
    env.obs_vel = torch.zeros(1, 1, 2)  # a static intruder still triggers (distance test only)
    assert planner.avoiding()[0].tolist()[0] is True
    env.obs_pos = (env.uav_pos[0, 0]
                   - 30.0 * torch.tensor([math.cos(math.pi / 4), math.sin(math.pi / 4)])).view(1, 1, 2)
    assert planner.avoiding()[0, 0].item() is False  # behind: passed
    # a swarm member 8 m away never triggers the authors' rule, but does trigger the closing one
    env.obs_pos = torch.tensor([[[290.0, 10.0]]])
    pos = env.uav_pos.clone()
    pos[0, 1] = pos[0, 0] + torch.tensor([5.0, 6.0])
    env.uav_pos = pos
    heading = env.uav_heading.clone()
    heading[0, 1] = math.atan2(-6.0, -5.0)  # flying at UAV 0
    env.uav_heading = heading
    assert not planner.avoiding().any()
    assert E2CoopPolicy(trigger="closing").bind(env).avoiding()[0, :2].any()


def test_authors_external_energy_peaks_on_the_uavs_own_contour():
    ep, planner = _bound(6.0)
    env = ep.env
    env.obs_pos = torch.tensor([[[140.0, 140.0]]])  # within reach of the field's steep part
    ctx = planner._context(torch.tensor([0]), torch.tensor([2]))
    p0 = ctx["p0"]
    on = planner._sample_window(ctx["eext"], p0[:, 0, None, None], p0[:, 1, None, None], ctx["win0"])
    peak = 1.0 / (planner.sigma * math.sqrt(2 * math.pi))  # Gaussian-derivative response of a straight step
    assert 0.6 * peak < float(on) <= 1.05 * peak
    up = torch.tensor([[140.0, 140.0]]) - p0
    off = p0 + 6.0 * up / up.norm()  # 6 m up the field: off the contour
    far = planner._sample_window(ctx["eext"], off[:, 0, None, None], off[:, 1, None, None], ctx["win0"])
    assert float(far) < 0.05 * peak


def test_authors_pso_as_run_starts_where_the_authors_code_starts():
    ep, planner = _bound(5.0, particles=400, iterations=0)
    ctx = planner._context(torch.tensor([0, 0]), torch.tensor([0, 2]))
    x = planner._initial(ctx, torch.zeros(2, 2), torch.zeros(2, 2))
    idx = (x + 1.0) * (GRID - 1) / 2 + 1.0  # grid indices 1 … 350
    assert float(idx[..., 0].min()) == pytest.approx(1.0) and float(idx[..., 0].mean()) < 2.0  # ω ≈ 0°
    # κ index ≈ atan(y/x) in degrees of the k-th UAV for the k-th avoiding one (here UAVs 0 and 1)
    pos = ep.env.uav_pos[0, :2]
    atan_deg = torch.rad2deg(torch.atan(pos[:, 1] / pos[:, 0]))
    assert torch.allclose(idx[..., 1].mean(1), atan_deg, atol=0.3)
    # no iteration: the first particle's start comes back (its cost was never evaluated)
    best = planner._pso_authors(ctx, x, adaptive=False)
    assert torch.equal(best, x[:, 0])


def test_adaptive_inertia_range():
    x = torch.rand(3, 50, 2) * 2 - 1
    w_near = E2CoopPolicy._adaptive_inertia(x, x[:, 0])
    w_far = E2CoopPolicy._adaptive_inertia(x, torch.full((3, 2), 5.0))
    assert ((w_near > 0.0) & (w_near <= 1.0)).all()
    assert (w_far > 0.99).all()  # the attractor far from every particle: f > 1, almost no damping


# ---------------------------------------------------------------------- avoidance on the authors' test
def _run(speed: float, policy) -> dict:
    ep = E2CoopAuthorsEpisode.make(speed)
    td = ep.reset()
    policy.bind(ep.env)
    for _ in range(ep.env.max_steps):
        ep.before_step()
        td = ep.env.step(policy(td))
        if bool(td.get(("next", "done")).any()):
            break
        td = step_mdp(td)
    return {k: v[0] for k, v in td.get(("next", "metrics")).items()}


@pytest.mark.parametrize("speed", [2.0, 8.0], ids=["slow", "fast"])
def test_faithful_planner_avoids_the_intruder_where_straight_flight_collides(speed):
    assert bool(_run(speed, make_planner("straight"))["collision"])
    # measured with 40 particles x 15 iterations, seed 0: min UAV-intruder 14.3 m (v = 2), 13.1 m (v = 8)
    m = _run(speed, E2CoopPolicy(particles=40, iterations=15, seed=0))
    assert not bool(m["collision"]) and bool(m["success"])
    assert float(m["min_dist_u2o"]) >= 12.0 and float(m["min_dist_u2u"]) >= 20.0
    assert float(m["energy"].sum()) < 15.0


def test_bench_runs_and_rejects_bad_variants(capsys):
    import e2coop_authors

    payload = e2coop_authors.main(["--variants", "authors", "--speeds", "3", "--seeds", "1", "--particles", "10",
                                   "--iterations", "2"])
    summary = payload["summary"]["authors"]["0–4"]
    assert summary["runs"] == 1 and summary["planning_ms_p50"] > 0
    assert "| 0–4 | authors |" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="variant 'octave' is invalid; allowed: authors | project"):
        e2coop_authors.main(["--variants", "octave"])
    with pytest.raises(SystemExit,
                       match="option 'colision_weight' of 'project:colision_weight=0' is invalid; allowed: "):
        e2coop_authors.main(["--variants", "project:colision_weight=0"])
    with pytest.raises(SystemExit, match=r"speeds \[-2.0\] are invalid"):
        e2coop_authors.main(["--speeds", "-2"])


def test_authors_constants_are_the_scripts():
    assert E2COOP_AUTHORS["intruder_start"] == (180.0, 180.0) and E2COOP_AUTHORS["radius"] == 20.0
    env = e2coop_authors_env(10.0, uav_speed=10.0)
    assert env.uav_speed == 10.0 and env.n_waypoints == 1


def test_every_combination_of_step_variants_plans_valid_actions():
    import itertools

    for combo in itertools.product(*STEP_CHOICES.values()):
        ep = E2CoopAuthorsEpisode.make(8.0)
        td = ep.reset()
        ep.env.obs_pos = torch.tensor([[[140.0, 140.0]]])  # within every trigger's reach
        planner = E2CoopPolicy(particles=6, iterations=2, **dict(zip(STEP_CHOICES, combo))).bind(ep.env)
        for _ in range(2):
            td = planner(td)
            action = td.get(("agents", "action"))
            assert planner.last_planned > 0, combo
            assert torch.isfinite(action).all() and action.abs().max() <= 1.0, combo
            td = step_mdp(ep.env.step(td))


def test_centre_step_moves_the_virtual_centre_and_the_planners_trail():
    # the authors' centre: one UAV step (here 10 m) first, then 5 m per step
    ep = E2CoopAuthorsEpisode.make(10.0, centre_step=5.0)
    ep.reset()
    c0 = ep.centre.clone()
    ep.before_step()
    ep.before_step()
    assert float((ep.centre - c0).norm()) == pytest.approx(15.0, abs=1e-4)
    planner = E2CoopPolicy(centre_step=5.0).bind(ep.env)
    ep.env.step_count = torch.full_like(ep.env.step_count, 2)  # the planner's 1-based step 3: three trail sources
    pos, inten, _ = planner._authors_sources(torch.zeros(1, dtype=torch.long))
    trail = pos[0, 1:][inten[0, 1:] > 0]
    assert trail.shape[0] == 3
    gaps = (trail[1:] - trail[:-1]).norm(dim=-1)
    assert gaps.tolist() == pytest.approx([10.0, 5.0], abs=1.5)  # pixel rounding
    with pytest.raises(ValueError, match="centre_step=-2.0 is invalid"):
        E2CoopPolicy(centre_step=-2.0)
    with pytest.raises(ValueError, match="centre_step=-1.0 is invalid"):
        E2CoopAuthorsEpisode.make(3.0, centre_step=-1.0)


def test_bench_splits_energy_and_reversals_at_the_pass():
    import e2coop_authors

    payload = e2coop_authors.main(["--variants", "authors", "--speeds", "8", "--seeds", "1", "--particles", "40",
                                   "--iterations", "15"])
    run = payload["runs"]["authors"][0]
    assert 0 < run["steps_avoidance"] < run["steps"]
    assert run["energy_avoidance"] <= run["energy"] + 1e-6
    assert run["reversals_avoidance"] <= run["reversals"]
    turns = torch.tensor(run["turns_deg"])
    assert turns.shape == (run["steps"], 3)
    assert float(turns.abs().sum()) == pytest.approx(math.degrees(run["energy"]), rel=1e-3)
    with pytest.raises(SystemExit, match="centre_step=-3.0 is invalid"):
        e2coop_authors.main(["--centre-step", "-3"])


def test_authors_steps_hold_slow_and_avoid_as_the_script_does():
    # v = 3: the slot is exactly 5 m ahead after the centre's first move, so every UAV holds
    ep = E2CoopAuthorsEpisode.make(3.0, steps="authors")
    ep.reset()
    env = ep.env
    assert ep.centre_step == E2COOP_AUTHORS["formation_step"] == 5.0
    p0 = env.uav_pos.clone()
    ep.before_step()
    assert torch.equal(env.uav_speed_scale, torch.zeros(1, 3))
    td = ep.env.observe()
    td.set(("agents", "action"), env.path_following_action())
    env.step(td)
    assert torch.equal(env.uav_pos, p0)
    ep.before_step()  # now 10 m behind the slot: 5 m steps (the env's step at v = 3)
    assert torch.equal(env.uav_speed_scale, torch.ones(1, 3))
    # v = 10: 5 m steps (scale 0.5) for the UAVs that do not avoid, the full 10 m for the one that does
    ep = E2CoopAuthorsEpisode.make(10.0, steps="authors")
    ep.reset()
    env = ep.env
    ep.before_step()
    assert torch.allclose(env.uav_speed_scale, torch.full((1, 3), 0.5))
    # within 50 + 10 + 10, ahead of UAV 2 only
    near = env.uav_pos[0, 2] + 60.0 * torch.tensor([1.0, 1.0]) / math.sqrt(2)
    env.obs_pos = near.view(1, 1, 2)
    ep.before_step()
    d = (env.uav_pos[0] - near).norm(dim=-1)
    assert torch.allclose(env.uav_speed_scale[0], torch.where(d <= 70.0, 1.0, 0.5))
    assert bool((d <= 70.0).any()) and not bool((d <= 70.0).all())
    with pytest.raises(ValueError, match="steps='planner' is invalid; allowed: env | authors"):
        E2CoopAuthorsEpisode.make(3.0, steps="planner")
    with pytest.raises(ValueError, match="steps='authors' needs formation=True"):
        E2CoopAuthorsEpisode.make(3.0, steps="authors", formation=False)


def test_bench_uav_steps_env_keeps_one_speed():
    import e2coop_authors

    args = ["--variants", "authors", "--speeds", "8", "--seeds", "1", "--particles", "20", "--iterations", "3"]
    env_rule = e2coop_authors.main(args + ["--uav-steps", "env"])
    authors_rule = e2coop_authors.main(args)
    assert authors_rule["args"]["uav_steps"] == "authors" and env_rule["args"]["uav_steps"] == "env"
    # the authors' UAVs that do not avoid fly 5 m per step, so their run takes more steps than the env's 8 m ones
    assert authors_rule["runs"]["authors"][0]["steps"] > env_rule["runs"]["authors"][0]["steps"]
    with pytest.raises(SystemExit, match="--uav-steps authors needs the formation rule"):
        e2coop_authors.main(["--no-formation"])
