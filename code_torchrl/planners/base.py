"""The common policy interface of planners and trained actors.

Every policy is a TorchRL ``TensorDictModuleBase`` that reads a tensordict of the swarm
environment and writes ``("agents", "action")`` ``[B, n, 1]`` in ``[-1, 1]`` (heading
change / ``max_turn``), so it can be passed to ``env.rollout``, a collector or
:func:`code_torchrl.evaluation.run_episodes` unchanged.

Scene knowledge: conventional planners are given full knowledge of the scene (the
positions and velocities of all UAVs and obstacles and every UAV's waypoints), as in the
E2Coop paper, where intruders are assumed to be tracked. Rather than decoding that from
the normalised ``"state"`` vector (which has no waypoints beyond the current one and no
headings of arrived UAVs), a planner is *bound* to the environment once with
:meth:`Policy.bind` and reads the environment's attributes (``uav_pos``,
``uav_heading``, ``obs_pos``, ``obs_vel``, ``waypoints``, ``wp_index``, ``arrived``, ...)
at every call. The tensordict passed to ``forward`` must therefore describe the
environment's current state, which is what ``env.rollout`` and the evaluation loop do
(the policy is always called on the latest observation before ``env.step``).

Trained actors (:class:`ActorPolicy`) need nothing but the tensordict: they act on
``("agents", "observation")`` only (decentralised execution) and carry their GRU state
through ``("agents", "rnn_hidden")``.
"""
from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential

from code_torchrl.environment import base_env
from code_torchrl.models import GRUActor, OneStepShield, make_policy
from code_torchrl.trained_actor import load_actor

ACTION_KEY = ("agents", "action")


class Policy(TensorDictModuleBase):
    """Base class: TensorDict in, ``("agents", "action")`` out.

    Subclasses implement :meth:`act` (returning ``[B, n]`` or ``[B, n, 1]`` actions) and,
    when they need the scene, set ``needs_env = True`` and read ``self.env`` (the bound
    ``SwarmAvoidanceEnv``). ``reset_rows(mask)`` clears per-episode internal state of the
    rows in ``mask`` (``[B]`` bool); it is called automatically for rows whose
    environment step counter is 0 (a fresh episode).

    ``last_planned`` is the number of UAV decisions in the last call that needed real
    planning (for example E2Coop's particle swarm runs); policies that plan every UAV
    every step report ``B · n``.
    """

    needs_env: bool = False
    name: str = "policy"

    def __init__(self) -> None:
        super().__init__()
        self.in_keys = [("agents", "observation")]
        self.out_keys = [ACTION_KEY]
        self.env = None
        self.last_planned = 0

    # ------------------------------------------------------------------ binding
    def bind(self, env: Any) -> "Policy":
        """Attach the environment whose scene the planner reads (a base env or a ``TransformedEnv``)."""
        self.env = base_env(env)
        self.reset_rows(None)
        return self

    def _require_env(self):
        if self.env is None:
            raise RuntimeError(f"{type(self).__name__} reads the scene from the environment: "
                               "call policy.bind(env) first")
        return self.env

    def reset_rows(self, mask: torch.Tensor | None) -> None:
        """Clear per-episode state of the rows in ``mask`` (all rows when ``None``)."""

    # ------------------------------------------------------------------ forward
    def act(self, tensordict: TensorDictBase) -> torch.Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.needs_env:
            env = self._require_env()
            fresh = env.step_count == 0
            if bool(fresh.any()):
                self.reset_rows(fresh)
        action = self.act(tensordict)
        B = tensordict.batch_size[0] if tensordict.batch_dims else 1
        action = action.reshape(B, -1, 1).to(torch.float32).clamp(-1.0, 1.0)
        tensordict.set(ACTION_KEY, action)
        return tensordict


def done_rows(tensordict: TensorDictBase) -> torch.Tensor | None:
    """``[B]`` bool of rows whose episode has already ended (root ``"done"``), if present."""
    done = tensordict.get("done", None)
    if done is None:
        return None
    return done.reshape(-1).to(torch.bool)


