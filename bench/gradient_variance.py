"""Does CoDe's counterfactual baseline reduce the variance of the policy gradient? Measured on one batch.

    python bench/gradient_variance.py runs/3u2o-ave/code/seed0/checkpoint.pt --samples 2048 --ks 1 10 50 --json out.json

For a fixed batch and the fixed actor and critic of a checkpoint of a centralised-critic learner
(CoDe, Naive Default, MADDPG), each sample is one (step, UAV) pair ``(t, i)`` with one Gaussian
action ``a~_i ~ N(pi(tau_i), sigma^2)`` (``sigma``: the run's ``algo.sigma``, else 0.2) and the
score-function estimate of Lemma 1,

    g = (Q(s, o, a~_i, a_-i) - b) * grad_theta log mu_theta(a~_i | tau_i),

``Q`` evaluated at the action clipped to the box as the swarm flies it, ``a_-i`` the other UAVs'
actions of the batch. The baselines compared on the same draws (common random numbers), each
built with the helpers CoDeLoss builds its own with (``code_torchrl.losses.ops``):

* none: ``b = 0``;
* default action (Naive Default): ``b = Q(s, o, a_i <- 0, a_-i)``;
* counterfactual, K (CoDe, Algorithm 2): ``b`` the mean over the coalitions that mask one other
  UAV and ``K`` uniform actions for ``a_i`` (the first ``K`` of one set of draws);
* E_mu[Q] (M): ``b = E_{a ~ mu}[Q(s, o, a, a_-i)]`` from ``M`` draws, the value baseline;
* optimal (M): ``b = E[Q (a - pi)^2] / E[(a - pi)^2]`` from the same draws, the state-dependent
  baseline of least variance for a scalar Gaussian action (``|grad log mu|^2`` is
  ``(a - pi)^2 / sigma^4`` times a factor of the state alone).

Reported per baseline: the advantage ``Q - b`` (its mean is the level the baseline misses by),
the trace of the covariance of ``g`` over the samples, its ratio to no baseline, the norm of
the mean gradient and its cosine to the no-baseline one, each with a 95 % bootstrap CI that
resamples whole episodes (the samples of one episode are not independent); and a bias check,
``|mean g - mean g_none|^2`` over its cluster-robust variance
(about 1 when the baseline leaves the expectation alone, far above 1 when it does not). The
noise level of the cosines is the cosine between the no-baseline mean gradients of two halves
of the episodes.

The batch is the run folder's replay buffer if it was kept (replayed joint actions), else
``--episodes`` episodes of the deterministic actor (``bench/critic_calibration.py``'s ``fly``).
The actor is the GRU over the episode: each sample's gradient runs through the UAV's whole
observation sequence up to its step, as the losses roll the actor out (the hidden state the
rollout stores would cut the gradient at the step).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from torch import nn
from torch.func import functional_call, grad, vmap

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the sibling bench, also when loaded by path
from code_torchrl.buffer import load_replay_buffer  # noqa: E402
from code_torchrl.checkpoint import load_checkpoint  # noqa: E402
from code_torchrl.losses.ops import coalition_counterfactuals, default_action_variants, uniform_action_sampler  # noqa: E402
from code_torchrl.models import CategoricalGRUActor  # noqa: E402
from code_torchrl.report import has_rliable  # noqa: E402
from code_torchrl.runfolder import LEGACY_BUFFER  # noqa: E402
from code_torchrl.trained_actor import load_learner  # noqa: E402
from critic_calibration import CENTRAL_CRITIC_ALGOS, fly, require_central_critic  # noqa: E402

CHUNK = 256  # samples per critic call and per vmapped gradient chunk (bounds the memory)


# ------------------------------------------------------------------ per-sample gradients
def per_sample_scores(log_prob: Callable[..., torch.Tensor], params: dict[str, torch.Tensor], *inputs: torch.Tensor,
                      chunk: int = CHUNK) -> torch.Tensor:
    """``[N, P]``: row ``s`` is ``grad_params log_prob(params, *[x[s] for x in inputs])``, flattened in
    ``params`` order (``torch.func``: one vmapped backward pass instead of ``N``)."""
    grads = vmap(grad(log_prob), in_dims=(None, *[0] * len(inputs)), chunk_size=chunk)(params, *inputs)
    return torch.cat([grads[name].reshape(grads[name].shape[0], -1) for name in params], 1)


class _SequenceActor(nn.Module):
    """The actor's recurrent rollout as ``forward``, for ``functional_call``."""

    def __init__(self, actor: nn.Module):
        super().__init__()
        self.actor = actor

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return self.actor.forward_sequence(observation)


