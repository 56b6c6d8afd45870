"""bench/gradient_variance.py: per-sample policy gradients and the variance each baseline leaves."""
from __future__ import annotations

import importlib.util
import json
import math
import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))
from _checkpoints import write_untrained_checkpoint  # noqa: E402
from code_torchrl.buffer import EpisodeReplayBuffer  # noqa: E402
from code_torchrl.checkpoint import load_checkpoint, save_checkpoint  # noqa: E402
from code_torchrl.losses.ops import replace_agent_actions  # noqa: E402
from code_torchrl.report import has_rliable  # noqa: E402
from code_torchrl.runfolder import buffer_name  # noqa: E402
from code_torchrl.trained_actor import load_learner  # noqa: E402

SCRIPT = Path(__file__).resolve().parents[1] / "bench" / "gradient_variance.py"
spec = importlib.util.spec_from_file_location("gradient_variance", SCRIPT)
gv = importlib.util.module_from_spec(spec)
spec.loader.exec_module(gv)


# ---------------------------------------------------------------- a problem with a known answer
SIGMA = 0.5  # policy std
STATES = torch.tensor([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0], [-1.0, 2.0]], dtype=torch.float64)
# pi(s) - m(s): the mean action's distance from the best
DELTAS = torch.tensor([1.0, -0.5, 0.3, 1.5], dtype=torch.float64)
THETA = torch.tensor([0.3, -0.2], dtype=torch.float64)


def _toy(n: int = 20_000, draws: int = 300, seed: int = 1):
    """Linear-Gaussian policy ``a ~ N(theta . s, sigma^2)`` on four states (``n / 4`` samples each) and
    ``Q(s, a) = -(a - m(s))^2``: the per-sample gradients and the advantages of no baseline, ``E_mu[Q]``,
    the optimal baseline, and a "baseline" that uses the sampled action (``b = Q(s, a) - 1``, which
    changes the expectation)."""
    gen = torch.Generator().manual_seed(seed)
    which = torch.arange(n) % len(STATES)
    states = STATES[which]
    pi = states @ THETA
    m = pi - DELTAS[which]
    action = pi + SIGMA * torch.randn(n, generator=gen, dtype=torch.float64)

    def log_prob(params, s, a):
        return torch.distributions.Normal(params["theta"] @ s, SIGMA, validate_args=False).log_prob(a)

    scores = gv.per_sample_scores(log_prob, {"theta": THETA}, states, action)
    eps = SIGMA * torch.randn(n, draws, generator=gen, dtype=torch.float64)
    refs = gv.reference_baselines(-(pi[:, None] + eps - m[:, None]).pow(2), eps)
    q = -(action - m).pow(2)
    advantages = {"none": q, "expectation": q - refs["expectation"], "optimal": q - refs["optimal"],
                  "uses the action": torch.ones_like(q)}
    return scores, advantages, action, states, pi


def test_per_sample_scores_are_the_gaussian_score_of_the_linear_policy():
    scores, _, action, states, pi = _toy(n=64, draws=2)
    torch.testing.assert_close(scores, ((action - pi) / SIGMA**2)[:, None] * states)


def test_a_linear_gaussian_policy_with_a_quadratic_q_gives_the_known_variances_and_means():
    # one fixed draw (seed 1): the tolerances below are a few standard errors wide; seed 0's draws put one
    # state's mean action 3 standard errors off, which its bias check then reports
    scores, advantages, _, _, _ = _toy()
    n = scores.shape[0]
    out = gv.gradient_statistics(scores, advantages, torch.arange(n), reps=200, seed=0, method="numpy")
    rows = {row["name"]: row for row in out["baselines"]}
    # per state, g = (Q - b) eps s / sigma^2 with eps ~ N(0, sigma^2) and Q = -(eps + delta)^2:
    # E[g | s] = -2 delta s, tr Var[g | s] = |s|^2 v(delta); over the four states add the spread of E[g | s]
    s2, d = STATES.pow(2).sum(1), DELTAS
    mean_s = -2 * d[:, None] * STATES
    spread = float((mean_s - mean_s.mean(0)).pow(2).sum(1).mean())
    exact = {"none": 15 * SIGMA**2 + 14 * d**2 + d**4 / SIGMA**2,
             "expectation": 10 * SIGMA**2 + 8 * d**2,
             "optimal": 6 * SIGMA**2 + 8 * d**2}
    for name, v in exact.items():
        value = float((s2 * v).mean()) + spread
        lo, hi = rows[name]["trace_ci"]
        assert lo < value < hi and rows[name]["trace"] == pytest.approx(value, rel=0.08), name
    assert rows["expectation"]["ratio_ci"][1] < 1.0 and rows["optimal"]["ratio_ci"][1] < 1.0
    assert rows["optimal"]["trace"] < rows["expectation"]["trace"]
    # every baseline keeps the true gradient d/dtheta E[Q] (the mean of -2 delta s); the action-dependent one does not
    true_norm = float(mean_s.mean(0).norm())
    for name in exact:
        assert rows[name]["norm"] == pytest.approx(true_norm, rel=0.1), name
        assert rows[name]["cosine"] > 0.99, name
    for name in ("expectation", "optimal"):
        assert rows[name]["bias_check"] < 10.0, name
    assert rows["uses the action"]["bias_check"] > 100.0
    assert rows["uses the action"]["norm"] < 0.2 * true_norm  # E[grad log mu] = 0
    noise = out["split_half_cosine"]
    assert 0.9 < noise["mean"] < 1.0 and noise["range"][0] < noise["mean"] < noise["range"][1]


