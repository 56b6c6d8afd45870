"""From an algorithm name to a ready learner: policy, loss, optimisers, target updates.

Every algorithm the training application can run is one builder in ``BUILDERS``. A
builder only wires parts that live elsewhere (models in ``code_torchrl.models``,
objectives in ``code_torchrl.losses``); the update step and its bookkeeping are shared
by all learners in ``Learner``. Off-policy learners are updated on episodes sampled
from the replay buffer; on-policy ones (``Learner.on_policy``, COMA) once on each
freshly collected batch.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable

import torch
from torch import nn
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase
from torchrl.objectives import HardUpdate, LossModule, SoftUpdate

from code_torchrl.losses import ComaLoss, CoDeLoss, IQLLoss, MADDPGLoss, ShapleyLoss, VDNLoss
from code_torchrl.models import (
    AgentCritic,
    CategoricalExploration,
    CategoricalGRUActor,
    CentralCritic,
    ComaCritic,
    CriticEnsemble,
    EpsilonMixExploration,
    GRUActor,
    ShapleyCritic,
    make_features,
    make_policy,
)


@dataclass
class Learner:
    """What the training loop needs from an algorithm.

    ``policy`` acts in the collector (with exploration), ``eval_policy`` acts
    deterministically; ``loss`` maps an episode batch to ``loss_*`` terms; one optimiser
    per parameter group (``actor``, ``critic``), clipped by global norm.
    """

    actor: GRUActor
    policy: TensorDictModuleBase
    eval_policy: TensorDictModuleBase
    exploration: EpsilonMixExploration
    loss: LossModule
    optimizers: dict[str, torch.optim.Optimizer]
    parameters: dict[str, list[torch.nn.Parameter]]
    target_updater: SoftUpdate | HardUpdate | None
    grad_clip: float
    on_policy: bool = False
    extra_state: dict[str, Any] = field(default_factory=dict)

    def update(self, batch: TensorDictBase) -> dict[str, float]:
        """One gradient step on ``batch`` and one step of the target updater."""
        out = self.loss(batch)
        total = sum(out[key] for key in out.keys() if key.startswith("loss_"))
        for opt in self.optimizers.values():
            opt.zero_grad(set_to_none=True)
        total.backward()
        info = {key: float(out[key].detach()) for key in out.keys()}
        for name, params in self.parameters.items():
            info[f"grad_norm_{name}"] = float(torch.nn.utils.clip_grad_norm_(params, self.grad_clip))
        for opt in self.optimizers.values():
            opt.step()
        if self.target_updater is not None:
            self.target_updater.step()
        return info

    def state_dict(self) -> dict[str, Any]:
        return {
            "loss": self.loss.state_dict(),
            "exploration": self.exploration.state_dict(),
            "optimizers": {name: opt.state_dict() for name, opt in self.optimizers.items()},
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.loss.load_state_dict(state["loss"])
        self.exploration.load_state_dict(state["exploration"])
        for name, opt in self.optimizers.items():
            opt.load_state_dict(state["optimizers"][name])


def _actor_features(cfg, obs_shape) -> nn.Module | None:
    """The actor's input transform chosen by ``algo.actor_features`` (shared by all actors)."""
    return make_features(cfg.algo.actor_features, obs_shape)


def _actor_and_exploration(cfg, env: EnvBase) -> tuple[GRUActor, EpsilonMixExploration]:
    obs_shape = env.observation_spec["agents", "observation"].shape[2:]
    features = _actor_features(cfg, obs_shape)
    actor = GRUActor(obs_shape, env.n_uavs, hidden_size=cfg.algo.hidden, gru_size=cfg.algo.hidden, features=features)
    exploration = EpsilonMixExploration(
        eps_init=cfg.exploration.eps_start,
        eps_end=cfg.exploration.eps_end,
        annealing_episodes=cfg.exploration.anneal_episodes,
        noise_std=cfg.exploration.noise_std,
    )
    return actor, exploration


def _dims(env: EnvBase) -> tuple[int, int, int]:
    """``(n_uavs, per-agent observation size, state size)`` of the scenario."""
    base = env.base_env if hasattr(env, "base_env") else env
    obs_dim = math.prod(env.observation_spec["agents", "observation"].shape[2:])
    return base.n_uavs, obs_dim, base.state_dim


