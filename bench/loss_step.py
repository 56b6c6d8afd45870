"""Times one loss forward + backward + Adam step on a synthetic padded episode batch.

    python bench/loss_step.py --episodes 32 --steps 40 --agents 3 --obstacles 2 --samples 10
    python bench/loss_step.py --algo shapley --exact          # one algorithm
    python bench/loss_step.py --table                         # every algorithm, same batch (markdown)
    python bench/loss_step.py --table --networks app          # the same with code-train's default networks
    python bench/loss_step.py --shapley-scaling 2 3 4 5 6     # Shapley Q: exact vs sampled against n
    python bench/loss_step.py --code-grid 2 3 5 --grid-samples 1 10 50   # CoDe vs a plain update against n·K

``--networks paper`` (the default) builds each loss on the paper's networks: the raw observation
array, one critic, no target actor (``learner=paper``, ``algo.features=raw``); ``--networks app``
builds every registered algorithm as ``code-train algo=<name>`` does by default (its config's
``build``: heading-frame features, TD3's twin critics and target actor where it has them).
"""

from __future__ import annotations

import argparse
import time
import warnings

import torch
from tensordict import TensorDict

from code_torchrl.algorithms import ALGORITHMS, ExplorationConfig, TaskSpec
from code_torchrl.losses import CoDeLoss, ComaLoss, IQLLoss, MADDPGLoss, ShapleyLoss, VDNLoss
from code_torchrl.models import (
    AgentCritic,
    CategoricalGRUActor,
    CentralCritic,
    ComaCritic,
    GRUActor,
    ShapleyCritic,
)

ALGOS = ("code", "naive_default", "maddpg", "vdn", "iql", "shapley", "coma")


def synthetic_batch(E, T, n, V, S, device, n_bins=11):
    mask = torch.ones(E, T, dtype=torch.bool, device=device)
    is_init = torch.zeros(E, T, 1, dtype=torch.bool, device=device)
    is_init[:, 0] = True
    obs = torch.randn(E, T + 1, n, V, 4, 2, device=device)
    state = torch.randn(E, T + 1, S, device=device)
    index = torch.randint(0, n_bins, (E, T, n, 1), device=device)
    return TensorDict(
        {
            ("agents", "observation"): obs[:, :-1],
            ("agents", "action"): torch.rand(E, T, n, 1, device=device) * 2 - 1,
            ("agents", "action_index"): index,
            "epsilon": torch.full((E, T, 1), 0.1, device=device),
            "state": state[:, :-1],
            "is_init": is_init,
            ("collector", "mask"): mask,
            ("next", "agents", "observation"): obs[:, 1:],
            ("next", "state"): state[:, 1:],
            ("next", "agents", "reward"): torch.randn(E, T, 1, 1, device=device).expand(E, T, n, 1),
            ("next", "terminated"): torch.zeros(E, T, 1, dtype=torch.bool, device=device),
            ("next", "done"): torch.zeros(E, T, 1, dtype=torch.bool, device=device),
        },
        batch_size=[E, T],
        device=device,
    )


def make_loss(algo, n, V, S, a):
    """The loss of ``algo`` on the networks ``a.networks`` names (module docstring)."""
    if a.networks == "app":
        return app_loss(algo, n, V, S, a)
    D = V * 8
    if algo == "coma":
        return ComaLoss(CategoricalGRUActor((V, 4, 2), n, a.bins), ComaCritic(n, D, S, a.bins),
                        n_agents=n, n_bins=a.bins)
    actor = GRUActor((V, 4, 2), n)
    if algo in ("code", "naive_default"):
        baseline = "default_action" if algo == "naive_default" else a.baseline
        return CoDeLoss(actor, CentralCritic(n, D, S), n_agents=n, baseline=baseline, actor_update=a.actor_update,
                        num_samples=a.samples)
    if algo == "maddpg":
        return MADDPGLoss(actor, CentralCritic(n, D, S), n_agents=n)
    if algo in ("vdn", "iql"):
        return (VDNLoss if algo == "vdn" else IQLLoss)(actor, AgentCritic(n, D), n_agents=n)
    if algo == "shapley":
        return ShapleyLoss(actor, ShapleyCritic(n, D, S), n_agents=n, num_permutations=a.permutations, exact=a.exact)
    raise ValueError(f"algo={algo!r} is invalid; allowed: {', '.join(ALGOS)}")


