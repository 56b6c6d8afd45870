"""The one-step safety shield (``models.OneStepShield``, ``train.shield``, ``code-eval policies=[shield:PATH]``)."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_module
from tensordict import TensorDict

from code_torchrl.config import ConfigError, validate
from code_torchrl.envs import SwarmAvoidanceEnv
from code_torchrl.models import OneStepShield
from code_torchrl.planners import ActorPolicy
from code_torchrl.train import Trainer

sys.path.insert(0, str(Path(__file__).parent))
from _checkpoints import write_untrained_checkpoint  # noqa: E402
from test_env_regression import random_state  # noqa: E402


def _shielded(env: SwarmAvoidanceEnv, state, action: torch.Tensor, buffer: float = 1.0):
    shield = OneStepShield(env.rules, env.n_uavs, env.n_obstacles, buffer=buffer)
    td = TensorDict({("agents", "observation"): env.rules.observe(state).observation,
                     ("agents", "action"): action.unsqueeze(-1).clone()}, batch_size=action.shape[:1])
    margin = shield.margins(td["agents", "observation"],
                            torch.cat([action.unsqueeze(-1), shield.turns.expand(*action.shape, -1)], -1))
    return shield(td)["agents", "action"][..., 0], margin, shield


def test_safe_actions_pass_and_unsafe_ones_turn_to_a_collision_free_step():
    # one UAV that senses everything: the shield's prediction is then exact
    env = SwarmAvoidanceEnv(n_uavs=1, n_obstacles=3, fov_deg=360.0, sensing_range=1000.0, batch_size=[1])
    state = random_state(env.rules, 1, 3, 2, 2048, torch.Generator().manual_seed(0))
    state.arrived[:] = False
    action = 2 * torch.rand(2048, 1, generator=torch.Generator().manual_seed(1)) - 1
    out, margin, shield = _shielded(env, state, action)
    _, before = env.rules.step(state, action)
    _, after = env.rules.step(state, out)
    kept = margin[..., 0] >= 1.0  # [B, 1]: the actor's action keeps the buffer
    assert torch.equal(out[kept], action[kept])
    assert shield.last_overridden == int((~kept).sum()) > 0
    avoidable = (margin >= 1.0).any(-1).squeeze(-1)
    assert bool(before.collision[avoidable].any())  # the test has collisions to avoid
    assert not bool(after.collision[avoidable].any())
    assert bool((after.min_dist_u2o[avoidable] >= env.rules.d_obs + 1.0 - 1e-3).all())


def test_the_shield_turns_as_little_as_it_can():
    env = SwarmAvoidanceEnv(n_uavs=1, n_obstacles=3, fov_deg=360.0, sensing_range=1000.0, batch_size=[1])
    state = random_state(env.rules, 1, 3, 2, 512, torch.Generator().manual_seed(2))
    state.arrived[:] = False
    action = torch.zeros(512, 1)
    out, margin, shield = _shielded(env, state, action)
    changed = out != action
    safe = margin[..., 1:] >= 1.0
    nearest = torch.where(safe, shield.turns.abs(), torch.inf).amin(-1)  # the smallest safe turn on the grid
    has_safe = safe.any(-1)
    assert torch.equal(out.abs()[changed & has_safe], nearest[changed & has_safe])


def test_other_turns_checks_the_worst_turn_of_each_sensed_uav():
    # two UAVs that sense each other, no obstacle: the margin is the nearest swept approach over the other's turns
    env = SwarmAvoidanceEnv(n_uavs=2, n_obstacles=0, fov_deg=360.0, sensing_range=1000.0, batch_size=[1])
    rules, k = env.rules, 5
    state = random_state(rules, 2, 0, 2, 256, torch.Generator().manual_seed(3))
    state.arrived[:] = False
    observation = rules.observe(state).observation
    candidates = torch.linspace(-1.0, 1.0, 7).expand(256, 2, 7)
    margin = OneStepShield(rules, 2, 0, other_turns=k).margins(observation, candidates)  # [B, 2, 7]
    active = torch.ones(256, 1, dtype=torch.bool)
    expected = torch.full((256, 2, 7), torch.inf)
    for ego, other in ((0, 1), (1, 0)):
        for j, a in enumerate(candidates[0, 0]):
            _, _, v_ego = rules._fly(state.uav_heading[:, ego:ego + 1], a.expand(256, 1), active)
            for t in torch.linspace(-1.0, 1.0, k):
                _, _, v_other = rules._fly(state.uav_heading[:, other:other + 1], t.expand(256, 1), active)
                d = rules.swept(state.uav_pos[:, ego], v_ego[:, 0], state.uav_pos[:, other], v_other[:, 0])
                expected[:, ego, j] = torch.minimum(expected[:, ego, j], d - rules.d_v2v)
    assert torch.allclose(margin, expected, atol=1e-3)
    straight = OneStepShield(rules, 2, 0).margins(observation, candidates)
    assert bool((margin <= straight + 1e-4).all()) and bool((margin < straight - 1e-2).any())


def test_where_no_turn_is_safe_from_the_others_worst_turn_the_constant_velocity_check_decides():
    env = SwarmAvoidanceEnv(n_uavs=3, n_obstacles=2, fov_deg=360.0, sensing_range=1000.0, batch_size=[1])
    state = random_state(env.rules, 3, 2, 2, 1024, torch.Generator().manual_seed(4))
    state.arrived[:] = False
    observation = env.rules.observe(state).observation
    action = (2 * torch.rand(1024, 3, 1, generator=torch.Generator().manual_seed(5)) - 1)
    cautious = OneStepShield(env.rules, 3, 2, other_turns=5)
    plain = OneStepShield(env.rules, 3, 2)
    out, _ = cautious.correct(observation, action)
    reference, _ = plain.correct(observation, action)
    grid = torch.cat([action, cautious.turns.expand(1024, 3, -1)], -1)
    worst_safe = (cautious.margins(observation, grid) >= cautious.buffer).any(-1)  # [B, n]
    assert bool(worst_safe.any()) and bool((~worst_safe).any())
    assert torch.equal(out[~worst_safe], reference[~worst_safe])
    flown = torch.cat([out, cautious.turns.expand(1024, 3, -1)], -1)
    assert bool((cautious.margins(observation, flown)[..., 0][worst_safe] >= cautious.buffer).all())


def test_bad_shield_settings_are_one_line_errors(tmp_path):
    env = SwarmAvoidanceEnv(n_uavs=2, n_obstacles=1, batch_size=[1])
    with pytest.raises(ValueError, match="candidates=1 is invalid"):
        OneStepShield(env.rules, 2, 1, candidates=1)
    with pytest.raises(ValueError, match="buffer=-1.0 is invalid"):
        OneStepShield(env.rules, 2, 1, buffer=-1.0)
    with pytest.raises(ValueError, match="other_turns=0 is invalid"):
        OneStepShield(env.rules, 2, 1, other_turns=0)
    with initialize_config_module(config_module="code_torchrl.conf", version_base="1.3"):
        cfg = compose("config", overrides=["train.shield_buffer=-2"])
        turns = compose("config", overrides=["train.shield_other_turns=0"])
        coma = compose("config", overrides=["algo=coma", "train.shield=true", f"run_dir={tmp_path}",
                                            "train.num_envs=2", "train.eval_episodes=2"])
    with pytest.raises(ConfigError, match="train.shield_buffer=-2.0 is invalid"):
        validate(cfg)
    with pytest.raises(ConfigError, match="train.shield_other_turns=0 is invalid"):
        validate(turns)
    with pytest.raises(ConfigError, match="train.shield=true needs a continuous actor; algo=coma"):
        Trainer(coma)


def test_a_shielded_run_collects_and_evaluates_through_the_shield(tmp_path):
    with initialize_config_module(config_module="code_torchrl.conf", version_base="1.3"):
        cfg = compose("config", overrides=["env=3u2o", "train.shield=true", f"run_dir={tmp_path}",
                                           "train.num_envs=2", "train.eval_episodes=2"])
    trainer = Trainer(cfg)
    for policy in (trainer.learner.policy, trainer.learner.eval_policy):
        assert isinstance(policy[-1], OneStepShield)
        assert policy[-1].rules.d_obs == cfg.env.d_obs


def test_code_eval_flies_a_checkpoint_through_the_shield(tmp_path):
    ckpt = write_untrained_checkpoint(tmp_path / "checkpoint.pt", env="3u2o")
    policy = ActorPolicy.from_checkpoint(str(ckpt), shield_buffer=2.0, shield_other_turns=3)
    assert policy.needs_env
    env = SwarmAvoidanceEnv(n_uavs=3, n_obstacles=2, batch_size=[4])
    policy.bind(env)
    assert isinstance(policy.module[-1], OneStepShield) and policy.module[-1].buffer == 2.0
    assert policy.module[-1].other_turns == 3
    assert not ActorPolicy.from_checkpoint(str(ckpt)).needs_env


def test_the_shield_writes_its_proposal_what_it_changed_and_who_decided():
    from code_torchrl.models import SHIELD_KEYS

    env = SwarmAvoidanceEnv(n_uavs=3, n_obstacles=2, batch_size=[64], seed=5)
    td = env.reset()
    proposal = torch.rand(64, 3, 1) * 2.4 - 1.2  # partly outside the box: the proposal is kept clamped
    td["agents", "action"] = proposal.clone()
    out = OneStepShield.for_env(env, buffer=30.0)(td)
    changed = out[SHIELD_KEYS["changed"]]
    assert changed.dtype == torch.bool and changed.shape == (64, 3, 1) and bool(changed.any())
    torch.testing.assert_close(out[SHIELD_KEYS["proposed"]], proposal.clamp(-1, 1))
    assert bool(out[SHIELD_KEYS["deciding"]].all())  # nobody has arrived at the reset
    kept = ~changed
    assert torch.equal(out["agents", "action"][kept], proposal[kept])
    assert not torch.equal(out["agents", "action"][changed], proposal.clamp(-1, 1)[changed])


def test_the_shields_share_counts_changed_decisions_of_each_first_episode():
    from code_torchrl.evaluation import SHIELD_COUNTS, shield_counts, shield_share
    from code_torchrl.models import SHIELD_KEYS

    # two rows, three steps, two UAVs; row 0 ends after step 1 (its step 2 belongs to the next episode)
    changed = torch.tensor([[[1, 0], [0, 0], [1, 1]], [[0, 0], [1, 0], [0, 0]]], dtype=torch.bool).unsqueeze(-1)
    deciding = torch.tensor([[[1, 1], [1, 0], [1, 1]], [[1, 1], [1, 1], [1, 1]]], dtype=torch.bool).unsqueeze(-1)
    proposed = torch.zeros(2, 3, 2, 1)
    action = torch.where(changed, torch.tensor(0.5), proposed)
    steps = TensorDict({SHIELD_KEYS["changed"]: changed, SHIELD_KEYS["deciding"]: deciding,
                        SHIELD_KEYS["proposed"]: proposed, ("agents", "action"): action}, batch_size=[2, 3])
    valid = torch.tensor([[True, True, False], [True, True, True]])
    counts = shield_counts(steps, valid)
    assert list(counts) == list(SHIELD_COUNTS)
    assert counts["shield_changed"].tolist() == [1, 1] and counts["shield_decisions"].tolist() == [3, 6]
    assert counts["shield_correction"].tolist() == [0.5, 0.5]
    assert shield_share(*counts.values()) == {"shield_share": 2 / 9, "shield_change": 0.5}
    assert shield_counts(TensorDict({("agents", "action"): action}, batch_size=[2, 3]), valid) is None


def test_any_planner_flies_through_the_shield_in_code_eval_with_its_share(tmp_path):
    from code_torchrl.evaluate import EvalError, run_evaluation
    from test_eval import eval_cfg

    cfg = eval_cfg(tmp_path, "policies=[straight,shield:straight]", "episodes=8", "batch_envs=8", "shield_buffer=6")
    results = run_evaluation(cfg)["results"]
    plain, shielded = results["straight"], results["straight+shield"]
    assert "shield_share" not in plain and 0.0 < shielded["shield_share"] < 1.0 and shielded["shield_change"] > 0.0
    assert shielded["success_rate"] > plain["success_rate"]  # the straight path collides in every episode alone
    table = (tmp_path / "table.md").read_text().splitlines()
    assert table[2].endswith("| – |") and f"{shielded['shield_share']:.2%}" in table[3]
    with pytest.raises(EvalError, match="policy 'last:straight' is invalid: last: names a checkpoint's final actor"):
        run_evaluation(eval_cfg(tmp_path / "x", "policies=[last:straight]", "episodes=2"))


def test_shield_feedback_replays_the_proposal_with_its_penalty_and_keeps_the_target():
    from code_torchrl.models import SHIELD_KEYS
    from code_torchrl.shield_feedback import SHIELD_TARGET_KEYS, shield_feedback

    changed = torch.tensor([[True, False, False], [True, True, True]]).reshape(1, 2, 3, 1)
    batch = TensorDict({("agents", "action"): torch.full((1, 2, 3, 1), 0.5),
                        SHIELD_KEYS["proposed"]: torch.full((1, 2, 3, 1), -0.25), SHIELD_KEYS["changed"]: changed,
                        ("next", "agents", "reward"): torch.ones(1, 2, 3, 1)}, batch_size=[1, 2])
    shield_feedback(batch, penalty=3.0, keep_target=True)
    assert torch.equal(batch["agents", "action"], torch.full((1, 2, 3, 1), -0.25))
    assert torch.equal(batch[SHIELD_TARGET_KEYS["target"]], torch.full((1, 2, 3, 1), 0.5))
    torch.testing.assert_close(batch["next", "agents", "reward"][0, :, :, 0],
                               torch.tensor([[0.0, 0.0, 0.0], [-2.0, -2.0, -2.0]]))  # 1 - 3 * share, one team value
    with pytest.raises(ValueError, match="the batch holds no shield output"):
        shield_feedback(TensorDict({("agents", "action"): torch.zeros(1, 2, 3, 1)}, batch_size=[1, 2]), penalty=1.0)


@pytest.mark.usefixtures("seeded_quiet_losses")
def test_the_imitation_term_pulls_the_proposal_towards_the_shields_correction_where_it_acted():
    from code_torchrl.losses import MADDPGLoss
    from code_torchrl.models import CentralCritic, GRUActor
    from test_loss_code import OBS, S, V, make_batch

    torch.manual_seed(0)
    batch = make_batch(n=3)
    E, T = batch.shape
    batch["agents", "shield_action"] = torch.ones(E, T, 3, 1)
    changed = torch.zeros(E, T, 3, 1, dtype=torch.bool)
    changed[..., 0, :] = True  # only agent 0's proposals were changed
    batch["agents", "shield_changed"] = changed

    def actor_grad(weight):
        torch.manual_seed(1)
        actor = GRUActor(OBS, 3)
        loss = MADDPGLoss(actor, CentralCritic(3, V * 8, S), n_agents=3, shield_imitation=weight)
        out = loss(batch)
        out["loss_actor"].backward()
        return out, torch.cat([p.grad.flatten() for p in loss.actor_network_params.values(True, True)])

    plain, g0 = actor_grad(0.0)
    pulled, g1 = actor_grad(2.0)
    assert "imitation" not in plain.keys() and float(pulled["imitation"]) > 0.0
    assert not torch.allclose(g0, g1)
    torch.manual_seed(1)
    actor = GRUActor(OBS, 3)
    loss = MADDPGLoss(actor, CentralCritic(3, V * 8, S), n_agents=3, shield_imitation=1000.0)
    before = float(loss(batch)["imitation"])
    optimiser = torch.optim.SGD(actor.parameters(), lr=1e-4)
    for _ in range(5):  # the term dominates loss_actor: descending it brings agent 0's proposals to the correction
        optimiser.zero_grad()
        loss(batch)["loss_actor"].backward()
        optimiser.step()
    assert float(loss(batch)["imitation"]) < 0.9 * before
    loss = MADDPGLoss(GRUActor(OBS, 3), CentralCritic(3, V * 8, S), n_agents=3, shield_imitation=1.0)
    assert ("agents", "shield_action") in loss.in_keys and ("agents", "shield_changed") in loss.in_keys
    batch["agents", "shield_changed"] = torch.zeros_like(changed)  # nothing changed: nothing to imitate
    assert float(loss(batch)["imitation"]) == 0.0
    with pytest.raises(ValueError, match="shield_imitation=-1.0 is invalid"):
        MADDPGLoss(GRUActor(OBS, 3), CentralCritic(3, V * 8, S), n_agents=3, shield_imitation=-1.0)


def test_shield_feedback_options_need_the_shield_and_an_off_policy_learner(tmp_path):
    with initialize_config_module(config_module="code_torchrl.conf", version_base="1.3"):
        penalty = compose("config", overrides=["env=3u2o", "train.shield_penalty=2", f"run_dir={tmp_path}",
                                               "train.num_envs=2", "train.eval_episodes=2"])
        imitation = compose("config", overrides=["env=3u2o", "algo.shield_imitation=1", f"run_dir={tmp_path}",
                                                 "train.num_envs=2", "train.eval_episodes=2"])
        negative = compose("config", overrides=["train.shield_penalty=-1"])
        anneal = compose("config", overrides=["env=3u2o", "train.shield_anneal_episodes=10", f"run_dir={tmp_path}",
                                              "train.num_envs=2", "train.eval_episodes=2"])
    with pytest.raises(ConfigError, match="train.shield_anneal_episodes=10 needs train.shield=true"):
        Trainer(anneal)
    with pytest.raises(ConfigError, match="train.shield_penalty=2.0 needs train.shield=true"):
        Trainer(penalty)
    with pytest.raises(ConfigError, match="algo.shield_imitation=1.0 needs train.shield=true"):
        Trainer(imitation)
    with pytest.raises(ConfigError, match="train.shield_penalty=-1.0 is invalid"):
        validate(negative)


def test_an_annealed_shield_flies_whole_episodes_at_its_chance_and_needs_is_init():
    from code_torchrl.models import SHIELD_KEYS

    env = SwarmAvoidanceEnv(n_uavs=3, n_obstacles=2, batch_size=[256], seed=5)
    td = env.reset()
    td["agents", "action"] = torch.rand(256, 3, 1) * 2 - 1
    shield = OneStepShield.for_env(env, buffer=30.0)
    always = shield(td.clone())[SHIELD_KEYS["changed"]]
    shield.fly_probability = 0.0
    with pytest.raises(ValueError, match="fly_probability < 1 needs the env's root 'is_init'"):
        shield(td.clone().exclude("is_init"))
    start = td.clone().set("is_init", torch.ones(256, 1, dtype=torch.bool))
    never = shield(start.clone())
    assert not never[SHIELD_KEYS["changed"]].any() and torch.equal(never["agents", "action"], td["agents", "action"])
    shield.fly_probability = 0.5
    torch.manual_seed(0)
    first = shield(start.clone())[SHIELD_KEYS["changed"]]
    flown = shield._flying.clone()
    assert 0.3 < float(flown.float().mean()) < 0.7
    assert torch.equal(first, always & flown.view(-1, 1, 1))
    later = start.clone().set("is_init", torch.zeros(256, 1, dtype=torch.bool))  # same episodes: same rows flown
    assert torch.equal(shield(later)[SHIELD_KEYS["changed"]], first)


def test_margin_shaping_is_a_potential_difference_that_telescopes_over_an_episode():
    """sum_t gamma^t F_t = -Phi(s_0) over an episode that terminates: the shaping moves values, not choices."""
    from code_torchrl.shield_feedback import MarginShaping

    env = SwarmAvoidanceEnv(n_uavs=3, n_obstacles=2, batch_size=[32], seed=3)
    torch.manual_seed(0)
    rollout = env.rollout(60, break_when_any_done=False)
    done = rollout["next", "done"].squeeze(-1)
    first = done.float().argmax(-1)
    steps = torch.arange(60)
    batch = rollout.clone()
    batch["collector", "mask"] = steps <= first[:, None]  # each row's first episode, as the collector pads it
    shaping = MarginShaping(env.rules, 3, 2, weight=2.0, gamma=0.9)
    before = batch["next", "agents", "reward"].clone()
    shaping(batch)
    added = (batch["next", "agents", "reward"] - before)[..., 0, 0]  # [B, T], one team value
    assert torch.equal(added[~batch["collector", "mask"]], torch.zeros_like(added[~batch["collector", "mask"]]))
    terminated = rollout["next", "terminated"].squeeze(-1)[torch.arange(32), first]
    assert int(terminated.sum()) >= 8  # collisions and exits end most random flights
    discounted = (added * 0.9 ** steps).sum(-1)
    phi0 = shaping.potential(rollout["state"][:, 0])
    torch.testing.assert_close(discounted[terminated], -phi0[terminated], atol=1e-4, rtol=1e-4)
    assert bool((shaping.potential(rollout["state"]) < 0).any())  # the random flights come close to something
    with pytest.raises(ValueError, match="weight=0.0, width=10.0, gamma=0.9 are invalid"):
        MarginShaping(env.rules, 3, 2, weight=0.0, gamma=0.9)
