"""What an actor learns beyond the task's reward: from the shield's corrections, and a slope before the cliff.

Trained through a shield that replaces every unsafe action, an off-policy learner replays only
safe actions: its critic never sees what an unsafe proposal would have cost, so the actor
leaves the dodging to the shield and flies poorly alone. Two ways to teach it, each applied
to a collected batch before it enters the replay buffer:

* the post-posed shield (Alshiekh et al., "Safe Reinforcement Learning via Shielding", AAAI
  2018): the replay keeps the actor's *proposal* as the action taken, and the team reward of a
  step loses ``penalty`` times the share of the team's UAVs whose proposal the shield
  changed. The learner then learns the task of env + shield + penalty, in which an unsafe
  proposal is costly; the executed (shielded) actions still produced the next states.
* an imitation target: the executed action and whether the shield changed the proposal are
  kept under :data:`SHIELD_TARGET_KEYS`, for a loss that pulls the proposal towards the
  shield's correction (``MADDPGLoss(shield_imitation=...)``).

And one that needs no shield, :class:`MarginShaping`: potential-based shaping (Ng, Harada and
Russell, ICML 1999) from the swept safety margins, so that the critic's value has a slope before
the collision cliff instead of a step at the safety distance.

Written by hand: the shield and its keys are this project's (``models.OneStepShield``), and the
potential is the task's swept-distance rule (``TaskRules.step_margins``).
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase

from code_torchrl.buffer import MASK_KEY
from code_torchrl.models import SHIELD_KEYS

__all__ = ["ACTION_KEY", "REWARD_KEY", "SHIELD_TARGET_KEYS", "MarginShaping", "shield_feedback"]

ACTION_KEY = ("agents", "action")
REWARD_KEY = ("next", "agents", "reward")
#: the executed (shielded) action and the changed flag, as the imitation term reads them
SHIELD_TARGET_KEYS = {"target": ("agents", "shield_action"), "changed": SHIELD_KEYS["changed"]}


def shield_feedback(batch: TensorDictBase, penalty: float = 0.0, keep_target: bool = False) -> TensorDictBase:
    """``batch`` ``[E, T]`` collected through the shield, rewritten in place for the replay.

    ``keep_target``: the executed action is copied to :data:`SHIELD_TARGET_KEYS` ``"target"``;
    ``penalty > 0``: the proposal becomes ``("agents", "action")`` and the team reward
    ``[E, T, n, 1]`` loses ``penalty * mean_i changed_i``. A batch without the shield's keys
    (the shield did not fly) is refused: the options would silently do nothing.
    """
    if SHIELD_KEYS["changed"] not in batch.keys(True):
        raise ValueError("shield_feedback: the batch holds no shield output (train.shield=false?); "
                         "allowed: a batch collected through models.OneStepShield")
    if keep_target:
        batch.set(SHIELD_TARGET_KEYS["target"], batch.get(ACTION_KEY).clone())
    if penalty > 0.0:
        changed = batch.get(SHIELD_KEYS["changed"]).to(batch.get(REWARD_KEY).dtype)  # [E, T, n, 1]
        share = changed.mean(-2, keepdim=True)  # [E, T, 1, 1]: the team's share of changed proposals
        batch.set(REWARD_KEY, batch.get(REWARD_KEY) - penalty * share)
        batch.set(ACTION_KEY, batch.get(SHIELD_KEYS["proposed"]).clone())
    return batch


class MarginShaping:
    """Adds ``F = gamma Phi(s') - Phi(s)`` to the team reward of collected episodes (``Phi(s') = 0`` at a
    terminal step), which leaves the optimal policies unchanged (Ng et al. 1999).

    ``Phi(s) = -weight * sum_i sum_k relu(width - margin_ik(s)) / width``: for each UAV ``i`` and
    ``k`` in (nearest UAV, nearest obstacle), how far inside ``width`` metres beyond the safety
    distance its swept path of the coming step would come if it flew straight (``TaskRules.step_margins``
    at zero turn: a function of the state alone). 0 when every UAV keeps ``width`` metres of room,
    ``-weight`` per UAV and kind at the safety distance, and it keeps falling past it.
    """

    def __init__(self, rules, n_agents: int, n_obstacles: int, weight: float, gamma: float, width: float = 10.0):
        if not weight > 0.0 or not width > 0.0 or not 0.0 <= gamma <= 1.0:
            raise ValueError(f"weight={weight!r}, width={width!r}, gamma={gamma!r} are invalid; allowed: "
                             "weight > 0, width > 0 (metres), gamma in [0, 1]")
        self.rules, self.n, self.m = rules, int(n_agents), int(n_obstacles)
        self.weight, self.gamma, self.width = float(weight), float(gamma), float(width)

    def potential(self, state: torch.Tensor) -> torch.Tensor:
        """``Phi [...]`` of global states ``[..., S]``."""
        straight = state.new_zeros(*state.shape[:-1], self.n)
        margins = self.rules.step_margins(state, straight, self.m)  # [..., n, 2], metres beyond the safety distance
        inside = (self.width - margins).clamp_min(0.0) / self.width
        return -self.weight * inside.flatten(-2).sum(-1)

    def __call__(self, batch: TensorDictBase) -> TensorDictBase:
        """``batch`` ``[E, T]`` (``state``, ``("next", "state")``, ``("next", "terminated")``) with the
        shaping added to ``("next", "agents", "reward")`` in place; padding steps are left as they are."""
        reward = batch.get(REWARD_KEY)
        phi = self.potential(batch.get("state"))
        terminal = batch.get(("next", "terminated")).reshape(phi.shape)
        phi_next = torch.where(terminal, torch.zeros_like(phi), self.potential(batch.get(("next", "state"))))
        shaping = self.gamma * phi_next - phi  # [E, T]
        valid = batch.get(MASK_KEY, None)
        if valid is not None:
            shaping = torch.where(valid, shaping, torch.zeros_like(shaping))
        batch.set(REWARD_KEY, reward + shaping.reshape(*shaping.shape, *(1,) * (reward.ndim - shaping.ndim)))
        return batch
