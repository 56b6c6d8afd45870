"""``SwarmAvoidanceEnv``: n UAVs avoid m dynamic obstacles on the way to their targets.

The task of the CoDe paper as a batched TorchRL environment: one instance simulates
thousands of episodes with tensor arithmetic only, on a CPU or a GPU. This class ties the
parts together:

- ``rules.py``: the task's rules, written once for reading (:class:`TaskRules`);
- ``specs.py``: the arguments' allowed values and the TorchRL specs;
- ``workspace.py``: the batch-last state and scratch memory; ``state.py``: B-first
  access to it (``env.uav_pos``, ``env.get_state()``, ...);
- ``kernel.py``: the batched step; ``_scalar.py``: the step at B = 1 on the CPU in plain
  Python floats (there a tensor operation costs the same for one element as for a thousand);
  ``native.py``: the same step compiled (``backend="native"``, CPU);
- ``spawn.py``: starting episodes from ``scenario.py``'s scenarios.

See ``docs/environment.md`` for the observation layout, the rewards and the chosen open
parameters, and ``docs/performance.md`` for the throughput.
"""
from __future__ import annotations

import math
from typing import Callable, Iterable, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import _make_compatible_policy

from ._scalar import ScalarKernel
from .kernel import BatchedKernel
from .native import NON_FINITE_ACTION, NativeKernel, fill_columns, put_columns
from .partial import ResetObserver, merge_reset_rows, put_reset_rows, rows_mergeable
from .physics import wrap_angle
from .render import render_scene
from .rollout import DirectRollout
from .rules import TaskRules
from .spawn import Spawner
from .specs import check_arguments, make_specs, zero_metrics
from .state import StateAccess
from .workspace import Workspace

_MIN_DISTANCES = ("min_dist_u2u", "min_dist_u2o")


def _rule(name: str) -> property:
    """A read-only attribute of the env that is the parameter ``name`` of its rules (set once, at construction)."""
    return property(lambda self: getattr(self.rules, name), doc=f"``rules.{name}`` (read-only).")


