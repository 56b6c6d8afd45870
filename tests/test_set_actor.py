"""The set encoder actor (``algo.actor_encoder=set``): weights independent of the swarm size, the same
action for any order of the sensed objects and any zero padding, checkpoints, export and code-eval on
another swarm; and the default flat actor drawn exactly as before the option existed (the export of a
set actor is checked in test_export.py)."""
from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_module
from tensordict import TensorDict

from code_torchrl.algorithms import ALGORITHMS, ExplorationConfig, TaskSpec
from code_torchrl.checkpoint import load_checkpoint, save_checkpoint
from code_torchrl.errors import ConfigError
from code_torchrl.evaluate import EvalError, build_policy, run_evaluation
from code_torchrl.export import OnboardActor, export_checkpoint
from code_torchrl.models import ActorSpec, EgoFrameFeatures, GRUActor, SetEncoder, build_actor
from code_torchrl.trained_actor import load_actor

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _checkpoints import state_digest, write_untrained_checkpoint  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_torch_thread")

SET = ("algo.actor_encoder=set",)
TOL = 1e-6  # a reordered float sum in the masked mean; measured max |difference| ~ 1e-8


def _actor(n: int = 3, m: int = 2, seed: int = 0) -> GRUActor:
    torch.manual_seed(seed)
    return build_actor(ActorSpec((n + m, 4, 2), n, encoder="set")).eval()


def _observations(batch: int = 64, n: int = 3, m: int = 2, seed: int = 0) -> torch.Tensor:
    """Random ``[batch, n, n + m, 4, 2]`` swarm-like observations: other rows carry only position and
    velocity (docs/environment.md), some rows are unsensed (zero), some egos hover (zero velocity)."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(batch, n, n + m, 4, 2, generator=g)
    obs[:, :, 1:, 2:] = 0.0
    obs[::3, :, 1] = 0.0
    obs[1::4, :, n] = 0.0
    obs[::5, :, 1:] = 0.0  # nothing sensed
    obs[2::7, :, 0, 1] = 0.0  # arrived ego
    return obs


def _act(actor: GRUActor, obs: torch.Tensor) -> torch.Tensor:
    with torch.no_grad():
        return actor(TensorDict({("agents", "observation"): obs}, obs.shape[:1])).get(("agents", "loc"))


def test_the_action_ignores_the_order_within_uavs_and_within_obstacles():
    actor, obs = _actor(4, 3), _observations(n=4, m=3)
    ref = _act(actor, obs)
    for order in ([0, 3, 1, 2, 4, 5, 6], [0, 1, 2, 3, 6, 4, 5], [0, 2, 3, 1, 5, 6, 4]):
        torch.testing.assert_close(_act(actor, obs[:, :, order]), ref, atol=TOL, rtol=0)
    # a UAV row moved among the obstacles is another object (its type bit changes)
    swapped = _act(actor, obs[:, :, [0, 1, 2, 4, 3, 5, 6]])
    assert (swapped - ref).abs().max() > 1e-4


def test_zero_padding_rows_give_exactly_the_same_action():
    actor, obs = _actor(3, 2), _observations(n=3, m=2)
    ref = _act(actor, obs)
    padded = torch.cat([obs, torch.zeros(*obs.shape[:2], 4, 4, 2)], 2)  # 9 rows, still 3 UAVs
    assert torch.equal(_act(actor, padded), ref)
    # the same 3U2O observation in a 5U3O layout: UAV rows 3, 4 and obstacle row 7 unsensed
    wide = torch.zeros(*obs.shape[:2], 8, 4, 2)
    wide[:, :, :3], wide[:, :, 5:7] = obs[:, :, :3], obs[:, :, 3:]
    assert torch.equal(_act(actor.for_swarm(5, 3), wide), ref)
    # the onboard step reads any rows too (a ground station padding its swarm's observations)
    with torch.no_grad():
        step = OnboardActor(actor.for_swarm(3, 6)).eval()
        action, _ = step(padded[:, 0], torch.zeros(obs.shape[0], actor.hidden_size))
    assert torch.equal(action, ref[:, 0])


def test_all_zero_observations_are_encoded_as_the_zero_observation():
    """A replayed batch pads episodes with all-zero observations: the encoder skips them and gives
    them the zero observation's encoding, so every row equals its own encoding alone."""
    torch.manual_seed(0)
    encoder = SetEncoder(3, 8)
    obs = _observations(batch=12, n=3, m=2)
    obs[::2] = 0.0  # padding: whole observations of zeros
    with torch.no_grad():
        batched = encoder(obs)
        alone = torch.stack([encoder(obs[b : b + 1, i])[0] for b in range(12) for i in range(3)]).view(12, 3, -1)
        zero = encoder(torch.zeros(1, 5, 4, 2))[0]
    torch.testing.assert_close(batched, alone, atol=TOL, rtol=0)
    assert torch.equal(batched[::2], zero.expand(6, 3, -1))
    assert batched.shape == (12, 3, encoder.out_dim)


