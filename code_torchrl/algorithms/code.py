"""CoDe (``algo=code``) and Naive Default (``algo=naive_default``): MADDPG plus a per-agent baseline."""
from __future__ import annotations

from dataclasses import dataclass

from code_torchrl.errors import check
from code_torchrl.losses import CoDeLoss

from .base import ExplorationConfig, TaskSpec, register_algorithm
from .learner import Learner
from .maddpg import MADDPGConfig

__all__ = ["CoDeConfig", "NaiveDefaultConfig"]

BASELINES = ("counterfactual", "default_action")
ACTOR_UPDATES = ("dpg", "stochastic", "on_policy")


@register_algorithm
@dataclass
class CoDeConfig(MADDPGConfig):
    """:class:`~code_torchrl.losses.CoDeLoss`: the counterfactual baseline over coalitions (Algorithm 2)."""

    name: str = "code"
    baseline: str = "counterfactual"
    # "stochastic": Gaussian policy gradient on the replayed actions (docs/results/history.md compares it with dpg);
    # "on_policy": Lemma 1 as stated, on actions drawn from the current Gaussian policy at update time
    actor_update: str = "dpg"
    num_samples: int = 10
    sigma: float = 0.2
    normalize_advantage: bool = True  # stochastic and on_policy updates only (with dpg it would only rescale)
    # under dpg the baseline does not enter the gradient: it is computed (and logged) on every
    # k-th update only; the stochastic and on_policy updates compute it on every update
    baseline_every: int = 10

    def check(self) -> None:
        super().check()
        check(self.baseline in BASELINES, "algo.baseline", self.baseline, " | ".join(BASELINES))
        check(self.actor_update in ACTOR_UPDATES, "algo.actor_update", self.actor_update, " | ".join(ACTOR_UPDATES))
        for key in ("num_samples", "sigma"):
            check(getattr(self, key) > 0, f"algo.{key}", getattr(self, key), "> 0")
        check(self.baseline_every >= 1, "algo.baseline_every", self.baseline_every, ">= 1")

    def build(self, task: TaskSpec, exploration: ExplorationConfig) -> Learner:
        actor, explore = self.actor_and_exploration(task, exploration)
        dpg = self.actor_update == "dpg"
        loss = CoDeLoss(
            actor,
            self.critic(task),
            n_agents=task.n_agents,
            baseline=self.baseline,
            actor_update=self.actor_update,
            num_samples=self.num_samples,
            sigma=self.sigma,
            normalize_advantage=self.normalize_advantage and not dpg,
            baseline_every=self.baseline_every if dpg else 1,
            **self.loss_options(),
        )
        return self.learner(actor, explore, loss)


@register_algorithm
@dataclass
class NaiveDefaultConfig(CoDeConfig):
    """Naive Default: CoDe with the default-action baseline ``b_i = Q(a_i <- 0)``."""

    name: str = "naive_default"
    baseline: str = "default_action"

    def check(self) -> None:
        super().check()
        check(self.baseline == "default_action", "algo.baseline", self.baseline,
              "default_action (the counterfactual baseline is algo=code)")
