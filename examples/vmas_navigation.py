"""CoDe on VMAS's ``navigation`` scenario through TorchRL's own ``VmasEnv``, in one file.

    pip install -c constraints.txt -e ".[vmas]"     # VMAS, the example's one extra dependency
    python examples/vmas_navigation.py --agents 3 --envs 32 --episodes 1280 --max-steps 50

Every agent steers a 2-D force towards its own goal while avoiding the others. The
environment is TorchRL's ``VmasEnv``; from this project come only the loss
(``CoDeLoss``: centralised critic, counterfactual coalition baseline) and its networks
(the shared recurrent actor ``GRUActor`` and ``CentralCritic``). Unlike the swarm
environment, VMAS has no global state, so the critic sees the joint observation and the
joint action only (``state_dim=None``, ``use_state=False``).

Keys: VMAS writes ``("agents", "observation")`` ``[B, n, obs_dim]``, reads
``("agents", "action")`` ``[B, n, 2]`` in the action box of ``env.full_action_spec`` and
writes ``("next", "agents", "reward")`` ``[B, n, 1]`` (the same team reward for every
agent) and ``"done"``/``"terminated"`` ``[B, 1]`` at the root. The policy acts in
``[-1, 1]^2`` and writes that action to ``("agents", "unit_action")``; a last module maps
it to the environment's box. The loss learns from the ``[-1, 1]`` action, which
``loss.set_keys(action=...)`` points it to.

Data path, as in ``code-train``: a TorchRL ``Collector`` yields complete episodes
padded in time (``trajs_per_batch``, ``traj_format="padded"``) -> an episodic replay
buffer (one padded episode per row) -> ``[E, T]`` batches -> ``CoDeLoss`` -> Adam ->
``SoftUpdate`` of the target critic.
"""
from __future__ import annotations

import argparse
import time

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs import Compose, InitTracker, StepCounter, TransformedEnv
from torchrl.envs.libs.vmas import VmasEnv
from torchrl.objectives import SoftUpdate

from code_torchrl.buffer import MASK_KEY, EpisodeReplayBuffer
from code_torchrl.losses import CoDeLoss
from code_torchrl.models import CentralCritic, EpsilonMixExploration, GRUActor

OBS = ("agents", "observation")
LOC = ("agents", "loc")  # the actor's deterministic action in [-1, 1]^d
UNIT_ACTION = ("agents", "unit_action")  # the explored action in [-1, 1]^d: what the loss learns from


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--agents", type=int, default=3)
    p.add_argument("--envs", type=int, default=32, help="parallel VMAS environments (= episodes per iteration)")
    p.add_argument("--episodes", type=int, default=1280, help="episodes to collect in total")
    p.add_argument("--max-steps", type=int, default=50, help="episode length (time limit)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu")
    p.add_argument("--updates-per-iter", type=int, default=32, help="gradient steps per collected batch")
    p.add_argument("--batch-episodes", type=int, default=32, help="episodes per gradient step")
    p.add_argument("--buffer-episodes", type=int, default=5000)
    p.add_argument("--actor-lr", type=float, default=5e-4)
    p.add_argument("--critic-lr", type=float, default=1e-3)
    p.add_argument("--gamma", type=float, default=0.99)
    p.add_argument("--tau", type=float, default=0.01)
    p.add_argument("--actor-update", choices=("stochastic", "dpg"), default="stochastic",
                   help="CoDeLoss actor update: Lemma 1's Gaussian policy gradient or the deterministic one")
    p.add_argument("--num-samples", type=int, default=10, help="K uniform actions per coalition")
    p.add_argument("--sigma", type=float, default=0.2, help="std of the Gaussian policy (stochastic update)")
    p.add_argument("--eps-start", type=float, default=0.5)
    p.add_argument("--eps-end", type=float, default=0.05)
    p.add_argument("--noise-std", type=float, default=0.5)
    p.add_argument("--grad-clip", type=float, default=10.0)
    p.add_argument("--threads", type=int, default=1,
                   help="torch CPU threads (0: torch's default); the networks are small, one thread is often fastest")
    return p.parse_args(argv)


class ToBox(nn.Module):
    """``[-1, 1]^d`` -> the environment's action box ``[low, high]`` (per component)."""

    def __init__(self, low: torch.Tensor, high: torch.Tensor):
        super().__init__()
        self.register_buffer("centre", (high + low) / 2)
        self.register_buffer("radius", (high - low) / 2)

    def forward(self, unit_action: torch.Tensor) -> torch.Tensor:
        return self.centre + self.radius * unit_action


def make_env(args: argparse.Namespace) -> TransformedEnv:
    # VmasEnv(max_steps=...) would flag the time limit as "terminated"; StepCounter flags it
    # as "truncated" instead (and sets "done"), so the critic bootstraps at the time limit
    # and "terminated" means only what the scenario says (every agent on its goal).
    base = VmasEnv(scenario="navigation", num_envs=args.envs, n_agents=args.agents, continuous_actions=True,
                   device=args.device, seed=args.seed)
    # InitTracker writes "is_init" (resets the GRU); main appends the actor's primer (GRU state)
    return TransformedEnv(base, Compose(StepCounter(max_steps=args.max_steps), InitTracker()))