def actor_log_prob(actor: nn.Module, sigma: float) -> Callable[..., torch.Tensor]:
    """``log_prob(params, obs [T, 1, *obs_shape], step [], action [])``: ``log N(action; pi(tau_step), sigma^2)``
    of one UAV, the GRU run from ``t = 0`` (``params`` keyed ``actor.<name>``)."""
    module = _SequenceActor(actor)

    def log_prob(params, obs, step, action):
        loc = functional_call(module, params, (obs,))[:, 0, 0]  # [T]
        at = loc.gather(0, step.reshape(1))[0]  # no data-dependent indexing under vmap
        return torch.distributions.Normal(at, sigma, validate_args=False).log_prob(action)

    return log_prob


# ------------------------------------------------------------------ baselines
def reference_baselines(q_ref: torch.Tensor, deviation: torch.Tensor) -> dict[str, torch.Tensor]:
    """From ``M`` draws per sample, ``Q`` at them ``q_ref [N, M]`` and their Gaussian deviation ``a - pi``
    ``[N, M]``: the value baseline (the mean) and the least-variance one (weighted by ``(a - pi)^2``)."""
    w = deviation.pow(2)
    return {"expectation": q_ref.mean(-1), "optimal": (q_ref * w).sum(-1) / w.sum(-1)}


def _with_agent_action(action: torch.Tensor, agent: torch.Tensor, new: torch.Tensor) -> torch.Tensor:
    """Joint actions ``[N, C, n]``: ``action [N, n]`` with UAV ``agent [N]``'s replaced by ``new [N, C]``."""
    one_hot = torch.nn.functional.one_hot(agent, action.shape[-1]).bool()[:, None]  # [N, 1, n]
    return torch.where(one_hot, new[..., None], action[:, None])


def _critic(loss, state: torch.Tensor | None, joint_obs: torch.Tensor, actions: torch.Tensor,
            mask: torch.Tensor | None = None) -> torch.Tensor:
    """``Q [N, C]`` of ``C`` joint actions ``[N, C, n]`` per sample (member 0 of twin critics, no gradient),
    through the loss's own critic call."""
    out = []
    with torch.no_grad():
        for lo in range(0, actions.shape[0], CHUNK):
            hi = lo + CHUNK
            st = None if state is None else state[lo:hi, None]
            out.append(loss._critic(loss.value_network_params, st, joint_obs[lo:hi, None], actions[lo:hi],
                                    None if mask is None else mask[lo:hi]))
    return torch.cat(out)


def _own(values: torch.Tensor, agent: torch.Tensor) -> torch.Tensor:
    """``values [N, n]`` at each sample's UAV -> ``[N]``."""
    return values.gather(1, agent[:, None])[:, 0]


def baselines(loss, sample: dict[str, torch.Tensor], ks: Sequence[int], reference: int, sigma: float,
              sampler: Callable) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """``Q`` at the sampled actions ``[N]`` and every baseline ``[N]`` (global torch RNG)."""
    st, ob, action, agent, loc = (sample[k] for k in ("state", "joint_obs", "action", "agent", "loc"))
    low, high = loss.action_low, loss.action_high
    n = action.shape[-1]
    q = _critic(loss, st, ob, _with_agent_action(action, agent, sample["flown"][:, None]))[:, 0]
    out = {"none": torch.zeros_like(q)}
    variants, vmask = default_action_variants(action)  # [N, n, n]: variant i has a_i <- 0
    out["default action"] = _own(_critic(loss, st, ob, variants, vmask), agent)
    J = max(n - 1, 1)
    draws = sampler(torch.Size((action.shape[0], n, J, max(ks))), action.device, action.dtype)
    for k in ks:
        cf, cmask = coalition_counterfactuals(action, draws[..., :k])  # [N, n, J, k, n]
        q_cf = _critic(loss, st, ob, cf.reshape(-1, n * J * k, n), cmask.reshape(-1, n * J * k, n))
        out[f"counterfactual K={k}"] = _own(q_cf.reshape(-1, n, J * k).mean(-1), agent)
    if reference:
        eps = torch.randn(action.shape[0], reference, dtype=action.dtype) * sigma
        a_ref = (loc[:, None] + eps).clamp(low, high)
        refs = reference_baselines(_critic(loss, st, ob, _with_agent_action(action, agent, a_ref)), eps)
        out[f"E_mu[Q] (M={reference})"] = refs["expectation"]
        out[f"optimal (M={reference})"] = refs["optimal"]
    return q, out


