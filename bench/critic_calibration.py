"""Does the centralised critic see a collision coming? Its Q against what the episodes paid.

    python bench/critic_calibration.py runs/mission/3u2o-ave/code/seed0-<hash>/checkpoint.pt --episodes 200

Flies the deterministic actor of a checkpoint of a centralised-critic learner (CoDe, Naive
Default, MADDPG) on ``--episodes`` seeded episodes and evaluates the trained critic
(member 0 of twin critics) on the joint actions actually flown. For the last ``--lookback``
steps before each episode's end it reports, by how the episode ended, the critic's mean
``Q(s, o, a)`` beside the mean discounted return that followed (the episodes end by
termination under the mission objective, so nothing is bootstrapped). A critic that fits
the successes but not the collisions ranks a doomed joint action as a good one, and the
actor, which climbs the critic, has no reason to turn away: that is what the success and
collision rates alone cannot tell apart from a weak actor. For the collided episodes it
then asks whether the collision was avoidable at each of those steps: whether some joint
action on a grid flies the step without a collision (``TaskRules.step_margins``), and
how the critic rates the best such action against the one flown.
"""
from __future__ import annotations

import argparse
import sys

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from code_torchrl.environment import make_env
from code_torchrl.models import make_policy
from code_torchrl.trained_actor import load_learner

OUTCOMES = ("collision", "success", "other")  # other: timeout or an exit of the arena


def _discounted_returns(reward: torch.Tensor, valid: torch.Tensor, gamma: float) -> torch.Tensor:
    """``[B, T]`` returns from each valid step to the episode's end (rewards after it are ignored)."""
    out = torch.zeros_like(reward)
    running = torch.zeros_like(reward[:, 0])
    for t in range(reward.shape[1] - 1, -1, -1):
        running = torch.where(valid[:, t], reward[:, t] + gamma * running, torch.zeros_like(running))
        out[:, t] = running
    return out


CENTRAL_CRITIC_ALGOS = ("code", "naive_default", "maddpg")


def require_central_critic(learner, cfg) -> None:
    """A one-line ``ValueError`` unless the learner has a centralised critic ``Q(s, o, a)`` of the joint action."""
    if not hasattr(learner.loss, "value_network_params") or cfg.algo.name not in CENTRAL_CRITIC_ALGOS:
        raise ValueError(f"algo {cfg.algo.name!r} has no centralised critic Q(s, o, a); "
                         f"allowed: {' | '.join(CENTRAL_CRITIC_ALGOS)}")


def fly(learner, cfg, episodes: int, seed: int) -> tuple[TensorDictBase, torch.Tensor, torch.Tensor, EnvBase]:
    """The deterministic actor on ``episodes`` seeded episodes: the rollout ``[B, T]``, each row's
    first ``done`` step ``end [B]``, its steps up to it ``valid [B, T]`` (no gradient) and the env."""
    env = make_env(cfg, episodes, seed, learner.actor)
    env.set_seed(seed)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        rollout = env.rollout(cfg.env.max_steps, make_policy(learner.actor), break_when_any_done=False, auto_reset=True)
    done = rollout["next", "done"].squeeze(-1)  # [B, T]
    if not bool(done.any(-1).all()):
        raise RuntimeError("an episode ran past the rollout; raise max_steps")
    end = done.float().argmax(-1)  # index of each row's first done
    valid = torch.arange(done.shape[1])[None] <= end[:, None]
    return rollout, end, valid, env


def calibration(checkpoint: str, episodes: int, seed: int, lookback: int) -> dict[str, list[dict[str, float]]]:
    """Per outcome, for ``k = 0 .. lookback - 1`` steps before the end: count, mean Q, mean return."""
    learner, cfg, _ = load_learner(checkpoint)
    loss = learner.loss
    require_central_critic(learner, cfg)
    rollout, end, valid, env = fly(learner, cfg, episodes, seed)
    with torch.no_grad():
        reward = rollout["next", "agents", "reward"][..., 0, 0]  # the team reward, [B, T]
        returns = _discounted_returns(reward, valid, float(cfg.algo.gamma))
        n = learner.actor.n_agents
        obs_j = rollout["agents", "observation"].reshape(*valid.shape, -1)
        action = rollout["agents", "action"].reshape(*valid.shape, n)
        st = rollout["state"] if loss.uses_state else None
        with loss.value_network_params.to_module(loss.value_network):
            q = loss.value_network(st, obs_j, action)[..., 0]  # member 0 of an ensemble
        rows = torch.arange(valid.shape[0])
        final = rollout["next", "metrics"][rows, end]
        outcome = {"collision": final["collision"], "success": final["success"]}
        outcome["other"] = ~(outcome["collision"] | outcome["success"])
    report: dict[str, list[dict[str, float]]] = {}
    for name in OUTCOMES:
        table = []
        for k in range(lookback):
            t = end - k
            pick = outcome[name] & (t >= 0)
            tt = t.clamp_min(0)[pick]
            table.append({"k": k, "count": int(pick.sum()),
                          "q": float(q[rows[pick], tt].mean()) if pick.any() else float("nan"),
                          "return": float(returns[rows[pick], tt].mean()) if pick.any() else float("nan")})
        report[name] = table
    report["avoidable"] = _avoidable(loss, env.base_env.rules, cfg.env.n_obstacles, rollout, q, outcome["collision"],
                                     end, lookback) if n <= MAX_GRID_AGENTS else []
    return report