def _actor_critic_groups(cfg, loss: LossModule) -> dict[str, tuple[list, float]]:
    return {
        "actor": (list(loss.actor_network_params.values(True, True)), cfg.algo.actor_lr),
        "critic": (list(loss.value_network_params.values(True, True)), cfg.algo.critic_lr),
    }


def _finish(cfg, actor, exploration, loss, param_groups: dict[str, tuple[list, float]] | None = None,
            target: str = "soft", on_policy: bool = False) -> Learner:
    """The learner around ``loss``; ``target``: ``"soft"`` (``algo.tau`` per update),
    ``"hard"`` (copy every ``algo.target_update_every`` updates) or ``"none"``."""
    param_groups = param_groups or _actor_critic_groups(cfg, loss)
    optimizers = {name: torch.optim.Adam(params, lr=lr) for name, (params, lr) in param_groups.items()}
    updaters = {
        "soft": lambda: SoftUpdate(loss, tau=cfg.algo.tau),
        # torchrl's HardUpdate copies on every (interval + 1)-th step
        "hard": lambda: HardUpdate(loss, value_network_update_interval=cfg.algo.target_update_every - 1),
        "none": lambda: None,
    }
    return Learner(
        actor=actor,
        policy=make_policy(actor, exploration),
        eval_policy=make_policy(actor),
        exploration=exploration,
        loss=loss,
        optimizers=optimizers,
        parameters={name: params for name, (params, _) in param_groups.items()},
        target_updater=updaters[target](),
        grad_clip=cfg.algo.grad_clip,
        on_policy=on_policy,
    )


def _central_critic(cfg, env: EnvBase) -> CentralCritic | CriticEnsemble:
    """The joint critic ``f_w(s, o, a)``, or two of them (``algo.twin_critic``)."""
    n, obs_dim, state_dim = _dims(env)
    obs_shape = env.observation_spec["agents", "observation"].shape[2:]

    def one() -> CentralCritic:
        features = make_features(cfg.algo.critic_features, obs_shape)
        return CentralCritic(n, obs_dim, state_dim, branch_size=cfg.algo.critic_branch,
                             hidden_size=cfg.algo.critic_hidden, features=features, depth=cfg.algo.critic_depth)

    return CriticEnsemble([one(), one()]) if cfg.algo.twin_critic else one()


def _td3_options(cfg) -> dict[str, Any]:
    return dict(target_actor=cfg.algo.target_actor, target_noise=cfg.algo.target_noise,
                target_noise_clip=cfg.algo.target_noise_clip, lambda_return=cfg.algo.lambda_return)


def build_code(cfg, env: EnvBase) -> Learner:
    """CoDe (``baseline=counterfactual``) and Naive Default (``baseline=default_action``)."""
    actor, exploration = _actor_and_exploration(cfg, env)
    baseline = "default_action" if cfg.algo.name == "naive_default" else cfg.algo.baseline
    loss = CoDeLoss(
        actor,
        _central_critic(cfg, env),
        n_agents=_dims(env)[0],
        baseline=baseline,
        actor_update=cfg.algo.actor_update,
        num_samples=cfg.algo.num_samples,
        gamma=cfg.algo.gamma,
        sigma=cfg.algo.sigma,
        normalize_advantage=cfg.algo.normalize_advantage and cfg.algo.actor_update == "stochastic",
        action_penalty=cfg.algo.action_penalty,
        baseline_every=cfg.algo.baseline_every if cfg.algo.actor_update == "dpg" else 1,
        greedy_pull=cfg.algo.greedy_pull,
        **_td3_options(cfg),
    )
    return _finish(cfg, actor, exploration, loss)


def build_maddpg(cfg, env: EnvBase) -> Learner:
    """MADDPG: the CoDe framework with the deterministic update and no baseline."""
    actor, exploration = _actor_and_exploration(cfg, env)
    loss = MADDPGLoss(actor, _central_critic(cfg, env), n_agents=_dims(env)[0], gamma=cfg.algo.gamma,
                      action_penalty=cfg.algo.action_penalty, **_td3_options(cfg))
    return _finish(cfg, actor, exploration, loss)


def build_agent_q(cfg, env: EnvBase) -> Learner:
    """VDN (sum of per-agent critics) and IQL (independent per-agent critics)."""
    actor, exploration = _actor_and_exploration(cfg, env)
    n, obs_dim, _ = _dims(env)
    critic = AgentCritic(n, obs_dim, hidden_size=cfg.algo.critic_hidden)
    loss_cls = {"vdn": VDNLoss, "iql": IQLLoss}[cfg.algo.name]
    loss = loss_cls(actor, critic, n_agents=n, gamma=cfg.algo.gamma, action_penalty=cfg.algo.action_penalty)
    return _finish(cfg, actor, exploration, loss)