# ------------------------------------------------------------------ statistics
class _Means:
    """Inner products of weighted means of the per-sample scores ``G [N, P]`` without forming each
    ``[B, P]`` mean twice: through ``G`` when ``P <= N``, else through the Gram matrix ``G G^T``."""

    def __init__(self, scores: torch.Tensor):
        self.scores = scores.double()
        self.gram = self.scores @ self.scores.T if scores.shape[1] > scores.shape[0] else None
        self.sq_norms = self.scores.pow(2).sum(1)  # |G_s|^2 [N]

    def inner(self, rows: torch.Tensor) -> torch.Tensor:
        """``rows [R, N]`` of sample weights -> ``[R, R]`` inner products of ``sum_s rows[r, s] G_s``."""
        if self.gram is None:
            m = rows @ self.scores
            return m @ m.T
        return rows @ self.gram @ rows.T


def _statistics(means: _Means, weights: torch.Tensor, counts: torch.Tensor) -> torch.Tensor:
    """``[4, B]``: trace of the covariance, ratio to row 0, mean norm and cosine to row 0 of the
    per-sample gradients ``weights [B, N] * G`` with multiplicities ``counts [N]``."""
    total = counts.sum()
    rows = counts * weights / total
    inner = means.inner(rows)
    sq = inner.diagonal()
    second = (counts * weights.pow(2) * means.sq_norms).sum(1) / total
    trace = (second - sq) * total / (total - 1)
    cosine = inner[:, 0] / (sq * sq[0]).sqrt().clamp_min(1e-300)
    return torch.stack([trace, trace / trace[0], sq.sqrt(), cosine])


def _bias_check(means: _Means, baseline: torch.Tensor, cluster: torch.Tensor) -> float:
    """``|mean(b G)|^2`` over its cluster-robust variance estimate: about 1 when ``E[b G] = 0``."""
    x = baseline.double()[:, None] * means.scores  # [N, P]
    d = x.mean(0)
    clusters = int(cluster.max()) + 1
    sums = torch.zeros(clusters, x.shape[1], dtype=x.dtype).index_add_(0, cluster, x)
    sizes = torch.bincount(cluster, minlength=clusters).to(x.dtype)
    used = sizes > 0
    c = int(used.sum())
    var = (sums[used] - sizes[used, None] * d).pow(2).sum() / x.shape[0] ** 2 * c / max(c - 1, 1)
    return float(d.pow(2).sum() / var) if var > 0 else float("nan")


