"""CoDe, MADDPG and VDN trained for a few iterations on VMAS's ``balance`` through TorchRL
modules only: ``MultiAgentMLP`` actor and critic, ``Collector``, ``ReplayBuffer``,
``SoftUpdate``; the only glue is ``set_keys`` (no project model, no adapter)."""
from __future__ import annotations

import pytest
import torch

pytest.importorskip("vmas", reason="needs the vmas extra: pip install -c constraints.txt -e '.[vmas]'")

from tensordict.nn import TensorDictModule, TensorDictSequential  # noqa: E402
from torchrl.collectors import Collector  # noqa: E402
from torchrl.data import LazyTensorStorage, ReplayBuffer  # noqa: E402
from torchrl.envs.libs.vmas import VmasEnv  # noqa: E402
from torchrl.modules import AdditiveGaussianModule, MultiAgentMLP, TanhModule  # noqa: E402
from torchrl.objectives import SoftUpdate  # noqa: E402

from code_torchrl.losses import CoDeLoss, MADDPGLoss, VDNLoss  # noqa: E402

N_AGENTS, ENVS, STEPS = 3, 8, 16


@pytest.mark.parametrize("algo", ["code", "maddpg", "vdn"])
def test_loss_trains_on_vmas_through_torchrl_modules(algo):
    torch.manual_seed(0)
    env = VmasEnv("balance", num_envs=ENVS, n_agents=N_AGENTS, continuous_actions=True, max_steps=STEPS,
                  device="cpu", seed=0)
    obs_dim = env.observation_spec["agents", "observation"].shape[-1]
    act_spec = env.full_action_spec["agents", "action"]
    act_dim = act_spec.shape[-1]
    low, high = float(act_spec.space.low.min()), float(act_spec.space.high.max())
    actor = TensorDictSequential(
        TensorDictModule(MultiAgentMLP(obs_dim, act_dim, N_AGENTS, centralized=False, share_params=True, depth=1,
                                       num_cells=32),
                         in_keys=[("agents", "observation")], out_keys=[("agents", "param")]),
        TanhModule(in_keys=[("agents", "param")], out_keys=[("agents", "action")], low=low, high=high),
    )
    policy = TensorDictSequential(actor, AdditiveGaussianModule(spec=act_spec, action_key=("agents", "action"),
                                                                sigma_init=0.5, sigma_end=0.5))
    centralized = algo != "vdn"
    width = obs_dim + act_dim + (1 if centralized else 0)  # what the loss hands a TensorDictModule critic
    critic = TensorDictModule(MultiAgentMLP(width, 1, N_AGENTS, centralized=centralized, share_params=True, depth=1,
                                            num_cells=32),
                              in_keys=["critic_in"], out_keys=["q"])
    if algo == "code":
        loss = CoDeLoss(actor, critic, n_agents=N_AGENTS, use_state=False, num_samples=2, action_low=low,
                        action_high=high)
    elif algo == "maddpg":
        loss = MADDPGLoss(actor, critic, n_agents=N_AGENTS, use_state=False)
    else:
        loss = VDNLoss(actor, critic, n_agents=N_AGENTS)
    # VMAS's keys are the losses' defaults but for the deterministic action, which this actor writes
    # to ("agents", "action") itself; transitions carry no padding mask and no episode starts
    loss.set_keys(loc=("agents", "action"), mask=None, is_init=None)
    updater = SoftUpdate(loss, tau=0.05)
    optim = torch.optim.Adam(loss.parameters(), lr=1e-3)
    buffer = ReplayBuffer(storage=LazyTensorStorage(4096), batch_size=64)
    collector = Collector(env, policy, frames_per_batch=ENVS * STEPS, total_frames=ENVS * STEPS * 3,
                          auto_register_policy_transforms=True)
    critic_before = [p.detach().clone() for p in loss.value_network_params.values(True, True)]
    target_before = [p.detach().clone() for p in loss.target_value_network_params.values(True, True)]
    seen = []
    for batch in collector:
        buffer.extend(batch.reshape(-1))
        for _ in range(4):
            sample = buffer.sample()
            out = loss(sample.select(*loss.in_keys))
            optim.zero_grad()
            (out["loss_actor"] + out["loss_value"]).backward()
            optim.step()
            updater.step()
            seen.append((out["loss_actor"].item(), out["loss_value"].item()))
        collector.update_policy_weights_()
    collector.shutdown()
    assert len(seen) == 12 and all(torch.isfinite(torch.tensor(pair)).all() for pair in seen)
    critic_after = list(loss.value_network_params.values(True, True))
    target_after = list(loss.target_value_network_params.values(True, True))
    assert any(not torch.equal(a, b) for a, b in zip(critic_before, critic_after))
    assert any(not torch.equal(a, b) for a, b in zip(target_before, target_after))
