"""Reaction time per UAV decision: exported actor (ONNX Runtime, TorchScript), eager actor, E2Coop.

    .venv/bin/python bench/reaction_time.py --checkpoint /tmp/ckpt3u2o/checkpoint.pt --write-docs docs/performance.md

Everything runs on one thread (``torch.set_num_threads(1)``, ONNX Runtime with
``intra_op_num_threads=1``) on 3U2O scenarios. A decision is one UAV's action for one
step:

- exported actor: one call of the exported onboard step (observation ``[1, V, 4, 2]`` +
  hidden ``[1, 32]`` → action, new hidden) per UAV and step, on the observation
  sequences of real 3U2O episodes flown by the actor;
- eager actor: the same step through the ``nn.Module`` (``OnboardActor``), and the whole
  swarm's ``GRUActor`` TensorDict policy call divided by the number of UAVs;
- exported actor + shield: the same exported step with the one-step safety shield after the
  actor (``python -m code_torchrl.export CKPT DIR --shield``; what ``+preset=3u2o`` flies),
  ONNX Runtime and TorchScript;
- E2Coop: the policy call of our vectorised E2Coop (``--e2coop-variant``, default the
  authors' algorithm; 200 particles × 100 iterations) on 3U2O episodes in one
  environment, divided by the number of UAVs that ran the particle swarm in that call,
  over the calls where any did (steps where no UAV avoids cost ≈ 0.3 ms for the whole
  swarm and are reported separately).

The ratio is p50(E2Coop) / p50(ONNX Runtime). The paper's numbers (7 ms CoDe, 480 ms
E2Coop per decision, Table 2) are printed beside ours, labelled as the paper's. Timing
does not depend on the weights, so an untrained actor (no ``--checkpoint``) gives the
same figures.
"""
from __future__ import annotations

import argparse
import os
import re
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torchrl.envs import Compose, InitTracker, TransformedEnv

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from code_torchrl.envs import SwarmAvoidanceEnv  # noqa: E402
from code_torchrl.evaluate import cpu_model  # noqa: E402
from code_torchrl.export import OnboardActor, export_onnx, export_torchscript, load_torchscript, onnx_session  # noqa: E402
from code_torchrl.models import GRUActor, OneStepShield  # noqa: E402
from code_torchrl.planners import ActorPolicy, E2CoopPolicy  # noqa: E402
from code_torchrl.trained_actor import load_actor  # noqa: E402

HEADING = "## Reaction time"


def make_env(n: int, m: int, batch: int, seed: int, actor=None):
    transforms = [InitTracker()] + ([actor.make_primer()] if actor is not None else [])
    return TransformedEnv(SwarmAvoidanceEnv(n, m, batch_size=batch, seed=seed), Compose(*transforms))


