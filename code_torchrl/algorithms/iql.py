"""IQL for continuous actions (``algo=iql``): independent DDPG learners on the team reward."""
from __future__ import annotations

from dataclasses import dataclass

from code_torchrl.losses import IQLLoss

from .agent_q import AgentQConfig
from .base import register_algorithm

__all__ = ["IQLConfig"]


@register_algorithm
@dataclass
class IQLConfig(AgentQConfig):
    """:class:`~code_torchrl.losses.IQLLoss`: VDN's per-agent critics without a mixer."""

    name: str = "iql"
    loss_class = IQLLoss