def build_shapley(cfg, env: EnvBase) -> Learner:
    """Shapley Q (SQDDPG): sampled (``algo.num_permutations``) or exact (``algo.exact_shapley``)."""
    actor, exploration = _actor_and_exploration(cfg, env)
    n, obs_dim, state_dim = _dims(env)
    critic = ShapleyCritic(n, obs_dim, state_dim, hidden_size=cfg.algo.critic_hidden)
    loss = ShapleyLoss(actor, critic, n_agents=n, num_permutations=cfg.algo.num_permutations,
                       exact=cfg.algo.exact_shapley, gamma=cfg.algo.gamma, action_penalty=cfg.algo.action_penalty)
    return _finish(cfg, actor, exploration, loss)


def build_coma(cfg, env: EnvBase) -> Learner:
    """COMA: categorical actor over ``algo.n_bins`` headings, on-policy, hard target copies."""
    n, obs_dim, state_dim = _dims(env)
    obs_shape = env.observation_spec["agents", "observation"].shape[2:]
    actor = CategoricalGRUActor(obs_shape, n, cfg.algo.n_bins, hidden_size=cfg.algo.hidden, gru_size=cfg.algo.hidden,
                                features=_actor_features(cfg, obs_shape))
    exploration = CategoricalExploration(
        actor.bins,
        eps_init=cfg.exploration.eps_start,
        eps_end=cfg.exploration.eps_end,
        annealing_episodes=cfg.exploration.anneal_episodes,
        logits_key=actor.out_key,
    )
    critic = ComaCritic(n, obs_dim, state_dim, cfg.algo.n_bins, hidden_size=cfg.algo.critic_hidden)
    loss = ComaLoss(actor, critic, n_agents=n, n_bins=cfg.algo.n_bins, gamma=cfg.algo.gamma,
                    td_lambda=cfg.algo.td_lambda, entropy_coef=cfg.algo.entropy_coef)
    return _finish(cfg, actor, exploration, loss, target="hard", on_policy=True)


BUILDERS: dict[str, Callable[[Any, EnvBase], Learner]] = {
    "code": build_code,
    "naive_default": build_code,
    "maddpg": build_maddpg,
    "vdn": build_agent_q,
    "iql": build_agent_q,
    "shapley": build_shapley,
    "coma": build_coma,
}


def build_learner(cfg, env: EnvBase) -> Learner:
    try:
        builder = BUILDERS[cfg.algo.name]
    except KeyError:
        raise ValueError(f"algo.name={cfg.algo.name!r} is not available; allowed: {' | '.join(BUILDERS)}") from None
    return builder(cfg, env)


def load_learner(checkpoint_path: str, device: str = "cpu") -> tuple[Learner, Any, dict[str, Any]]:
    """The whole learner of a checkpoint (actor, critic, loss), its config on the schema, and the checkpoint's contents."""
    from code_torchrl.checkpoint import load_checkpoint
    from code_torchrl.config import saved_config
    from code_torchrl.train import make_env

    state = load_checkpoint(checkpoint_path, map_location=device)
    cfg = saved_config(state["config"])  # a checkpoint written before an option existed still loads
    cfg.device = device
    learner = build_learner(cfg, make_env(cfg, 1, 0))
    learner.load_state_dict(state["learner"])
    return learner, cfg, state


def load_actor(checkpoint_path: str, device: str = "cpu", which: str = "best") -> tuple[GRUActor, dict[str, Any]]:
    """The trained actor of a checkpoint and the run's config (as a plain dict).

    Rebuilds the learner from the saved config so every algorithm's actor loads the same
    way, then keeps only the actor (what a UAV runs onboard). ``which="best"`` takes the
    actor chosen on the validation seeds (the last one if none was chosen), ``"last"``
    the final one.
    """
    if which not in ("best", "last"):
        raise ValueError(f"which={which!r} is invalid; allowed: best | last")
    learner, _, state = load_learner(checkpoint_path, device)
    best = state.get("best", {}).get("actor")
    if which == "best" and best is not None:
        learner.actor.load_state_dict(best)
    learner.actor.eval()
    return learner.actor, state["config"]
