"""What an actor trained through the one-step shield learns from the shield's corrections.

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

Written by hand: the shield and its keys are this project's (``models.OneStepShield``).
"""
from __future__ import annotations

from tensordict import TensorDictBase

from code_torchrl.models import SHIELD_KEYS

__all__ = ["ACTION_KEY", "REWARD_KEY", "SHIELD_TARGET_KEYS", "shield_feedback"]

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
