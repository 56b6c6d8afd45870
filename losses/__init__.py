"""Credit-assignment objectives as TorchRL ``LossModule``s on padded whole-episode batches.

CoDe and Naive Default (:class:`CoDeLoss`) and the paper's comparison algorithms:
:class:`MADDPGLoss`, :class:`VDNLoss`, :class:`IQLLoss`, :class:`ShapleyLoss` (SQDDPG)
and :class:`ComaLoss`.
"""

from .agent_q import AgentQLoss
from .code import CoDeLoss
from .coma import ComaLoss
from .common import (
    EpisodeBatch,
    EpisodeLoss,
    agent_features,
    coalition_counterfactuals,
    default_action_variants,
    epsilon_mixed_probs,
    joint_observation,
    masked_mean,
    masked_std,
    pad_valid,
    replace_agent_actions,
    td_lambda_targets,
    td_target,
    uniform_action_sampler,
)
from .iql import IQLLoss
from .maddpg import MADDPGLoss
from .shapley import ShapleyLoss, exact_coalitions, permutation_coalitions, random_permutations
from .vdn import VDNLoss

__all__ = [
    "AgentQLoss",
    "CoDeLoss",
    "ComaLoss",
    "IQLLoss",
    "MADDPGLoss",
    "ShapleyLoss",
    "VDNLoss",
    "EpisodeBatch",
    "EpisodeLoss",
    "agent_features",
    "coalition_counterfactuals",
    "default_action_variants",
    "epsilon_mixed_probs",
    "exact_coalitions",
    "joint_observation",
    "masked_mean",
    "masked_std",
    "pad_valid",
    "permutation_coalitions",
    "random_permutations",
    "replace_agent_actions",
    "td_lambda_targets",
    "td_target",
    "uniform_action_sampler",
]
