"""A one-step safety shield after the actor: each UAV checks its own next step against what it senses.

The trained actors collide where the critic's value falls off a cliff: one metre closer than
the safety distance costs the whole mission, and a deterministic policy gradient sees no
slope there (docs/results/shield.md). The shield is the classical answer (Alshiekh et al., "Safe
Reinforcement Learning via Shielding", AAAI 2018; Dalal et al., "Safe Exploration in
Continuous Action Spaces", 2018, a one-step safety layer): it keeps the actor's action
unless that action's swept path of the coming step comes within the safety distance plus
``buffer`` of a sensed object, and then takes the candidate turn nearest to the actor's
that keeps the distance (or, if none does, the one that keeps the most). It is decentralised
like the actor: a UAV uses only its own observation and assumes that every sensed object
keeps its observed velocity for the step (exact for the obstacles; the other UAVs may turn).
With ``other_turns=k > 1`` each sensed UAV is first assumed to make the worst of ``k``
turns spread over its whole turning range (in a dense swarm two shielded UAVs can turn into
each other in the same step, which the constant-velocity check cannot see); where no turn is
safe under that assumption, the constant-velocity check decides as before, so the caution
about the other UAVs never costs the exact check against the obstacles.
Written by hand because it is the task's swept-distance rule (``TaskRules.swept``) applied
to one UAV's observation; no library offers it. The rules come from the env, so the
networks' layer imports nothing of the project.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

__all__ = ["SHIELD_KEYS", "OneStepShield"]

#: what the shield writes beside the action, per UAV ``[*, n, 1]``: the actor's proposal (clamped
#: to the action box), whether the shield changed it, and whether the UAV decided at all (an
#: arrived UAV hovers); the evaluations count the shield's share from them, and a learner may
#: replay the proposal
SHIELD_KEYS = {"proposed": ("agents", "proposed_action"), "changed": ("agents", "shield_changed"),
               "deciding": ("agents", "deciding")}


class OneStepShield(TensorDictModuleBase):
    """Rewrites ``("agents", "action")`` [*, n, 1] from ``("agents", "observation")`` [*, n, V, 4, 2].

    ``rules``: the env's :class:`~code_torchrl.envs.TaskRules` (speeds, distances, ranges);
    ``candidates``: how many turns from full left to full right are checked besides the
    actor's; ``buffer``: metres kept beyond ``d_v2v`` / ``d_obs``; ``other_turns``: turns of each
    sensed UAV checked (1: it keeps its velocity; ``k > 1``: ``k`` turns from full left to full
    right, the nearest approach counts). Besides the action it writes :data:`SHIELD_KEYS`; after a
    call, ``last_overridden`` counts the UAV decisions the shield changed.
    """

    def __init__(self, rules, n_agents: int, n_obstacles: int, *, candidates: int = 21, buffer: float = 1.0,
                 other_turns: int = 1):
        super().__init__()
        if not isinstance(candidates, int) or candidates < 2:
            raise ValueError(f"candidates={candidates!r} is invalid; allowed: an int >= 2")
        if not buffer >= 0.0:
            raise ValueError(f"buffer={buffer!r} is invalid; allowed: metres >= 0")
        if not isinstance(other_turns, int) or other_turns < 1:
            raise ValueError(f"other_turns={other_turns!r} is invalid; allowed: an int >= 1")
        self.rules, self.buffer, self.n_others = rules, float(buffer), int(n_agents) - 1
        self.in_keys = [("agents", "observation"), ("agents", "action")]
        self.out_keys = [("agents", "action"), *SHIELD_KEYS.values()]
        safe = [rules.d_v2v] * (int(n_agents) - 1) + [rules.d_obs] * int(n_obstacles)
        self.register_buffer("safe_distance", torch.tensor(safe))  # per sensed row after the ego's
        self.register_buffer("turns", torch.linspace(-1.0, 1.0, candidates))
        # rotations [k, 2, 2] of a sensed UAV's velocity by its possible turns (the identity alone for k = 1)
        angles = torch.linspace(-1.0, 1.0, other_turns) * rules.max_turn if other_turns > 1 else torch.zeros(1)
        cos, sin = angles.cos(), angles.sin()
        self.register_buffer("other_rotations", torch.stack([torch.stack([cos, -sin], -1),
                                                             torch.stack([sin, cos], -1)], -2))
        self.last_overridden = 0
        # the chance that the shield flies an episode (a training schedule may anneal it out): drawn
        # per environment row when its episode starts (root "is_init"); rows it does not fly keep
        # the actor's action
        self.fly_probability = 1.0
        self._flying: torch.Tensor | None = None

    @classmethod
    def for_env(cls, env, buffer: float = 1.0, candidates: int = 21, other_turns: int = 1) -> "OneStepShield":
        """The shield of a swarm env's task (a ``SwarmAvoidanceEnv``, bare or under transforms): its
        rules and its numbers of UAVs and obstacles."""
        base = getattr(env, "base_env", env)
        return cls(base.rules, base.n_uavs, base.n_obstacles, candidates=candidates, buffer=buffer,
                   other_turns=other_turns)

    @property
    def other_turns(self) -> int:
        return self.other_rotations.shape[0]

    def margins(self, observation: torch.Tensor, turns: torch.Tensor) -> torch.Tensor:
        """[*, n, K]: for each UAV and candidate action ``turns`` [*, n, K], the smallest swept distance
        of its coming step to a sensed object minus that object's safety distance (+inf: nothing sensed);
        each sensed UAV at the worst of its ``other_turns`` turns."""
        return self._margins(observation, *self.rules.heading_of(observation[..., 0, 1, :]), turns)[0]

    def _margins(self, observation: torch.Tensor, heading: torch.Tensor, active: torch.Tensor,
                 turns: torch.Tensor) -> list[torch.Tensor]:
        """The margins [*, n, K] of each check, strictest first: (worst turn of the other UAVs, constant
        velocity) with ``other_turns > 1``, (constant velocity,) otherwise."""
        rules = self.rules
        _, _, velocity = rules._fly(heading.unsqueeze(-1), turns, active.unsqueeze(-1))  # [*, n, K, 2]
        rows = observation[..., 1:, :, :]  # [*, n, V - 1, 4, 2]; unsensed rows are zero
        sensed = rows.flatten(-2).abs().sum(-1).gt(0).unsqueeze(-2)
        relative = rows[..., 0, :] * rules.sensing_range
        object_velocity = rows[..., 1, :] * rules.uav_speed
        d = rules.swept(torch.zeros_like(relative[..., :1, None, :]), velocity.unsqueeze(-2),
                        relative.unsqueeze(-3), object_velocity.unsqueeze(-3))  # [*, n, K, V - 1]
        checks = [d]
        if self.other_turns > 1 and self.n_others > 0:
            u = slice(0, self.n_others)  # the sensed UAVs' rows come first
            turned = (self.other_rotations @ object_velocity[..., u, None, :, None]).squeeze(-1)  # [*, n, n-1, k, 2]
            d_uu = rules.swept(torch.zeros_like(relative[..., :1, None, None, :]), velocity[..., None, None, :],
                               relative[..., u, None, :].unsqueeze(-4), turned.unsqueeze(-4))  # [*, n, K, n-1, k]
            checks.insert(0, torch.cat([d_uu.amin(-1), d[..., self.n_others:]], -1))
        return [torch.where(sensed, c - self.safe_distance, torch.inf).amin(-1) for c in checks]

    def correct(self, observation: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(the shielded action [*, n, 1], which UAV decisions it changed [*, n] bool) on plain tensors:
        ``observation`` [*, n, V, 4, 2] (any leading dimensions; ``n`` may be 1: one UAV onboard)."""
        return self._correct(observation, action)[:2]

    def _correct(self, observation: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """:meth:`correct`'s action and changed decisions, then the UAVs that decide (not arrived) [*, n]."""
        actor = action[..., 0].clamp(-1.0, 1.0)
        turns = torch.cat([actor.unsqueeze(-1), self.turns.expand(*actor.shape, -1)], -1)  # [*, n, 1 + K]
        heading, active = self.rules.heading_of(observation[..., 0, 1, :])
        margins = self._margins(observation, heading, active, turns)
        safe = margins[0] >= self.buffer
        for margin in margins[1:]:  # a looser check only where the stricter one leaves no safe turn
            safe = safe | (~safe.any(-1, keepdim=True) & (margin >= self.buffer))  # (ONNX has no bool Where)
        nearest = torch.where(safe, -(turns - actor.unsqueeze(-1)).abs(), -torch.inf).argmax(-1)
        choice = torch.where(safe.any(-1), nearest, margins[-1].argmax(-1))
        keep = safe[..., 0] | ~active  # an arrived UAV hovers; its action is ignored
        chosen = turns.gather(-1, choice.unsqueeze(-1))
        return torch.where(keep.unsqueeze(-1), action, chosen), ~keep, active

    def flying(self, tensordict: TensorDictBase, like: torch.Tensor) -> torch.Tensor | None:
        """``[B, 1, 1]``: the rows whose episode the shield flies under ``fly_probability`` < 1 (``None``: all)."""
        if self.fly_probability >= 1.0:
            self._flying = None
            return None
        start = tensordict.get("is_init", None)
        rows = like.shape[0]
        if start is None or like.ndim != 3:
            raise ValueError("OneStepShield: fly_probability < 1 needs the env's root 'is_init' [B, 1] and "
                             f"actions [B, n, 1]; got actions of shape {tuple(like.shape)}")
        draw = torch.rand(rows, device=like.device) < self.fly_probability
        carried = self._flying is not None and self._flying.shape[0] == rows  # the rows' episodes so far
        self._flying = torch.where(start.reshape(rows).to(torch.bool), draw, self._flying) if carried else draw
        return self._flying.view(rows, 1, 1)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        proposed = tensordict.get(self.in_keys[1])
        action, changed, active = self._correct(tensordict.get(self.in_keys[0]), proposed)
        flying = self.flying(tensordict, proposed)
        if flying is not None:
            action, changed = torch.where(flying, action, proposed), changed & flying[..., 0]
        self.last_overridden = int(changed.sum())
        tensordict.set(SHIELD_KEYS["proposed"], proposed.clamp(-1.0, 1.0))
        tensordict.set(SHIELD_KEYS["changed"], changed.unsqueeze(-1))
        tensordict.set(SHIELD_KEYS["deciding"], active.unsqueeze(-1))
        return tensordict.set(self.out_keys[0], action)