def test_parameters_do_not_depend_on_the_swarm():
    def actor(n: int, m: int, encoder: str) -> GRUActor:
        cfg = ALGORITHMS["code"](actor_encoder=encoder)
        cfg.check()
        return cfg.actor_and_exploration(TaskSpec(n_agents=n, obs_shape=(n + m, 4, 2), state_dim=0),
                                         ExplorationConfig())[0]

    small, large = actor(2, 1, "set"), actor(8, 4, "set")
    assert isinstance(small.features, SetEncoder)
    shapes = {k: v.shape for k, v in small.state_dict().items()}
    assert shapes == {k: v.shape for k, v in large.state_dict().items()}
    assert sum(p.numel() for p in small.parameters()) == sum(p.numel() for p in large.parameters())
    large.load_state_dict(small.state_dict())  # 2U1O weights fly 8U4O
    assert (sum(p.numel() for p in actor(2, 1, "flat").parameters())
            != sum(p.numel() for p in actor(8, 4, "flat").parameters()))


def test_for_swarm_shares_the_weights_and_refuses_a_flat_actor():
    actor = _actor(3, 2)
    other = actor.for_swarm(5, 3)
    assert other.n_agents == 5 and other.obs_shape == (8, 4, 2) and other.features.n_uavs == 5
    assert actor.n_agents == 3 and actor.obs_shape == (5, 4, 2) and actor.features.n_uavs == 3  # left as it was
    assert [p.data_ptr() for p in other.parameters()] == [p.data_ptr() for p in actor.parameters()]
    assert other.make_primer().primers["agents", "rnn_hidden"].shape == (5, 32)
    assert actor.for_swarm(3, 2) is actor
    flat = build_actor(ActorSpec((5, 4, 2), 3))
    assert flat.for_swarm(3, 2) is flat
    with pytest.raises(ValueError, match="its weights fix the swarm size.*algo.actor_encoder=set"):
        flat.for_swarm(5, 3)
    with pytest.raises(ValueError, match=r"does not end with \[n, \*\(5, 4, 2\)\]"):
        _act(flat, torch.zeros(2, 3, 8, 4, 2))


def test_bad_settings_are_one_line_errors():
    with pytest.raises(ConfigError, match=r"^algo.actor_encoder='deep' is invalid; allowed: flat \| set$"):
        ALGORITHMS["maddpg"](actor_encoder="deep").check()
    with pytest.raises(ConfigError,
                       match=r"^algo.actor_features='raw' is invalid; allowed: ego with algo.actor_encoder=set"):
        ALGORITHMS["code"](actor_encoder="set", actor_features="raw").check()
    with pytest.raises(ValueError, match="encoder='stack' is invalid; allowed: flat | set"):
        ActorSpec((5, 4, 2), 3, encoder="stack")
    assert "actor_encoder" not in {f.name for f in dataclasses.fields(ALGORITHMS["vdn"])}