def app_loss(algo, n, V, S, a):
    """``code-train algo=<algo>``'s loss with its default config, but for the flags of this bench."""
    cls = ALGORITHMS[algo]
    fields = set(cls.__dataclass_fields__)
    flags = {"num_samples": a.samples, "num_permutations": a.permutations, "n_bins": a.bins,
             "actor_update": a.actor_update, "exact_shapley": a.exact or None}
    if algo == "code":
        flags["baseline"] = a.baseline
    config = cls(**{key: value for key, value in flags.items() if key in fields})
    config.check()
    task = TaskSpec(n_agents=n, obs_shape=(V, 4, 2), state_dim=S, n_obstacles=V - n)
    return config.build(task, ExplorationConfig()).loss


def time_update(loss, td, repeats, dev) -> float:
    """Milliseconds per forward + backward + Adam step."""
    loss = loss.to(dev)
    opt = torch.optim.Adam(loss.parameters(), lr=1e-3)

    def step():
        out = loss(td)
        opt.zero_grad()
        sum(out[key] for key in out.keys() if key.startswith("loss_")).backward()
        opt.step()

    for _ in range(3):
        step()
    if dev.type == "cuda":
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    for _ in range(repeats):
        step()
    if dev.type == "cuda":
        torch.cuda.synchronize()
    return (time.perf_counter() - t0) / repeats * 1e3


def critic_evaluations(algo, n, a) -> str:
    """Critic rows evaluated per time step: Q(s, a), its target, baseline and actor terms."""
    dpg = n if a.actor_update == "dpg" else 0
    if algo == "code":
        base = n * max(n - 1, 1) * a.samples if a.baseline == "counterfactual" else n
        return str(2 + base + dpg)
    if algo == "naive_default":
        return str(2 + n + dpg)
    if algo == "maddpg":
        return str(2 + n)
    if algo in ("vdn", "iql"):
        return f"{3 * n} (per-agent)"
    if algo == "shapley":
        return str(3 * n * (2 ** (n - 1) if a.exact else a.permutations))
    return f"{2 * n} (x {a.bins} outputs)"