@pytest.mark.skipif(not has_rliable(), reason="rliable (the stats extra) is not installed")
def test_rliable_and_numpy_bootstraps_agree():
    scores, advantages, _, _, _ = _toy(n=4000, draws=50)
    cluster = torch.arange(4000) // 4  # four samples per "episode"
    a = gv.gradient_statistics(scores, advantages, cluster, reps=300, seed=1, method="rliable")
    b = gv.gradient_statistics(scores, advantages, cluster, reps=300, seed=1, method="numpy")
    assert a["bootstrap"].startswith("rliable") and b["bootstrap"].startswith("numpy")
    for ra, rb in zip(a["baselines"], b["baselines"]):
        assert ra["trace"] == pytest.approx(rb["trace"])  # the same point estimate
        for side in (0, 1):
            assert ra["trace_ci"][side] == pytest.approx(rb["trace_ci"][side], rel=0.1)


# ---------------------------------------------------------------- on a checkpoint
@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return write_untrained_checkpoint(tmp_path_factory.mktemp("gv") / "checkpoint.pt", env="3u2o")


def test_the_samples_and_baselines_are_the_losses_own(checkpoint):
    learner, cfg, state = load_learner(checkpoint)
    loss = learner.loss
    td, source = gv.episode_data(learner, cfg, state, str(checkpoint), 6, 5, rollout=False)
    assert "deterministic actor" in source
    torch.manual_seed(0)
    sample = gv.draw_samples(loss, td, 24, 0.2, source)
    # the actor through the episode up to each sample's step, as CoDeLoss rolls it out
    batch = loss.checked_batch(td[sample["rows"]])
    pick = (sample["episode"], sample["step"], sample["agent"])
    loc = loss.actor_rollout(batch)[pick]
    torch.testing.assert_close(sample["loc"], loc.detach())
    log_prob = torch.distributions.Normal(loc, 0.2).log_prob(sample["flown"])
    params = {f"actor.{k}": v.detach() for k, v in loss.actor_network_params.flatten_keys(".").items()}
    scores = gv.per_sample_scores(gv.actor_log_prob(learner.actor, 0.2), params, sample["obs"], sample["step"],
                                  sample["flown"])
    leaves = list(loss.actor_network_params.flatten_keys(".").values())
    for s in (0, 7, 23):
        expected = torch.cat([g.flatten() for g in torch.autograd.grad(log_prob[s], leaves, retain_graph=True)])
        torch.testing.assert_close(scores[s], expected, atol=1e-5, rtol=1e-4)
    # the baselines: CoDeLoss.compute_baseline on the same uniform draws
    fixed = {}

    def sampler(shape, device, dtype):
        fixed["draws"] = torch.rand(shape, dtype=dtype) * 2 - 1
        return fixed["draws"]

    q, bases = gv.baselines(loss, sample, (1, 4), 8, 0.2, sampler)
    st, ob, action, agent = sample["state"], sample["joint_obs"], sample["action"], sample["agent"]
    for k in (1, 4):
        b = loss.compute_baseline(st, ob, action, samples=fixed["draws"][..., :k])
        torch.testing.assert_close(bases[f"counterfactual K={k}"], b.gather(1, agent[:, None])[:, 0])
    loss.baseline = "default_action"
    try:
        b = loss.compute_baseline(st, ob, action)
    finally:
        loss.baseline = "counterfactual"
    torch.testing.assert_close(bases["default action"], b.gather(1, agent[:, None])[:, 0])
    flown = replace_agent_actions(action, sample["flown"].clamp(-1, 1)[:, None].expand_as(action))  # [N, n, n]
    with torch.no_grad():
        q_all = loss._critic(loss.value_network_params, st[:, None], ob[:, None], flown)
    torch.testing.assert_close(q, q_all.gather(1, agent[:, None])[:, 0])
    assert set(bases) == {"none", "default action", "counterfactual K=1", "counterfactual K=4", "E_mu[Q] (M=8)",
                          "optimal (M=8)"}