def test_checkpoint_round_trip_and_old_specs_load_flat(tmp_path):
    ckpt = write_untrained_checkpoint(tmp_path / "set" / "checkpoint.pt", "3u2o", overrides=SET)
    state = load_checkpoint(ckpt)
    assert state["actor_spec"]["encoder"] == "set"
    actor, config = load_actor(ckpt)
    assert isinstance(actor.features, SetEncoder) and config["algo"]["actor_encoder"] == "set"
    saved = {k[len("actor_network_params."):]: v for k, v in state["learner"]["loss"].items()
             if k.startswith("actor_network_params.")}
    assert actor.state_dict().keys() == saved.keys()
    assert all(torch.equal(actor.state_dict()[k], v) for k, v in saved.items())
    manifest = json.loads(export_checkpoint(ckpt, tmp_path / "exported")["manifest"].read_text())
    assert manifest["actor_encoder"] == "set" and manifest["n_uavs"] == 3 and manifest["observation_shape"] == [5, 4, 2]
    bigger, _ = load_actor(ckpt, swarm=(5, 3))
    assert (bigger.n_agents == 5
            and torch.equal(bigger.state_dict()["net.gru.weight_hh_l0"], saved["net.gru.weight_hh_l0"]))

    # a checkpoint saved before the option: no encoder in its spec, no actor_encoder in its config
    old = write_untrained_checkpoint(tmp_path / "old" / "checkpoint.pt", "3u2o")
    state = load_checkpoint(old)
    del state["actor_spec"]["encoder"]
    del state["config"]["algo"]["actor_encoder"]
    save_checkpoint(old, state)
    flat, _ = load_actor(old)
    assert isinstance(flat.features, EgoFrameFeatures) and flat.net.obs_dim == 5 * 8 + 3
    del state["actor_spec"]  # format 1: the spec comes from the run's config
    save_checkpoint(old, state)
    assert isinstance(load_actor(old)[0].features, EgoFrameFeatures)
    with pytest.raises(ValueError, match="its weights fix the swarm size"):
        load_actor(old, swarm=(5, 3))


def _eval_cfg(out_dir: Path, *overrides: str):
    with initialize_config_module(config_module="code_torchrl.conf", version_base="1.3"):
        return compose("eval", overrides=[f"out_dir={out_dir}", "progress=false", *overrides])


def test_a_3u2o_set_actor_flies_5u3o_through_code_eval(tmp_path):
    ckpt = write_untrained_checkpoint(tmp_path / "set" / "checkpoint.pt", "3u2o", overrides=SET)
    cfg = _eval_cfg(tmp_path / "eval", "env=5u3o", f"policies=[{ckpt},shield:{ckpt}]", "episodes=2", "batch_envs=2")
    policy = build_policy(str(ckpt), cfg)
    assert policy.actor.n_agents == 5 and policy.actor.obs_shape == (8, 4, 2)
    payload = run_evaluation(cfg)
    assert payload["scenario"] == "5U3O" and len(payload["results"]) == 2
    for row in payload["results"].values():
        assert row["episodes"] == 2 and row["policy_calls"] > 0 and 0.0 <= row["success_rate"] <= 1.0
    # a flat actor keeps the clear refusal
    flat = write_untrained_checkpoint(tmp_path / "flat" / "checkpoint.pt", "3u2o")
    with pytest.raises(EvalError,
                       match=r"trained on 3U2O .* flat actor's weights fix the swarm size.*actor_encoder=set"):
        run_evaluation(_eval_cfg(tmp_path / "eval2", "env=5u3o", f"policies=[{flat}]", "episodes=2"))


# ------------------------------------------------------------- the default stays as it was
# recorded with the code before algo.actor_encoder existed (3U2O task, torch.manual_seed(0))
FLAT_ACTOR_DIGEST, FLAT_ACTOR_NEXT_DRAW = "518b8cb88a12f89a", 0.911191999912262
CODE_LEARNER_DIGEST, CODE_LEARNER_NEXT_DRAW = "677b01f97e4a8240", 0.35026729106903076


@pytest.mark.parametrize("name", ["code", "maddpg", "naive_default"])
def test_the_default_flat_actor_draws_what_it_drew_before(name):
    task = TaskSpec(n_agents=3, obs_shape=(5, 4, 2), state_dim=27, n_obstacles=2)
    cfg = ALGORITHMS[name]()
    assert cfg.actor_encoder == "flat" and cfg.actor_spec(task).encoder == "flat"
    torch.manual_seed(0)
    actor = cfg.actor_and_exploration(task, ExplorationConfig())[0]
    assert (state_digest(actor.state_dict()), torch.rand(1).item()) == (FLAT_ACTOR_DIGEST, FLAT_ACTOR_NEXT_DRAW)
    torch.manual_seed(0)  # the code path before the option: the actor built by hand
    by_hand = GRUActor((5, 4, 2), 3, hidden_size=32, gru_size=32, features=EgoFrameFeatures((5, 4, 2)))
    assert list(by_hand.state_dict()) == list(actor.state_dict())
    assert all(torch.equal(by_hand.state_dict()[k], v) for k, v in actor.state_dict().items())
    if name == "code":
        torch.manual_seed(0)
        learner = cfg.build(task, ExplorationConfig())
        assert ((state_digest(learner.state_dict()["loss"]), torch.rand(1).item())
                == (CODE_LEARNER_DIGEST, CODE_LEARNER_NEXT_DRAW))