def code_grid(a, batch, dev) -> None:
    """CoDe's update cost against n·K, beside the same update without a baseline.

    The plain update is MADDPG's: the same centralised critic, TD loss and actor loss,
    but no counterfactual critic calls. The extra cost of CoDe is the n·(n-1)·K baseline
    rows per step, so it should grow linearly in n·(n-1)·K.
    """
    print(f"device={dev} E={a.episodes} T={a.steps} obstacles={a.obstacles}; CoDe actor_update={a.actor_update}\n")
    print("| n | K | baseline rows n·(n-1)·K | plain ms | CoDe ms | CoDe / plain | extra ms per 100 rows |")
    print("|---|---|---|---|---|---|---|")
    for n in a.code_grid:
        V, S, td = batch(n)
        plain = time_update(make_loss("maddpg", n, V, S, a), td, a.repeats, dev)
        for k in a.grid_samples:
            a.samples = k
            code = time_update(make_loss("code", n, V, S, a), td, a.repeats, dev)
            rows = n * max(n - 1, 1) * k
            print(f"| {n} | {k} | {rows} | {plain:.1f} | {code:.1f} | {code / plain:.2f} | "
                  f"{(code - plain) / rows * 100:.1f} |")


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=32)
    p.add_argument("--steps", type=int, default=40)
    p.add_argument("--agents", type=int, default=3)
    p.add_argument("--obstacles", type=int, default=2)
    p.add_argument("--samples", type=int, default=10)
    p.add_argument("--baseline", default="counterfactual")
    p.add_argument("--actor-update", default="stochastic")
    p.add_argument("--algo", default="code", choices=sorted(ALGORITHMS))
    p.add_argument("--networks", default="paper", choices=("paper", "app"),
                   help="the paper's networks, or code-train's defaults for every registered algorithm")
    p.add_argument("--permutations", type=int, default=5, help="Shapley Q: sampled orderings M")
    p.add_argument("--exact", action="store_true", help="Shapley Q: every coalition with its Shapley weight")
    p.add_argument("--bins", type=int, default=11, help="COMA: heading bins")
    p.add_argument("--table", action="store_true", help="time every algorithm on the same batch")
    p.add_argument("--shapley-scaling", type=int, nargs="*", metavar="N", help="Shapley Q cost for these n")
    p.add_argument("--code-grid", type=int, nargs="*", metavar="N",
                   help="CoDe's update against the plain centralised-critic update (MADDPG) for these n")
    p.add_argument("--grid-samples", type=int, nargs="*", default=[1, 10, 50], metavar="K")
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: leave torch's default)")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    a = p.parse_args()
    if a.networks == "paper" and a.algo not in ALGOS:
        p.error(f"--algo {a.algo} is invalid with --networks paper; allowed: {', '.join(ALGOS)} (or --networks app)")
    warnings.filterwarnings("ignore", message="No target network updater")
    if a.threads:
        torch.set_num_threads(a.threads)
    dev = torch.device(a.device)
    E, T = a.episodes, a.steps

    def batch(n):
        V, S = n + a.obstacles, 6 * n + 4 * a.obstacles
        torch.manual_seed(0)
        return V, S, synthetic_batch(E, T, n, V, S, dev, a.bins)

    if a.shapley_scaling:
        print(f"device={dev} E={E} T={T} obstacles={a.obstacles} M={a.permutations}, Shapley Q per update\n")
        print("| n | exact coalitions n·2^(n-1) | exact ms | sampled n·M | sampled ms |")
        print("|---|---|---|---|---|")
        for n in a.shapley_scaling:
            V, S, td = batch(n)
            times = []
            for exact in (True, False):
                a.exact = exact
                times.append(time_update(make_loss("shapley", n, V, S, a), td, a.repeats, dev))
            print(f"| {n} | {n * 2 ** (n - 1)} | {times[0]:.1f} | {n * a.permutations} | {times[1]:.1f} |")
        return

    if a.code_grid:
        code_grid(a, batch, dev)
        return

    n = a.agents
    V, S, td = batch(n)
    if a.table:
        print(f"device={dev} E={E} T={T} n={n} obstacles={a.obstacles} K={a.samples} M={a.permutations} "
              f"bins={a.bins}; CoDe: baseline={a.baseline}, actor_update={a.actor_update}; networks={a.networks}\n")
        print("| algorithm | critic rows per step | ms per update |")
        print("|---|---|---|")
        for algo in sorted(ALGORITHMS) if a.networks == "app" else ALGOS:
            ms = time_update(make_loss(algo, n, V, S, a), td, a.repeats, dev)
            rows = critic_evaluations(algo, n, a) if a.networks == "paper" else "—"
            print(f"| {algo} | {rows} | {ms:.1f} |")
        if a.networks == "app":  # Shapley Q is exact at n <= 3 by default already
            return
        exact = a.exact
        a.exact = True
        ms = time_update(make_loss("shapley", n, V, S, a), td, a.repeats, dev)
        print(f"| shapley (exact) | {critic_evaluations('shapley', n, a)} | {ms:.1f} |")
        a.exact = exact
        return
    ms = time_update(make_loss(a.algo, n, V, S, a), td, a.repeats, dev)
    print(f"device={dev} E={E} T={T} n={n} K={a.samples} algo={a.algo} "
          f"baseline={a.baseline} actor_update={a.actor_update}: {ms:.2f} ms per update")


if __name__ == "__main__":
    main()