GRID = 21  # candidate actions per UAV, evenly spaced over [-1, 1]
MAX_GRID_AGENTS = 4  # GRID ** n joint actions per state


def _avoidable(loss, rules, n_obstacles: int, rollout, q_flown_all: torch.Tensor, collided: torch.Tensor,
               end: torch.Tensor, lookback: int) -> list[dict[str, float]]:
    """For the steps ``k`` before each collision: the share of states with a joint action (on a grid)
    whose step collides with nothing, the critic's Q of the flown joint action (``q_flown_all [B, T]``,
    already evaluated) and of the best such one."""
    n = rollout["agents", "action"].shape[-2]
    grid = torch.linspace(-1.0, 1.0, GRID)
    joint = torch.stack(torch.meshgrid(*[grid] * n, indexing="ij"), -1).reshape(-1, n)  # [J, n]
    table = []
    for k in range(lookback):
        states, found, q_flown, q_safe = 0, 0, [], []
        for b in torch.nonzero(collided & (end - k >= 0)).flatten().tolist():
            t = int(end[b]) - k
            state, obs = rollout["state"][b, t], rollout["agents", "observation"][b, t].reshape(1, -1)
            safe = (rules.step_margins(state.expand(len(joint), -1), joint, n_obstacles) >= 0).flatten(1).all(1)
            with torch.no_grad(), loss.value_network_params.to_module(loss.value_network):
                q = loss.value_network(state.expand(len(joint), -1), obs.expand(len(joint), -1), joint)[..., 0]
            q_flown.append(float(q_flown_all[b, t]))
            states += 1
            if bool(safe.any()):
                found += 1
                q_safe.append(float(q[safe].max()))
        mean = lambda v: sum(v) / len(v) if v else float("nan")  # noqa: E731
        table.append({"k": k, "count": states, "avoidable": found,
                      "q_flown": mean(q_flown), "q_best_safe": mean(q_safe)})
    return table


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--seed", type=int, default=2_000_003,
                        help="episode seed (default: training's validation seed)")
    parser.add_argument("--lookback", type=int, default=4, help="steps before the end of an episode that are reported")
    args = parser.parse_args(argv)
    if args.episodes < 1 or args.lookback < 1:
        sys.exit(f"critic_calibration: --episodes={args.episodes} and --lookback={args.lookback} must be >= 1")
    torch.set_num_threads(1)
    try:
        report = calibration(args.checkpoint, args.episodes, args.seed, args.lookback)
    except (FileNotFoundError, ValueError) as err:
        sys.exit(f"critic_calibration: {err}")
    print(f"{args.checkpoint}: {args.episodes} episodes, deterministic actor, critic member 0")
    print("| episode ended by | steps before the end | transitions | critic Q (mean) | discounted return (mean) |")
    print("|---|---|---|---|---|")
    for name in OUTCOMES:
        for row in report[name]:
            if row["count"]:
                print(f"| {name} | {row['k']} | {row['count']} | {row['q']:+.1f} | {row['return']:+.1f} |")
    if report["avoidable"]:
        print(f"\nCollided episodes: could another joint action ({GRID} per UAV over [-1, 1]) have flown that step "
              "without a collision, and what does the critic make of it?")
        print("| steps before the collision | states | with a collision-free joint action | critic Q, flown | "
              "critic Q, best collision-free |")
        print("|---|---|---|---|---|")
        for row in report["avoidable"]:
            if row["count"]:
                print(f"| {row['k']} | {row['count']} | {row['avoidable']} | "
                      f"{row['q_flown']:+.1f} | {row['q_best_safe']:+.1f} |")


if __name__ == "__main__":
    main()