def gradient_statistics(scores: torch.Tensor, advantages: dict[str, torch.Tensor], cluster: torch.Tensor,
                        reps: int = 1000, seed: int = 0, method: str = "auto") -> dict[str, Any]:
    """Per baseline (the first entry of ``advantages`` is the reference, e.g. no baseline): the
    statistics of :func:`_statistics` with 95 % bootstrap CIs over the clusters ``cluster [N]``
    (ids ``0 .. C - 1``), the bias check, and the split-half cosine of the first one.

    ``method``: ``"rliable"`` (its percentile bootstrap, one "run" per cluster), ``"numpy"``, or
    ``"auto"`` (rliable if it imports).
    """
    names = list(advantages)
    means = _Means(scores)
    weights = torch.stack([advantages[k].double() for k in names])  # [B, N]
    cluster = cluster.long()
    clusters = int(cluster.max()) + 1

    def resampled(ids: np.ndarray) -> np.ndarray:
        per_cluster = torch.bincount(torch.as_tensor(np.asarray(ids).reshape(-1).astype(np.int64)), minlength=clusters)
        return _statistics(means, weights, per_cluster[cluster].double()).flatten().numpy()

    ids = np.arange(clusters, dtype=float).reshape(-1, 1)
    if method == "auto":
        method = "rliable" if has_rliable() else "numpy"
    if method == "rliable":
        from rliable import library  # optional (the stats extra); has_rliable() said it imports

        # rliable draws its resamples from numpy's global RNG (np.random.choice; the random_state it
        # passes to arch is not used for them): seed that one, and give the caller's state back
        saved = np.random.get_state()
        np.random.seed(seed)
        try:
            with warnings.catch_warnings():  # arch deprecates the RandomState that rliable passes on
                warnings.simplefilter("ignore", FutureWarning)
                point, interval = library.get_interval_estimates({"g": ids}, resampled, reps=reps,
                                                                 random_state=np.random.RandomState(seed))
        finally:
            np.random.set_state(saved)
        point, lo, hi = point["g"], interval["g"][0], interval["g"][1]
    elif method == "numpy":
        rng = np.random.default_rng(seed)
        boot = np.stack([resampled(rng.integers(0, clusters, clusters)) for _ in range(reps)])
        point, (lo, hi) = resampled(ids), np.percentile(boot, [2.5, 97.5], axis=0)
    else:
        raise ValueError(f"method={method!r} is invalid; allowed: auto | rliable | numpy")
    shape = (4, len(names))
    point, lo, hi = (np.asarray(v).reshape(shape) for v in (point, lo, hi))
    rows = []
    for b, name in enumerate(names):
        row: dict[str, Any] = {"name": name}
        for m, key in enumerate(("trace", "ratio", "norm", "cosine")):
            row[key], row[f"{key}_ci"] = float(point[m, b]), [float(lo[m, b]), float(hi[m, b])]
        row["bias_check"] = _bias_check(means, weights[0] - weights[b], cluster) if b else None
        row["advantage_mean"], row["advantage_std"] = float(weights[b].mean()), float(weights[b].std())
        rows.append(row)
    return {"baselines": rows, "split_half_cosine": _split_half(means, weights[0], cluster, reps, seed),
            "bootstrap": f"{method}, {reps} resamples of the {clusters} episodes, percentile 95 % CI"}


