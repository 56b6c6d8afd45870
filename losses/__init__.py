"""Credit-assignment objectives as TorchRL ``LossModule``s on padded whole-episode batches.

:class:`MADDPGLoss` (centralised critic, shared actor) and :class:`CoDeLoss` on top of it
(CoDe and Naive Default: MADDPG plus a per-agent baseline); the paper's other comparisons
:class:`VDNLoss`, :class:`IQLLoss` (both :class:`AgentQLoss`), :class:`ShapleyLoss`
(SQDDPG) and :class:`ComaLoss`; :class:`EpisodePPOLoss` (MAPPO and IPPO: TorchRL's clipped PPO
for the recurrent actor). :mod:`.episode` holds the batch layout and the base
class, :mod:`.ops` the tensor helpers, :mod:`.diagnostics` :func:`masked_shift` (how far
masking an agent moves a centralised critic's answers).
"""

from .agent_q import AgentQLoss
from .code import BASELINES, CoDeLoss, critic_baseline
from .coma import ComaLoss
from .diagnostics import MaskedShift, masked_shift
from .episode import EpisodeBatch, EpisodeLoss
from .iql import IQLLoss
from .maddpg import MADDPGLoss
from .ops import (
    agent_features,
    coalition_counterfactuals,
    default_action_variants,
    joint_observation,
    mask_agent_actions,
    masked_mean,
    masked_std,
    pad_valid,
    replace_agent_actions,
    td_lambda_targets,
    td_target,
    uniform_action_sampler,
)
from .ppo import EpisodePPOLoss
from .shapley import ShapleyLoss, exact_coalitions, permutation_coalitions, random_permutations
from .vdn import VDNLoss

__all__ = [
    "BASELINES",
    "AgentQLoss",
    "CoDeLoss",
    "ComaLoss",
    "IQLLoss",
    "MADDPGLoss",
    "ShapleyLoss",
    "VDNLoss",
    "EpisodeBatch",
    "EpisodeLoss",
    "EpisodePPOLoss",
    "MaskedShift",
    "agent_features",
    "coalition_counterfactuals",
    "critic_baseline",
    "default_action_variants",
    "exact_coalitions",
    "joint_observation",
    "mask_agent_actions",
    "masked_mean",
    "masked_shift",
    "masked_std",
    "pad_valid",
    "permutation_coalitions",
    "random_permutations",
    "replace_agent_actions",
    "td_lambda_targets",
    "td_target",
    "uniform_action_sampler",
]
