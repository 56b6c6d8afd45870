"""MADDPG with the centralised critic: CoDe's deterministic update without a baseline."""

from __future__ import annotations

import torch
from torch import nn

from .code import CoDeLoss

__all__ = ["MADDPGLoss"]


class MADDPGLoss(CoDeLoss):
    """MADDPG on the CoDe framework (centralised critic ``f_w(s, o, a)``, shared actor).

    For agent ``i`` only ``a_i <- pi(tau_i)``, the other actions come from the buffer:
    ``loss_actor = -mean_{t,i} Q(s, o, a with a_i <- pi(tau_i))``; the critic is trained as
    in CoDe. This is exactly :class:`CoDeLoss` with ``actor_update="dpg"``, whose baseline
    has no gradient path (see its docs), so the class only fixes that update and skips
    the baseline's critic calls (``baseline`` is reported as 0). A control showing what
    CoDe's deterministic update reduces to.

    Args:
        actor, critic: as for :class:`CoDeLoss`.

    Keyword Args:
        n_agents, gamma, action_penalty, value_loss, use_state, separate_losses, target_actor,
        target_noise, target_noise_clip, lambda_return: as for :class:`CoDeLoss`.
    """

    def __init__(self, actor: nn.Module, critic: nn.Module, *, n_agents: int, gamma: float = 0.99,
                 action_penalty: float = 0.0, value_loss: str = "l2", use_state: bool = True,
                 separate_losses: bool = False, target_actor: bool = False, target_noise: float = 0.0,
                 target_noise_clip: float = 0.5, lambda_return: float = 0.0):
        super().__init__(actor, critic, n_agents=n_agents, baseline="default_action", actor_update="dpg",
                         gamma=gamma, action_penalty=action_penalty, value_loss=value_loss, use_state=use_state,
                         separate_losses=separate_losses, target_actor=target_actor, target_noise=target_noise,
                         target_noise_clip=target_noise_clip, lambda_return=lambda_return)

    def compute_baseline(self, state, joint_obs, action, samples=None) -> torch.Tensor:
        """No baseline: ``b_i = 0`` ``[*, n]`` (the advantage is ``Q`` itself)."""
        return action.new_zeros(action.shape[: joint_obs.ndim])