@torch.no_grad()
def actor_episodes(actor: GRUActor, episodes: int, seed: int):
    """Per-UAV observation sequences and swarm policy-call times of ``episodes`` 3U2O episodes."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

    policy = ActorPolicy(actor)
    env = make_env(3, 2, 1, seed, actor)
    sequences, swarm_calls = [], []
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for e in range(episodes):
            env.set_seed(seed + e)
            td = env.reset()
            obs = []
            for _ in range(env.base_env.max_steps):
                obs.append(td.get(("agents", "observation"))[0].clone())  # [n, V, 4, 2]
                t0 = time.perf_counter()
                td = policy(td)
                swarm_calls.append((time.perf_counter() - t0) / env.base_env.n_uavs)
                td = env.step(td)
                done = bool(td.get(("next", "done")).reshape(-1)[0])
                td = step_mdp(td)
                if done:
                    break
            stacked = torch.stack(obs)  # [T, n, V, 4, 2]
            sequences.extend(stacked[:, i] for i in range(stacked.shape[1]))
    return sequences, np.array(swarm_calls[5:])


def time_step_fn(step, sequences, hidden0, repeats: int) -> np.ndarray:
    """Seconds per call of ``step(obs [1, ...], hidden) -> (action, hidden)`` over the sequences."""
    times = []
    for _ in range(repeats):
        for seq in sequences:
            h = hidden0
            for t in range(seq.shape[0]):
                o = seq[t : t + 1]
                t0 = time.perf_counter()
                _, h = step(o, h)
                times.append(time.perf_counter() - t0)
    return np.array(times)


@torch.no_grad()
def e2coop_times(episodes: int, seed: int, particles: int, iterations: int, variant: str = "authors"):
    from torchrl.envs.utils import step_mdp

    env = make_env(3, 2, 1, seed)
    planner = E2CoopPolicy(variant, particles=particles, iterations=iterations, collision_weight=1.0)
    per_planned, idle = [], []
    for e in range(episodes):
        env.set_seed(seed + e)
        td = env.reset()
        planner.bind(env)
        for _ in range(env.base_env.max_steps):
            t0 = time.perf_counter()
            td = planner(td)
            dt = time.perf_counter() - t0
            if planner.last_planned:
                per_planned.append(dt / planner.last_planned)
            else:
                idle.append(dt / env.base_env.n_uavs)
            td = env.step(td)
            done = bool(td.get(("next", "done")).reshape(-1)[0])
            td = step_mdp(td)
            if done:
                break
    return np.array(per_planned), np.array(idle)


def stats_ms(x: np.ndarray) -> dict[str, float]:
    return {"p50": float(np.median(x) * 1e3), "mean": float(x.mean() * 1e3), "p90": float(np.quantile(x, 0.9) * 1e3),
            "n": int(x.size)}


def write_docs(path: Path, section: str) -> None:
    """Replace (or append) the ``## Reaction time`` section, keeping every other section."""
    text = path.read_text() if path.exists() else "# Performance\n"
    pattern = re.compile(rf"^{re.escape(HEADING)}\n.*?(?=^## |\Z)", re.S | re.M)
    if pattern.search(text):
        text = pattern.sub(lambda _: section, text)
    else:
        text = text.rstrip("\n") + "\n\n" + section
    path.write_text(text.rstrip("\n") + "\n")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", help="code-train checkpoint of a 3U2O actor (default: an untrained actor)")
    ap.add_argument("--actor-episodes", type=int, default=5, help="3U2O episodes whose observations are replayed")
    ap.add_argument("--repeats", type=int, default=10, help="passes over the recorded sequences")
    ap.add_argument("--e2coop-episodes", type=int, default=3)
    ap.add_argument("--particles", type=int, default=200)
    ap.add_argument("--iterations", type=int, default=100)
    ap.add_argument("--e2coop-variant", choices=("authors", "project"), default="authors",
                    help="E2Coop as its authors' code runs (default) or the project's earlier variant")
    ap.add_argument("--seed", type=int, default=20240000)
    ap.add_argument("--shield-buffer", type=float, default=1.0, help="metres the shield of the shielded rows keeps")
    ap.add_argument("--write-docs", metavar="PERFORMANCE_MD", help="write the results under '## Reaction time'")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)

    if args.checkpoint:
        actor, config = load_actor(args.checkpoint)
        if (config["env"]["n_uavs"], config["env"]["n_obstacles"]) != (3, 2):
            sys.exit(f"reaction_time: error: the benchmark runs 3U2O; {args.checkpoint} is a "
                     f"{config['env']['n_uavs']}U{config['env']['n_obstacles']}O checkpoint")
        source = f"checkpoint `{args.checkpoint}`"
    else:
        torch.manual_seed(0)
        actor = GRUActor((5, 4, 2), 3).eval()
        source = "an untrained 3U2O actor (timing does not depend on the weights)"

    sequences, swarm_calls = actor_episodes(actor, args.actor_episodes, args.seed)
    shield = OneStepShield.for_env(make_env(3, 2, 1, args.seed), buffer=args.shield_buffer).eval()
    onboard = OnboardActor(actor).eval()
    h0 = torch.zeros(1, onboard.hidden_size)
    with tempfile.TemporaryDirectory() as tmp:
        ts = load_torchscript(export_torchscript(actor, Path(tmp) / "actor.pt"))
        sess = onnx_session(export_onnx(actor, Path(tmp) / "actor.onnx"), threads=1)
        np_seq = [s.numpy().astype(np.float32) for s in sequences]
        h0_np = np.zeros((1, onboard.hidden_size), np.float32)

        def ort_step(o, h):
            return sess.run(None, {"observation": o, "hidden": h})

        time_step_fn(ort_step, np_seq[:3], h0_np, 1)  # warm-up
        t_onnx = time_step_fn(ort_step, np_seq, h0_np, args.repeats)
        shielded = onnx_session(export_onnx(actor, Path(tmp) / "shielded.onnx", shield=shield), threads=1)

        def ort_shielded(o, h):
            return shielded.run(None, {"observation": o, "hidden": h})

        time_step_fn(ort_shielded, np_seq[:3], h0_np, 1)
        t_onnx_shield = time_step_fn(ort_shielded, np_seq, h0_np, args.repeats)
        ts_shield = load_torchscript(export_torchscript(actor, Path(tmp) / "shielded.pt", shield=shield))
        with torch.inference_mode():
            time_step_fn(ts, sequences[:3], h0, 2)
            t_ts = time_step_fn(ts, sequences, h0, args.repeats)
            time_step_fn(ts_shield, sequences[:3], h0, 2)
            t_ts_shield = time_step_fn(ts_shield, sequences, h0, args.repeats)
            time_step_fn(onboard, sequences[:3], h0, 1)
            t_eager = time_step_fn(onboard, sequences, h0, args.repeats)
    t_e2, t_idle = e2coop_times(args.e2coop_episodes, args.seed, args.particles, args.iterations, args.e2coop_variant)

    rows = {
        "CoDe actor, ONNX Runtime (1 thread)": stats_ms(t_onnx),
        "CoDe actor, TorchScript (1 thread)": stats_ms(t_ts),
        "CoDe actor, eager `OnboardActor` (nn.Module)": stats_ms(t_eager),
        f"CoDe actor + one-step shield ({args.shield_buffer:g} m), ONNX Runtime (1 thread)": stats_ms(t_onnx_shield),
        f"CoDe actor + one-step shield ({args.shield_buffer:g} m), TorchScript (1 thread)": stats_ms(t_ts_shield),
        "CoDe actor, eager `GRUActor` TensorDict policy (swarm call / 3)": stats_ms(swarm_calls),
        f"E2Coop (ours, {args.e2coop_variant} variant, {args.particles} particles × {args.iterations} iterations), "
        "call / avoiding UAVs in it": stats_ms(t_e2),
        "E2Coop (ours), steps without avoidance, per UAV": stats_ms(t_idle) if t_idle.size else None,
    }
    ratio = (rows[next(k for k in rows if k.startswith("E2Coop (ours, "))]["p50"]
             / rows["CoDe actor, ONNX Runtime (1 thread)"]["p50"])
    lines = [
        HEADING, "",
        "Per-UAV decision time on one thread, 3U2O. Command:", "",
        "```bash",
        ".venv/bin/python bench/reaction_time.py "
        + " ".join(a for a in (argv if argv is not None else sys.argv[1:]) if a),
        "```", "",
        f"Machine: {cpu_model()}, {os.cpu_count()} logical CPUs shared with other jobs "
        f"(load average {os.getloadavg()[0]:.1f} at the end of the run), torch {torch.__version__}, "
        f"onnxruntime {__import__('onnxruntime').__version__}, one thread. Actor: {source}; "
        f"{len(sequences)} UAV observation sequences from {args.actor_episodes} episodes, replayed {args.repeats}×; "
        f"E2Coop on {args.e2coop_episodes} episodes in one environment. A checkpoint from a 32-episode "
        "`code-train env=3u2o` run is enough here: the weights do not change the timing. Samples: "
        "single-UAV calls for the exported/eager actor rows, policy calls for the swarm and E2Coop rows.", "",
        "| policy | p50 (ms) | mean (ms) | p90 (ms) | samples |",
        "|---|---|---|---|---|",
    ]
    for name, s in rows.items():
        if s is not None:
            lines.append(f"| {name} | {s['p50']:.4f} | {s['mean']:.4f} | {s['p90']:.4f} | {s['n']} |")
    lines += [
        "| *paper, Table 2: CoDe* | — | 7 (0.007 ± 0.01 s) | — | — |",
        "| *paper, Table 2: E2Coop* | — | 480 (0.48 ± 0.05 s) | — | — |",
        "",
        f"E2Coop / exported actor (ONNX Runtime), p50: **{ratio:,.0f}×** (paper: 480 / 7 ≈ 69×). "
        f"Target: exported actor p50 ≤ 0.05 ms — "
        f"{'met' if rows['CoDe actor, ONNX Runtime (1 thread)']['p50'] <= 0.05 else 'NOT met'} "
        f"(with the shield: "
        f"{rows[next(k for k in rows if k.startswith('CoDe actor + one-step shield'))]['p50']:.3f} ms); "
        f"≥ 1000× faster than our E2Coop — {'met' if ratio >= 1000 else 'NOT met'}.",
        "The paper's figures come from other hardware and implementations (and its E2Coop is MATLAB); they are "
        "shown for scale only.", "",
    ]
    section = "\n".join(lines)
    print(section)
    if args.write_docs:
        write_docs(Path(args.write_docs), section)
        print(f"wrote {args.write_docs}")


if __name__ == "__main__":
    main()