class SwarmAvoidanceEnv(StateAccess, EnvBase):
    """Cooperative collision avoidance for a small UAV swarm (TorchRL ``EnvBase``).

    Keys (B = ``batch_size``, n = ``n_uavs``, m = ``n_obstacles``, V = n + m):

    - ``("agents", "observation")`` [B, n, V, 4, 2]: row 0 is the ego UAV, then the
      other UAVs, then the obstacles; features position, velocity, target position,
      original velocity; layers x, y. Rows of unseen objects are zero.
    - ``("agents", "visible")`` [B, n, V] bool; ``"state"`` [B, 6n + 4m].
    - ``("agents", "action")`` [B, n, 1] in [-1, 1] (values outside are clamped, NaN
      or inf raise ``ValueError``); heading change = action · ``max_turn``.
    - ``("agents", "reward")`` [B, n, 1] team reward; ``("agents", "individual_reward")``
      [B, n, 1] each UAV's r_i.
    - ``"done"``, ``"terminated"``, ``"truncated"`` [B, 1]; ``("metrics", ...)``.

    A ``"_step"`` mask [B] in the input of :meth:`step` (TorchRL writes it in
    ``rollout(break_when_any_done=False)`` once some environments are done) freezes
    the environments it marks False: their state and running metrics stay as they
    were. Stepping a done environment without a reset otherwise continues its
    physics (TorchRL's collectors and ``rollout`` reset or freeze it first).
    """

    batch_locked = True

    arena, dt, max_steps, uav_speed = _rule("arena"), _rule("dt"), _rule("max_steps"), _rule("uav_speed")
    sensing_range, fov_deg, d_obs, d_v2v = _rule("sensing_range"), _rule("fov_deg"), _rule("d_obs"), _rule("d_v2v")
    target_radius, max_turn, reward_mode = _rule("target_radius"), _rule("max_turn"), _rule("reward")
    reward_direction, leave_arena, timeout = _rule("reward_direction"), _rule("leave_arena"), _rule("timeout")
    # on the success step, the reward the arrived swarm would collect (1 per step) up to the horizon
    absorbing_success = _rule("absorbing_success")
    r_energy = _rule("r_energy")  # paid per radian of heading change (the energy cost E_n)
    observe_time = _rule("observe_time")  # "state" ends with the share of the horizon left
    r_collide, r_target, r_exit = _rule("r_collide"), _rule("r_target"), _rule("r_exit")

    def __init__(
        self,
        n_uavs: int = 2,
        n_obstacles: int = 1,
        *,
        batch_size: int | Sequence[int] = 1,
        arena_width: float = 300.0,
        arena_length: float = 300.0,
        dt: float = 1.0,
        max_steps: int = 60,
        uav_speed: float = 10.0,
        obstacle_speed: float = 5.0,
        sensing_range: float = 100.0,
        fov_deg: float = 270.0,
        d_obs: float = 10.0,
        d_v2v: float = 10.0,
        target_radius: float = 15.0,
        max_turn_deg: float = 90.0,
        reward: str = "ave",
        reward_direction: str = "target",
        leave_arena: str = "truncate",
        timeout: str = "truncate",
        absorbing_success: bool = False,
        r_energy: float = 0.0,
        observe_time: bool = False,
        r_collide: float = -10.0,
        r_target: float = 10.0,
        r_exit: float = 0.0,
        formation_spacing: float = 30.0,
        n_waypoints: int = 3,
        path_jitter: float = 20.0,
        meet_time: tuple[float, float] = (8.0, 16.0),
        approach_cone_deg: float = 60.0,
        aim_jitter: float = 4.0,
        record_trajectories: bool = False,
        backend: str = "torch",
        device: torch.device | str | None = "cpu",
        seed: int | None = None,
    ) -> None:
        B = check_arguments(locals())
        super().__init__(device=device, batch_size=torch.Size((B,)))
        # leave_arena / timeout "truncate" cut the episode (TD targets bootstrap through it, as if the
        # mission went on); "terminate" makes flying out / running out of time a failed mission
        self.rules = TaskRules(
            arena=(float(arena_width), float(arena_length)), dt=float(dt), max_steps=max_steps,
            uav_speed=float(uav_speed), sensing_range=float(sensing_range), fov_deg=float(fov_deg), d_obs=float(d_obs),
            d_v2v=float(d_v2v), target_radius=float(target_radius), max_turn=math.radians(max_turn_deg), reward=reward,
            reward_direction=reward_direction, leave_arena=leave_arena, timeout=timeout,
            absorbing_success=absorbing_success, r_energy=float(r_energy), observe_time=observe_time,
            r_collide=float(r_collide), r_target=float(r_target), r_exit=float(r_exit),
        )
        self.n_uavs, self.n_obstacles, self.n_waypoints = n_uavs, n_obstacles, n_waypoints
        self.n_objects = n_uavs + n_obstacles
        self.obstacle_speed = float(obstacle_speed)
        self.scenario_kwargs = dict(
            n_uavs=n_uavs, n_obstacles=n_obstacles, arena_width=float(arena_width), arena_length=float(arena_length),
            uav_speed=float(uav_speed), obstacle_speed=float(obstacle_speed),
            formation_spacing=float(formation_spacing),
            n_waypoints=n_waypoints, path_jitter=float(path_jitter), meet_time=tuple(float(t) for t in meet_time),
            approach_cone_deg=float(approach_cone_deg), aim_jitter=float(aim_jitter),
        )
        self.record_trajectories = record_trajectories
        self.state_dim = 6 * n_uavs + 4 * n_obstacles + int(observe_time)
        self._agents_bs = torch.Size([B, n_uavs])
        for name, spec in make_specs(B, n_uavs, n_obstacles, self.state_dim, self.device).items():
            setattr(self, name, spec)
        self._action_shape = torch.Size((B, n_uavs, 1))  # checked on every step: one Size comparison
        self._done_shape = torch.Size((B, 1))
        self._ws = Workspace(self.rules, n_uavs, n_obstacles, n_waypoints, B, self.device)
        self._ws.refresh_arrival()
        self._kernel = BatchedKernel(self.rules, self._ws, self.device)
        # "native": the step compiled (built on first use; CPU only), the same formulas in one pass per
        # environment; "torch": the batched tensor kernel, and at B = 1 on the CPU the step in plain
        # Python floats (several times faster than a hundred tensor operations on one element each)
        self.backend = backend
        self._native = NativeKernel(self.rules, self._ws, self.device) if backend == "native" else None
        self._scalar = ScalarKernel(self.rules, self._ws, n_uavs, n_obstacles, self.state_dim)
        self.use_scalar_step = B == 1 and self.device.type == "cpu" and backend == "torch"
        self._rng = torch.Generator(device=self.device)
        self._spawn = Spawner(self.rules, self._ws, self._rng, self.device, self.scenario_kwargs)
        self._spawn.native = self._native
        self._reset_observer = ResetObserver(self.rules, self._ws, self.device)
        self._set_seed(seed)
        # running metrics (a plain dict, so updating them costs no Module attribute logic):
        # always replaced, never written in place, so a tensordict returned earlier keeps
        # the values it was returned with
        self._metric = self._zero_metrics()
        self._rows_template: TensorDict | None = None
        self.history: list[dict[str, torch.Tensor]] = []

    @property
    def rng(self) -> torch.Generator:
        """The generator of the scenarios. Accessing it (to save or restore its state) discards the
        scenarios drawn ahead for partial resets, so what follows depends only on its state."""
        self._spawn.discard_pool()
        return self._rng

    def _zero_metrics(self) -> dict[str, torch.Tensor]:
        return zero_metrics(self.batch_size[0], self.n_uavs, self.rules.no_pair, self.device)

    def _set_seed(self, seed: int | None) -> int | None:
        if seed is None:
            seed = int(torch.empty((), dtype=torch.int64).random_().item())
        self._rng.manual_seed(int(seed))
        self._spawn.discard_pool()
        return seed

    # ------------------------------------------------------------------ outputs
    def _pack(self, agents: dict, root: dict, metrics: dict[str, torch.Tensor] | None = None) -> TensorDict:
        """Output tensordict built without per-leaf validation (every shape is right by construction);
        ``metrics``: the running metrics by default."""
        dev = self.device
        root["agents"] = TensorDict._new_unsafe(agents, batch_size=self._agents_bs, device=dev)
        root["metrics"] = TensorDict._new_unsafe(dict(self._metric if metrics is None else metrics),
                                                 batch_size=self.batch_size, device=dev)
        return TensorDict._new_unsafe(root, batch_size=self.batch_size, device=dev)

    def _record(self) -> None:
        if self.record_trajectories:
            self.history.append({
                "uav_pos": self.uav_pos.clone(), "obs_pos": self.obs_pos.clone(),
                "uav_heading": self.uav_heading.clone(), "arrived": self.arrived.clone(),
                "collision": self._metric["collision"].clone(), "steps": self._metric["steps"].clone(),
            })

    def observe(self) -> TensorDict:
        """The observation of the current state without stepping: ``("agents", "observation" | "visible")``,
        ``"state"`` and ``"metrics"`` (useful after setting positions or headings through the properties)."""
        obs, visible, state = self._observe_all()
        return self._pack({"observation": obs, "visible": visible}, {"state": state})

    def _observe_all(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        if self._native is not None:
            return self._native.observe(self._metric["steps"])
        self._kernel.prepare_observation()
        return self._kernel.observe(self._metric["steps"])

    # ------------------------------------------------------------------ TorchRL API
    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        B = self.batch_size[0]
        mask = None
        if tensordict is not None:
            mask = tensordict.get("_reset", None)
            if mask is not None:
                mask = mask.reshape(B)
        full = mask is None or bool(mask.all())
        if full:
            t = self._spawn.draw_all(B)
            self._spawn.write(t, slice(None))
            self._metric = self._zero_metrics()
            self._metric["min_dist_u2u"], self._metric["min_dist_u2o"] = t["min_dist_u2u"], t["min_dist_u2o"]
        else:
            idx = mask.nonzero().squeeze(-1)
            if idx.numel():
                self._begin_episodes(idx)
        if not full and not idx.numel():
            obs, visible, state = self._no_observation()
        elif not full and self._native is not None:
            obs, visible, state = self._native.observe(self._metric["steps"], idx)
        elif not full and self._reset_observer.worthwhile(idx.numel()):
            # only the reset rows are used (TorchRL keeps the others from the step): observe just those
            self._kernel.prepare_headings()
            obs, visible, state = self._reset_observer.observe(idx, self._metric["steps"])
        else:
            obs, visible, state = self._observe_all()
        if self.record_trajectories and (full or bool(mask[0])):
            self.history = []
            self._record()
        return self._reset_rows(obs, visible, state, dict(self._metric))

    def step_and_maybe_reset(self, tensordict: TensorDictBase) -> tuple[TensorDictBase, TensorDictBase]:
        """TorchRL's step and partial reset (what ``rollout`` with auto-reset and collectors call), with the
        finished environments' new episodes written straight into the next root tensordict.

        The same result as ``EnvBase.step_and_maybe_reset`` (``tests/test_env_partial_reset.py``), without
        a full-batch reset tensordict to build and merge; anything but the plain case (hooks, recorded
        trajectories, other devices, tensordicts of other types) takes TorchRL's path.
        """
        if not self._direct_steps_apply() or tensordict.device != self.device:
            return super().step_and_maybe_reset(tensordict)
        tensordict = self.step(tensordict)
        root = self._step_mdp(tensordict)
        done = root._get_str("done", None) if type(root) is TensorDict else None
        if done is None or done.shape != self._done_shape:
            return tensordict, self.maybe_reset(root)
        if not bool(done.any()):
            return tensordict, root
        if bool(done.all()) or not rows_mergeable(root, self._reset_rows_template()):
            return tensordict, self.maybe_reset(root)  # a full reset, or unusual structures: TorchRL's merge
        idx = done.view(-1).nonzero().squeeze(-1)
        put_reset_rows(root, self._start_episodes(idx), idx)
        return tensordict, root

    def rollout(
        self,
        max_steps: int,
        policy: Callable[[TensorDictBase], TensorDictBase] | None = None,
        callback: Callable | None = None,
        *,
        actions: Iterable | None = None,
        auto_reset: bool = True,
        auto_cast_to_device: bool = False,
        break_when_any_done: bool | None = None,
        break_when_all_done: bool | None = None,
        return_contiguous: bool | None = False,
        tensordict: TensorDictBase | None = None,
        set_truncated: bool = False,
        out=None,
        trust_policy: bool = False,
        storing_device=None,
        set_state: bool | None = None,
    ) -> TensorDictBase:
        """TorchRL's ``EnvBase.rollout``. With auto-reset and no early stop (``auto_reset=True,
        break_when_any_done=False``) and nothing else asked of it (:meth:`DirectRollout.applies
        <code_torchrl.envs.rollout.DirectRollout.applies>`), each step is written into a time-major stage that
        is flushed into the result's ``[B, T]`` buffers every few steps (:mod:`code_torchrl.envs.rollout`): the
        same tensordict, tensor for tensor, without a per-step copy and the stacking at the end."""
        args = {key: val for key, val in locals().items() if key not in ("self", "__class__")}
        if not DirectRollout.applies(self, args):
            return super().rollout(**args)
        # the policy as TorchRL's rollout prepares it (a random one where none is given)
        policy = self.rand_action if policy is None else _make_compatible_policy(
            policy, self.observation_spec, env=self, fast_wrap=True, trust_policy=trust_policy)
        return DirectRollout(self).run(max_steps, policy, self.reset(tensordict, set_state=set_state),
                                       True if return_contiguous is None else bool(return_contiguous))

    def _direct_steps_apply(self) -> bool:
        """Whether the direct step-and-reset (and rollout) gives TorchRL's result: no hooks, recorded
        trajectories, compiled or natively auto-resetting step, or nested reset keys."""
        return (self._post_step_mdp_hooks is None and not self.record_trajectories
                and self.__dict__.get("_compiled_step_and_maybe_reset", None) is None
                and not self.__dict__.get("_torchrl_native_autoreset", False) and self.reset_keys == ["_reset"])

    def _reset_rows_template(self) -> TensorDict:
        """The structure of :meth:`_start_episodes`'s output (no rows), to check a root tensordict against."""
        if self._rows_template is None:
            obs, visible, state = self._no_observation()
            self._rows_template = self._reset_rows(obs[:0], visible[:0], state[:0],
                                                   {key: val[:0] for key, val in self._metric.items()})
        return self._rows_template

    def _start_episodes(self, idx: torch.Tensor) -> TensorDict:
        """New episodes in the environments ``idx`` (a non-empty index tensor); their reset outputs, k rows."""
        self._begin_episodes(idx)
        obs, visible, state = self._observe_rows(idx, self._metric["steps"])
        return self._reset_rows(obs, visible, state,
                                {key: val.index_select(0, idx) for key, val in self._metric.items()})

    def _observe_rows(self, idx: torch.Tensor, steps: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Observation, visibility and state of the environments ``idx`` only (k rows): the new episodes'."""
        if self._native is not None:
            return self._native.observe(steps, idx, compact=True)
        if self._reset_observer.worthwhile(idx.numel()):
            self._kernel.prepare_headings()
            return self._reset_observer.observe(idx, steps, compact=True)
        return tuple(x.index_select(0, idx) for x in self._observe_all())

    def _begin_episodes(self, idx: torch.Tensor, in_place: bool = False) -> None:
        """Scenarios from the pool for the environments ``idx``, and their running metrics restarted (in new
        tensors, or ``in_place`` in the current ones: the direct rollout's buffers, which nothing has read yet)."""
        t = self._spawn.draw_some(idx.numel())
        self._spawn.write(t, idx)
        if in_place:
            restart = [key for key in self._metric if key not in _MIN_DISTANCES]
            put_columns(self._native, [self._metric[key] for key in _MIN_DISTANCES], [t[key] for key in _MIN_DISTANCES],
                        idx, 0)
            fill_columns(self._native, [self._metric[key] for key in restart], [0.0] * len(restart), idx, 0)
            return
        self._metric = {key: (val.index_copy(0, idx, t[key]) if key in _MIN_DISTANCES else val.index_fill(0, idx, 0))
                        for key, val in self._metric.items()}

    def _reset_rows(self, obs: torch.Tensor, visible: torch.Tensor, state: torch.Tensor,
                    metrics: dict[str, torch.Tensor]) -> TensorDict:
        """A reset's outputs for k environments (all B, or the reset ones), as a tensordict of batch [k]
        (built without per-leaf validation, in :meth:`_pack`'s key order)."""
        k, dev = obs.shape[0], self.device
        false = torch.zeros(k, 1, dtype=torch.bool, device=dev)
        agents = {"observation": obs, "visible": visible,
                  "individual_reward": torch.zeros(k, self.n_uavs, 1, device=dev)}
        return TensorDict._new_unsafe({
            "state": state, "done": false, "terminated": false.clone(), "truncated": false.clone(),
            "agents": TensorDict._new_unsafe(agents, batch_size=torch.Size((k, self.n_uavs)), device=dev),
            "metrics": TensorDict._new_unsafe(metrics, batch_size=torch.Size((k,)), device=dev),
        }, batch_size=torch.Size((k,)), device=dev)

    def _no_observation(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Zero observation, visibility and state: the rows of a partial reset that resets nothing."""
        B, n, V, dev = self.batch_size[0], self.n_uavs, self.n_objects, self.device
        return (torch.zeros(B, n, V, 4, 2, device=dev), torch.zeros(B, n, V, dtype=torch.bool, device=dev),
                torch.zeros(B, self.state_dim, device=dev))

    def _reset_proc_data(self, tensordict: TensorDictBase | None, tensordict_reset: TensorDictBase) -> TensorDictBase:
        """TorchRL's processing of a reset's output; a partial reset's rows are merged by
        :func:`~code_torchrl.envs.partial.merge_reset_rows` (same result, without a bool-mask
        ``where`` over every leaf)."""
        reset = None if tensordict is None else tensordict.get("_reset", None)
        if reset is None or reset.shape != self._done_shape or self.reset_keys != ["_reset"] or bool(reset.all()):
            return super()._reset_proc_data(tensordict, tensordict_reset)
        self._complete_done(self.full_done_spec, tensordict_reset)
        self._reset_check_done(tensordict, tensordict_reset)
        if merge_reset_rows(tensordict, tensordict_reset):
            return tensordict
        return super()._reset_proc_data(tensordict, tensordict_reset)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = self._action(tensordict)
        out = self._advance(action, tensordict.get("_step", None))
        self._record()
        return self._pack(
            {"observation": out["observation"], "visible": out["visible"],
             "individual_reward": out["individual_reward"], "reward": out["reward"]},
            {"state": out["state"], "done": out["done"],
             "terminated": out["terminated"], "truncated": out["truncated"]},
        )

    def _action(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The action [B, n, 1] of ``tensordict``, its shape checked (one ``Size`` comparison)."""
        action = tensordict.get(("agents", "action"))
        if action.shape != self._action_shape:
            raise ValueError(f"SwarmAvoidanceEnv.step: ('agents', 'action') has shape {list(action.shape)}; "
                             f"allowed: {list(self._action_shape)} (batch, UAVs, 1), as action_spec says")
        return action

    def _advance(self, action: torch.Tensor, partial: torch.Tensor | None) -> dict[str, torch.Tensor]:
        """One step of the physics with ``action`` [B, n, 1]: the step's outputs (``self._metric`` updated)."""
        if self.use_scalar_step and partial is None:
            out, self._metric = self._scalar.step(action, self._metric)
            return out
        return self._batched_step(action.view(self._agents_bs), partial)

    @staticmethod
    def _check_finite(action: torch.Tensor) -> None:
        if not math.isfinite(float(action.sum())) and not bool(torch.isfinite(action).all()):
            raise ValueError(NON_FINITE_ACTION)

    def _batched_step(self, action: torch.Tensor, partial: torch.Tensor | None) -> dict[str, torch.Tensor]:
        """The batched kernel's step; the environments that ``partial`` [B] marks False stay as they were."""
        self._check_finite(action)
        snap = None
        if partial is not None:
            partial = partial.reshape(self.batch_size[0])
            if bool(partial.all()):
                partial = None
            else:
                snap = self._snapshot()
        kernel = self._kernel if self._native is None else self._native
        out, self._metric = kernel.step(action, self._metric)
        if snap is not None:
            self._restore(snap, ~partial)
        return out

    # ------------------------------------------------------------------ extras
    def path_following_action(self) -> torch.Tensor:
        """Action [B, n, 1] that turns each UAV toward its current waypoint (straight flight along its path)."""
        ws = self._ws
        to_target = ws.target_xy - ws.uav_xy  # [n, 2, B]
        desired = torch.atan2(to_target[:, 1], to_target[:, 0])
        turn = wrap_angle(desired - (ws.heading_plus_pi_nb - math.pi))
        return (turn / self.max_turn).clamp(-1.0, 1.0).t().unsqueeze(-1).contiguous()

    def render(self, env_index: int = 0, **kwargs):
        """RGB image [H, W, 3] uint8 of one environment (see :func:`code_torchrl.envs.render.render_scene`)."""
        return render_scene(self, env_index=env_index, **kwargs)