class StraightPolicy(Policy):
    """Flies the pre-planned path: turns each UAV toward its current waypoint (no avoidance)."""

    needs_env = True
    name = "straight"

    def act(self, tensordict: TensorDictBase) -> torch.Tensor:
        self.last_planned = 0
        return self._require_env().path_following_action()


class RandomPolicy(Policy):
    """Uniform random heading changes in ``[-1, 1]`` from its own seeded generator."""

    name = "random"

    def __init__(self, seed: int = 0) -> None:
        super().__init__()
        self.generator = torch.Generator().manual_seed(int(seed))

    def act(self, tensordict: TensorDictBase) -> torch.Tensor:
        shape = tensordict.get(("agents", "observation")).shape[:2]
        self.last_planned = 0
        return torch.rand(*shape, 1, generator=self.generator) * 2 - 1


class ActorPolicy(Policy):
    """A trained GRU actor behind the same interface (deterministic actions).

    Wraps ``code_torchrl.models.make_policy(actor)``. The environment must carry the
    actor's recurrent state: ``code_torchrl.environment.make_env(cfg, batch, seed, actor)``
    builds it with ``InitTracker()`` and ``actor.make_primer()``.
    """

    name = "actor"

    def __init__(self, actor: GRUActor, config: dict | None = None, label: str | None = None,
                 shield_buffer: float | None = None, shield_other_turns: int = 1) -> None:
        super().__init__()
        self.actor = actor
        self.config = config or {}
        self.module = make_policy(actor)
        self.in_keys = list(self.module.in_keys)
        self.out_keys = list(self.module.out_keys)
        if label:
            self.name = label
        # with a buffer, the actor flies through models.OneStepShield, built from the bound env's rules
        self.shield_buffer, self.shield_other_turns = shield_buffer, int(shield_other_turns)
        self.needs_env = shield_buffer is not None

    @classmethod
    def from_checkpoint(cls, path: str, device: str = "cpu", label: str | None = None,
                        shield_buffer: float | None = None, swarm: tuple[int, int] | None = None,
                        which: str = "best", shield_other_turns: int = 1) -> "ActorPolicy":
        """A checkpoint's actor (``which``: the one chosen on validation seeds or the ``"last"``);
        ``swarm=(n_uavs, n_obstacles)`` for another swarm (set encoder actors)."""
        actor, config = load_actor(str(path), device=device, which=which, swarm=swarm)
        return cls(actor, config, label=label, shield_buffer=shield_buffer, shield_other_turns=shield_other_turns)

    def bind(self, env: Any) -> "Policy":
        super().bind(env)
        if self.shield_buffer is not None:
            shield = OneStepShield.for_env(self.env, buffer=self.shield_buffer, other_turns=self.shield_other_turns)
            self.module = TensorDictSequential(make_policy(self.actor), shield)
        return self

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = self.module(tensordict)
        B, n = tensordict.get(("agents", "observation")).shape[:2]
        self.last_planned = B * n
        return out


class ShieldedPolicy(Policy):
    """Any policy (a planner, or an actor's :class:`ActorPolicy` without a shield) flown through
    :class:`~code_torchrl.models.OneStepShield`, built from the bound env's rules: so a
    non-learning policy through the shield can be set beside a learned one through it."""

    needs_env = True

    def __init__(self, inner: Policy, buffer: float = 1.0, other_turns: int = 1) -> None:
        super().__init__()
        self.inner, self.buffer, self.other_turns = inner, float(buffer), int(other_turns)
        self.in_keys, self.out_keys = list(inner.in_keys), list(inner.out_keys)
        self.name = f"{inner.name}+shield"
        self.shield: OneStepShield | None = None

    def bind(self, env: Any) -> "Policy":
        super().bind(env)
        if self.inner.needs_env:
            self.inner.bind(env)
        self.shield = OneStepShield.for_env(self.env, buffer=self.buffer, other_turns=self.other_turns)
        return self

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.shield is None:
            self._require_env()
        tensordict = self.shield(self.inner(tensordict))
        self.last_planned = self.inner.last_planned
        return tensordict