def main(argv=None) -> dict:
    args = parse_args(argv)
    torch.manual_seed(args.seed)
    if args.threads:
        torch.set_num_threads(args.threads)
    env = make_env(args)
    n = args.agents
    obs_dim = env.observation_spec[OBS].shape[-1]
    action_spec = env.full_action_spec[env.action_key]  # [B, n, d], bounded
    d = action_spec.shape[-1]
    low, high = action_spec.space.low[0, 0], action_spec.space.high[0, 0]  # [d]

    # networks: the actor is shared by the agents; the critic has no state branch
    actor = GRUActor(obs_dim, n, action_dim=d, observation_key=OBS, out_key=LOC).to(args.device)
    env.append_transform(actor.make_primer())
    critic = CentralCritic(n, obs_dim, None, action_dim=d).to(args.device)
    # a = pi(o)(1 - eps) + N(0, noise_std) eps, clipped to [-1, 1]; eps annealed per episode
    exploration = EpsilonMixExploration(eps_init=args.eps_start, eps_end=args.eps_end, annealing_episodes=args.episodes,
                                        noise_std=args.noise_std, loc_key=LOC, action_key=UNIT_ACTION).to(args.device)
    to_box = TensorDictModule(ToBox(low, high), in_keys=[UNIT_ACTION], out_keys=[env.action_key]).to(args.device)
    policy = TensorDictSequential(actor, exploration, to_box)

    # the loss reads the environment's key names; only the action differs from its defaults
    loss = CoDeLoss(actor, critic, n_agents=n, use_state=False, actor_update=args.actor_update,
                    num_samples=args.num_samples, gamma=args.gamma, sigma=args.sigma,
                    normalize_advantage=args.actor_update == "stochastic")
    loss.set_keys(observation=OBS, action=UNIT_ACTION, loc=LOC, reward=env.reward_key,
                  done="done", terminated="terminated", is_init="is_init", mask=MASK_KEY)
    target_update = SoftUpdate(loss, tau=args.tau)
    actor_params = list(loss.actor_network_params.values(True, True))
    critic_params = list(loss.value_network_params.values(True, True))
    optim = torch.optim.Adam([{"params": actor_params, "lr": args.actor_lr},
                              {"params": critic_params, "lr": args.critic_lr}])
    start_params = [p.detach().clone() for p in actor_params + critic_params]

    # the keys the loss reads, one padded episode per buffer row
    keys = [OBS, UNIT_ACTION, "is_init", MASK_KEY, ("next", *OBS), ("next", *env.reward_key),
            ("next", "done"), ("next", "terminated")]
    buffer = EpisodeReplayBuffer(args.buffer_episodes, args.max_steps, args.batch_episodes, keys=keys,
                                 device=args.device)
    collector = Collector(env, policy, frames_per_batch=args.envs * args.max_steps, total_frames=-1,
                          trajs_per_batch=args.envs, traj_format="padded")

    history = {"episode_reward": [], "losses": []}
    episodes, updates, t0 = 0, 0, time.perf_counter()
    try:
        for batch in collector:  # [k, t] complete episodes, padded in time
            k = batch.shape[0]
            mask = batch[MASK_KEY]
            team_reward = batch[("next", *env.reward_key)].mean((-2, -1))  # [k, t]: identical for all agents
            episode_reward = (team_reward * mask).sum(-1).mean().item()
            episodes += k
            exploration.step(k)
            buffer.extend(batch)
            info = {}
            if len(buffer) >= args.batch_episodes:
                for _ in range(args.updates_per_iter):
                    out = loss(buffer.sample())
                    optim.zero_grad(set_to_none=True)
                    (out["loss_actor"] + out["loss_value"]).backward()
                    torch.nn.utils.clip_grad_norm_(actor_params, args.grad_clip)
                    torch.nn.utils.clip_grad_norm_(critic_params, args.grad_clip)
                    optim.step()
                    target_update.step()
                    updates += 1
                info = {key: out[key].item() for key in ("loss_actor", "loss_value", "q_tot", "td_error")}
                history["losses"].append(info)
            collector.update_policy_weights_()
            history["episode_reward"].append(episode_reward)
            print(f"episodes {episodes:5d}  updates {updates:5d}  reward {episode_reward:8.3f}  "
                  f"eps {float(exploration.eps):.3f}  "
                  + "  ".join(f"{key} {value:.4f}" for key, value in info.items())
                  + f"  {time.perf_counter() - t0:6.1f}s", flush=True)
            if episodes >= args.episodes:
                break
    finally:
        collector.shutdown()
    change = [(p.detach() - p0).norm().item() for p, p0 in zip(actor_params + critic_params, start_params)]
    history.update(episodes=episodes, updates=updates,
                   actor_change=sum(change[: len(actor_params)]), critic_change=sum(change[len(actor_params):]))
    return history


if __name__ == "__main__":
    main()