def test_an_untrained_checkpoint_runs_end_to_end(checkpoint, tmp_path, capsys):
    out = tmp_path / "report.json"
    gv.main([str(checkpoint), "--samples", "64", "--ks", "1", "3", "--episodes", "6", "--reference", "16",
             "--bootstrap", "50", "--json", str(out)])
    table = capsys.readouterr().out
    report = json.loads(out.read_text())
    names = [row["name"] for row in report["baselines"]]
    assert names == ["none", "default action", "counterfactual K=1", "counterfactual K=3", "E_mu[Q] (M=16)",
                     "optimal (M=16)"]
    assert all(f"| {name} |" in table for name in names)
    none = report["baselines"][0]
    assert none["ratio"] == pytest.approx(1.0) and none["cosine"] == pytest.approx(1.0)
    for row in report["baselines"]:
        assert row["trace"] > 0 and math.isfinite(row["ratio"]) and -1.0 <= row["cosine"] <= 1.0 + 1e-9
        assert row["trace_ci"][0] <= row["trace"] <= row["trace_ci"][1]
    assert report["samples"] == 64 and report["sigma"] == 0.2 and report["parameters"] > 1000
    again = gv.measure(str(checkpoint), samples=64, ks=(1, 3), episodes=6, reference=16, reps=50)
    assert again["baselines"] == report["baselines"]  # same seed, same numbers


def test_a_kept_replay_buffer_is_the_batch(tmp_path):
    ckpt = write_untrained_checkpoint(tmp_path / "checkpoint.pt", env="2u1o")
    learner, cfg, state = load_learner(ckpt)
    td, _, valid, _ = gv.fly(learner, cfg, 5, 3)
    td = td.select(*learner.loss.in_keys, strict=False)
    td.set(learner.loss.tensor_keys.mask, valid)
    buffer = EpisodeReplayBuffer(10, cfg.env.max_steps, 2, keys=learner.loss.in_keys)
    buffer.extend(td)
    save_checkpoint(tmp_path / buffer_name(5), {"buffer": buffer.state_dict(), "episodes": 5})
    saved = load_checkpoint(ckpt)
    save_checkpoint(ckpt, {**saved, "buffer_file": buffer_name(5)})
    report = gv.measure(str(ckpt), samples=32, ks=(2,), reference=0, reps=20)
    assert report["source"] == f"the replay buffer {buffer_name(5)}, 5 episodes"
    assert [row["name"] for row in report["baselines"]] == ["none", "default action", "counterfactual K=2"]
    flown = gv.measure(str(ckpt), samples=32, ks=(2,), episodes=5, reference=0, reps=20, rollout=True)
    assert "deterministic actor" in flown["source"]


def test_bad_input_is_a_one_line_error(tmp_path, checkpoint):
    with pytest.raises(SystemExit, match=r"^gradient_variance: checkpoint .*missing\.pt' does not exist$"):
        gv.main([str(tmp_path / "missing.pt")])
    with pytest.raises(SystemExit, match=r"--samples=1, --ks 0 invalid; allowed: "):
        gv.main([str(checkpoint), "--samples", "1", "--ks", "0", "5"])
    with pytest.raises(SystemExit, match=r"--samples=100000 is more than the \d+ \(step, UAV\) pairs"):
        gv.main([str(checkpoint), "--samples", "100000", "--episodes", "2"])
    coma = write_untrained_checkpoint(tmp_path / "coma" / "checkpoint.pt", env="2u1o", overrides=["algo=coma"])
    with pytest.raises(SystemExit,
                       match=r"algo 'coma' has a categorical actor .*allowed: code \| naive_default \| maddpg$"):
        gv.main([str(coma)])
    vdn = write_untrained_checkpoint(tmp_path / "vdn" / "checkpoint.pt", env="2u1o", overrides=["algo=vdn"])
    with pytest.raises(SystemExit, match=r"algo 'vdn' has no centralised critic"):
        gv.main([str(vdn)])