def _split_half(means: _Means, weight: torch.Tensor, cluster: torch.Tensor, reps: int, seed: int) -> dict[str, Any]:
    """Cosine between the mean gradients of two random halves of the clusters: its mean and 95 % range."""
    clusters = int(cluster.max()) + 1
    if clusters < 2:
        return {"mean": float("nan"), "range": [float("nan")] * 2}
    rng = np.random.default_rng(seed + 1)
    cos = []
    for _ in range(reps):
        half = torch.as_tensor(rng.permutation(clusters) < clusters // 2)[cluster].double()
        inner = means.inner(torch.stack([half * weight, (1 - half) * weight]))
        cos.append(float(inner[0, 1] / (inner[0, 0] * inner[1, 1]).sqrt().clamp_min(1e-300)))
    lo, hi = np.percentile(cos, [2.5, 97.5])
    return {"mean": float(np.mean(cos)), "range": [float(lo), float(hi)]}


# ------------------------------------------------------------------ the batch
def episode_data(learner, cfg, state: dict[str, Any], checkpoint: str, episodes: int, episode_seed: int,
                 rollout: bool) -> tuple[TensorDictBase, str]:
    """The episodes ``[E, T]`` (the loss's keys) and where they come from: the run folder's replay
    buffer unless ``rollout`` or there is none, else the deterministic actor's episodes."""
    loss = learner.loss
    name = state.get("buffer_file", LEGACY_BUFFER)
    path = Path(checkpoint).parent / name if name else None
    if not rollout and path is not None and path.is_file():
        buffer = load_replay_buffer(load_checkpoint(path)["buffer"], cfg.env.max_steps, loss.in_keys,
                                    cfg.algo.buffer_episodes)
        return buffer.episodes(), f"the replay buffer {path.name}, {len(buffer)} episodes"
    td, _, valid, _ = fly(learner, cfg, episodes, episode_seed)
    td = td.select(*loss.in_keys, strict=False)
    td.set(loss.tensor_keys.mask, valid)  # each row's first episode only
    return td, f"the deterministic actor's {episodes} episodes, episode seed {episode_seed}"


def draw_samples(loss, td: TensorDictBase, count: int, sigma: float, source: str) -> dict[str, torch.Tensor]:
    """``count`` (step, UAV) pairs drawn without replacement from the valid steps (global torch RNG),
    their inputs, ``pi(tau)`` from the loss's own actor rollout and one Gaussian action each
    (``rows``: the episodes of ``td`` sampled from; ``episode``: each sample's index among them)."""
    mask = loss.episode_mask(td)
    steps = mask.nonzero()  # [V, 2]
    n = loss.n_agents
    if steps.shape[0] * n < count:
        raise ValueError(f"--samples={count} is more than the {steps.shape[0] * n} (step, UAV) pairs of {source}; "
                         "allowed: at most that (or more --episodes)")
    pick = torch.randperm(steps.shape[0] * n)[:count]
    row, agent = steps[pick // n], pick % n
    rows, episode = row[:, 0].unique(return_inverse=True)  # only the episodes sampled from
    batch = loss.checked_batch(td[rows])
    if batch.vector_actions:
        raise ValueError(f"actions of {batch.action_dim} components per UAV; allowed: one scalar per UAV")
    t = row[:, 1]
    with torch.no_grad():
        loc = loss.actor_rollout(batch)[episode, t, agent]
    horizon = int(t.max()) + 1
    obs = batch.observation[episode, :horizon, agent]  # [N, T, *obs_shape]: each sample's UAV up to its step
    flown = loc + sigma * torch.randn_like(loc)
    return {
        "obs": obs.unsqueeze(2), "step": t, "agent": agent, "episode": episode, "rows": rows,
        "loc": loc, "flown": flown,
        "state": None if batch.state is None else batch.state[episode, t],
        "joint_obs": batch.joint_observation()[episode, t], "action": batch.action[episode, t],
    }


def measure(checkpoint: str, samples: int = 2048, ks: Sequence[int] = (1, 10, 50), seed: int = 0,
            episodes: int = 100, episode_seed: int = 2_000_003, reference: int = 1000, reps: int = 1000,
            sigma: float | None = None, rollout: bool = False, method: str = "auto") -> dict[str, Any]:
    """The whole measurement of the module docstring, as a JSON-ready dict."""
    learner, cfg, state = load_learner(checkpoint)
    if isinstance(learner.actor, CategoricalGRUActor):
        raise ValueError(f"algo {cfg.algo.name!r} has a categorical actor (heading bins), not the continuous one "
                         f"the Gaussian score function needs; allowed: {' | '.join(CENTRAL_CRITIC_ALGOS)}")
    require_central_critic(learner, cfg)
    loss = learner.loss
    sigma = float(sigma if sigma is not None else getattr(cfg.algo, "sigma", 0.2))
    td, source = episode_data(learner, cfg, state, checkpoint, episodes, episode_seed, rollout)
    with torch.random.fork_rng(devices=[]):  # the caller's RNG is left as it was
        torch.manual_seed(seed)
        sample = draw_samples(loss, td, samples, sigma, source)
        sampler = getattr(loss, "action_sampler", None) or uniform_action_sampler(loss.action_low, loss.action_high)
        q, bases = baselines(loss, sample, ks, reference, sigma, sampler)
    params = {f"actor.{k}": v.detach() for k, v in loss.actor_network_params.flatten_keys(".").items()}
    scores = per_sample_scores(actor_log_prob(learner.actor, sigma), params, sample["obs"], sample["step"],
                               sample["flown"])
    stats = gradient_statistics(scores, {name: q - b for name, b in bases.items()}, sample["episode"], reps, seed,
                                method)
    return {"checkpoint": str(checkpoint), "algo": cfg.algo.name, "source": source, "samples": samples,
            "episodes_sampled": int(sample["episode"].max()) + 1, "sigma": sigma, "parameters": scores.shape[1],
            "seed": seed, "ks": list(ks), "reference_samples": reference, **stats}


# ------------------------------------------------------------------ output
def _ci(row: dict[str, Any], key: str, fmt: str) -> str:
    lo, hi = row[f"{key}_ci"]
    return f"{row[key]:{fmt}} [{lo:{fmt}}, {hi:{fmt}}]"


def markdown(report: dict[str, Any]) -> str:
    noise = report["split_half_cosine"]
    lines = [
        f"{report['checkpoint']} ({report['algo']}): {report['samples']} (step, UAV) samples from "
        f"{report['episodes_sampled']} episodes ({report['source']}); sigma = {report['sigma']:g}, "
        f"{report['parameters']} actor parameters, seed {report['seed']}",
        "",
        "| baseline | Q - b: mean ± std | tr Cov(g) | ratio to none | ‖mean g‖ | cos(mean g, mean g of none) | "
        "bias check (≈ 1) |",
        "|---|---|---|---|---|---|---|",
    ]
    for row in report["baselines"]:
        bias = "" if row["bias_check"] is None else f"{row['bias_check']:.2f}"
        lines.append(f"| {row['name']} | {row['advantage_mean']:.3g} ± {row['advantage_std']:.3g} | "
                     f"{_ci(row, 'trace', '.4g')} | {_ci(row, 'ratio', '.3g')} | "
                     f"{_ci(row, 'norm', '.4g')} | {_ci(row, 'cosine', '.3f')} | {bias} |")
    lines += [
        "",
        f"Bootstrap: {report['bootstrap']}. Noise level of the cosines: the no-baseline mean gradients of two "
        f"random halves of the episodes have cosine {noise['mean']:.3f} (95 % of splits in "
        f"[{noise['range'][0]:.3f}, {noise['range'][1]:.3f}]). Bias check: |mean g - mean g of none|^2 over its "
        "cluster-robust variance.",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--samples", type=int, default=2048, help="(step, UAV) samples, one Gaussian action each")
    parser.add_argument("--ks", type=int, nargs="+", default=[1, 10, 50], help="uniform samples K of CoDe's baseline")
    parser.add_argument("--seed", type=int, default=0, help="seed of the samples, the actions and the bootstrap")
    parser.add_argument("--episodes", type=int, default=100, help="episodes flown when the run kept no replay buffer")
    parser.add_argument("--episode-seed", type=int, default=2_000_003,
                        help="their seed (default: training's validation seed)")
    parser.add_argument("--rollout", action="store_true", help="fly the episodes even when the run kept its buffer")
    parser.add_argument("--reference", type=int, default=1000,
                        help="draws M of E_mu[Q] and the optimal baseline (0: leave out)")
    parser.add_argument("--bootstrap", type=int, default=1000, help="bootstrap resamples")
    parser.add_argument("--sigma", type=float, default=None,
                        help="policy standard deviation (default: algo.sigma, else 0.2)")
    parser.add_argument("--json", default=None, help="also write the report here")
    args = parser.parse_args(argv)
    bad = [f"{k}={v}" for k, v in (("--samples", args.samples), ("--episodes", args.episodes),
                                     ("--bootstrap", args.bootstrap)) if v < 2]
    bad += [f"--ks {k}" for k in args.ks if k < 1]
    bad += [f"--reference={args.reference}"] * (args.reference < 0)
    bad += [f"--sigma={args.sigma}"] * (args.sigma is not None and not (math.isfinite(args.sigma) and args.sigma > 0))
    if bad:
        sys.exit(f"gradient_variance: {', '.join(bad)} invalid; allowed: --samples, --episodes, --bootstrap >= 2, "
                 "--ks >= 1, --reference >= 0, --sigma > 0")
    torch.set_num_threads(1)
    try:
        report = measure(args.checkpoint, args.samples, args.ks, args.seed, args.episodes, args.episode_seed,
                         args.reference, args.bootstrap, args.sigma, args.rollout)
    except (FileNotFoundError, ValueError) as err:
        sys.exit(f"gradient_variance: {err}")
    print(markdown(report))
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
