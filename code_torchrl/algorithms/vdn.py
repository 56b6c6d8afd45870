"""VDN for continuous actions (``algo=vdn``): per-agent critics summed by TorchRL's VDN mixer."""
from __future__ import annotations

from dataclasses import dataclass

from code_torchrl.losses import VDNLoss

from .agent_q import AgentQConfig
from .base import register_algorithm

__all__ = ["VDNConfig"]


@register_algorithm
@dataclass
class VDNConfig(AgentQConfig):
    """:class:`~code_torchrl.losses.VDNLoss` (FACMAC's "vdn" mixer)."""

    name: str = "vdn"
    loss_class = VDNLoss
