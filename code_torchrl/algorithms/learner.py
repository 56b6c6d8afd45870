"""What the training loop needs from an algorithm: policies, loss, optimisers, target updates."""
from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.objectives import HardUpdate, LossModule, SoftUpdate

from code_torchrl.models import AnnealedEpsilon, GaussianSampler, GRUActor, make_policy, upgrade_central_critic_keys

__all__ = ["LOSS_TERMS", "Learner"]

#: the loss term each parameter group descends when it steps alone (every loss here names them so);
#: "alpha": a learned entropy weight (COMA's with a target entropy)
LOSS_TERMS = {"actor": "loss_actor", "critic": "loss_value", "alpha": "loss_alpha"}


@dataclass
class Learner:
    """``policy`` acts in the collector (with exploration), ``eval_policy`` deterministically;
    ``loss`` maps an episode batch to ``loss_*`` terms; one Adam per parameter group
    (``actor``, ``critic``, and any extra group such as a learned entropy weight), clipped by
    global norm. On-policy learners (COMA, and MAPPO/IPPO's
    :class:`~code_torchrl.algorithms.ppo.PPOLearner`) are updated on each collected batch
    instead of on replayed episodes (:meth:`update_on_policy`)."""

    actor: GRUActor
    policy: TensorDictModuleBase
    eval_policy: TensorDictModuleBase
    exploration: AnnealedEpsilon | GaussianSampler
    loss: LossModule
    optimizers: dict[str, torch.optim.Optimizer]
    parameters: dict[str, list[torch.nn.Parameter]]
    target_updater: SoftUpdate | HardUpdate | None
    grad_clip: float
    on_policy: bool = False
    updates_per_episode: float = 1.0  # on-policy: critic steps per episode of a collected batch
    actor_updates: int = 1  # on-policy: actor steps per collected batch (the batch's last steps)
    policy_delay: int = 1  # off-policy: the actor and the targets step on every policy_delay-th step (TD3)

    @classmethod
    def assemble(
        cls,
        actor: GRUActor,
        exploration: AnnealedEpsilon | GaussianSampler,
        loss: LossModule,
        lrs: dict[str, float],
        grad_clip: float,
        target_updater: SoftUpdate | HardUpdate | None,
        on_policy: bool = False,
        updates_per_episode: float = 1.0,
        actor_updates: int = 1,
        policy_delay: int = 1,
        actor_extra: Sequence[torch.nn.Parameter] = (),
        extra_groups: dict[str, tuple[Sequence[torch.nn.Parameter], float]] | None = None,
        **fields: Any,
    ) -> Learner:
        """The learner around ``loss``: ``lrs`` gives the learning rate of ``actor`` and ``critic``.

        ``actor_extra``: parameters outside the actor that its group also trains (PPO's log-std);
        ``extra_groups``: more groups, name -> (parameters, learning rate), each stepping with the
        actor on its own term of :data:`LOSS_TERMS`; ``fields``: a subclass's own fields.
        """
        parameters = {
            "actor": [*loss.actor_network_params.values(True, True), *actor_extra],
            "critic": list(loss.value_network_params.values(True, True)),
        }
        lrs = dict(lrs)
        for name, (params, lr) in (extra_groups or {}).items():
            if name not in LOSS_TERMS or name in parameters:
                raise ValueError(f"extra group {name!r} is invalid; allowed: "
                                 f"{' | '.join(k for k in LOSS_TERMS if k not in parameters)}")
            parameters[name], lrs[name] = list(params), float(lr)
        return cls(
            actor=actor,
            policy=make_policy(actor, exploration),
            eval_policy=make_policy(actor),
            exploration=exploration,
            loss=loss,
            # fused: one kernel for every parameter of a group (on CPU too); the loop over tensors costs more
            optimizers={name: torch.optim.Adam(params, lr=lrs[name], fused=True)
                        for name, params in parameters.items()},
            parameters=parameters,
            target_updater=target_updater,
            grad_clip=grad_clip,
            on_policy=on_policy,
            updates_per_episode=updates_per_episode,
            actor_updates=actor_updates,
            policy_delay=policy_delay,
            **fields,
        )

    def shield(self, shield: TensorDictModuleBase, evaluation: TensorDictModuleBase | None = None) -> None:
        """Both policies act through ``shield`` (e.g. :class:`~code_torchrl.models.OneStepShield`)
        after the actor and the exploration, the evaluating one through ``evaluation`` if given
        (a collection shield on a schedule of its own): the collector stores the shielded actions."""
        self.policy = TensorDictSequential(self.policy, shield)
        self.eval_policy = TensorDictSequential(self.eval_policy, shield if evaluation is None else evaluation)

    def update(self, batch: TensorDictBase, groups: Sequence[str] | None = None,
               targets: bool = True) -> dict[str, float]:
        """One gradient step on ``batch`` and, with ``targets``, one step of the target updater.

        ``groups`` (default: all) names the parameter groups that step; a subset
        backpropagates only its own terms (:data:`LOSS_TERMS`), e.g. a critic-only pass.
        """
        out = self.loss(batch)
        if groups is None:
            groups = tuple(self.parameters)
            total = sum(out[key] for key in out.keys() if key.startswith("loss_"))
        else:
            unknown = sorted(set(groups) - set(self.parameters))
            if unknown:
                raise ValueError(f"groups={list(groups)!r} is invalid; allowed: {' | '.join(self.parameters)}")
            total = sum(out[LOSS_TERMS[name]] for name in groups)
        for opt in self.optimizers.values():
            opt.zero_grad(set_to_none=True)
        total.backward()
        info = {key: float(out[key].detach()) for key in out.keys()}
        for name in groups:
            info[f"grad_norm_{name}"] = float(torch.nn.utils.clip_grad_norm_(self.parameters[name], self.grad_clip,
                                                                               foreach=True))
        for name in groups:
            self.optimizers[name].step()
        if targets and self.target_updater is not None:
            self.target_updater.step()
        return info

    def update_off_policy(self, sample: Callable[[], TensorDictBase], count: int,
                          steps_before: int) -> tuple[dict[str, float], dict[str, int]]:
        """``count`` gradient steps, each on a fresh replayed batch ``sample()``; returns the last
        step's info and the steps of each group.

        With ``policy_delay`` d (TD3's delayed policy update) the critic steps every time and the
        actor and the target networks on every d-th critic step of the run, counted from
        ``steps_before`` (the critic steps already taken, so a resumed run keeps the phase).
        """
        info: dict[str, float] = {}
        actor = 0
        for j in range(count):
            with_actor = (steps_before + j + 1) % self.policy_delay == 0
            info = self.update(sample(), None if with_actor else ("critic",), targets=with_actor)
            actor += with_actor
        return info, {"actor": actor, "critic": count}

    def update_on_policy(self, batch: TensorDictBase) -> tuple[dict[str, float], dict[str, int]]:
        """The gradient steps on one fresh batch of ``k`` episodes: ``ceil(k * updates_per_episode)``
        critic steps, the last ``actor_updates`` of them actor steps too; returns the last step's
        info and the steps of each group (``{"actor": .., "critic": ..}``)."""
        passes = math.ceil(round(batch.shape[0] * self.updates_per_episode, 9))
        actor = min(self.actor_updates, passes)
        info: dict[str, float] = {}
        for step in range(passes):
            info = self.update(batch, None if step >= passes - actor else ("critic",))
        return info, {"actor": actor, "critic": passes}

    def state_dict(self) -> dict[str, Any]:
        return {
            "loss": self.loss.state_dict(),
            "exploration": self.exploration.state_dict(),
            "optimizers": {name: opt.state_dict() for name, opt in self.optimizers.items()},
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Also a learner saved before the centralised critic shared the branch-critic base."""
        self.loss.load_state_dict(upgrade_central_critic_keys(state["loss"]))
        self.exploration.load_state_dict(state["exploration"])
        for name, opt in self.optimizers.items():
            opt.load_state_dict(state["optimizers"][name])
