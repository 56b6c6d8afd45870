"""Environment throughput: SwarmAvoidanceEnv (3U2O) against VMAS ``navigation`` (3 agents).

Measures, for each backend (``torch``: the tensor kernel, ``native``: the compiled one) and
each batch size B, single-threaded by default:

- ``env.step``: a loop of ``env.step`` + ``env.step_mdp`` with zero actions, timing only
  ``env.step`` (TorchRL's ``EnvBase.step`` around our ``_step``: what a collector pays).
  env-steps/s = B / time per ``env.step``. Reported in wall-clock time and in the
  thread's CPU time (the machine may be shared: CPU time leaves out the time the
  process waited for a core, wall time does not).
- ``env.rollout``: ``env.rollout(T, zero_policy, auto_reset=True,
  break_when_any_done=False)``: auto-reset ON, finished environments are reset inside
  the rollout (TorchRL's ``step_and_maybe_reset``), results stacked into ``[B, T]``;
  wall-clock and CPU time, as for ``env.step``.
- VMAS ``navigation`` with 3 agents, ``vmas.make_env("navigation", num_envs=B,
  n_agents=3, device="cpu", continuous_actions=True)``, stepped with random actions.
- The floor of TorchRL's own ``EnvBase.step`` at B = 1: an env with the same specs
  whose ``_step`` returns a prebuilt tensordict.

Prints a markdown table and writes it to ``docs/performance.md`` under
``## Environment throughput`` (other sections of that file are kept).

    python bench/env_throughput.py                       # B = 1 64 1024 16384, both backends
    python bench/env_throughput.py --batch-sizes 1 1024 --steps 100 --skip-vmas --no-write --backends native
"""
from __future__ import annotations

import argparse
import datetime
import os
import platform
import re
import sys
import time
from pathlib import Path

import torch

from code_torchrl.envs import SwarmAvoidanceEnv
from code_torchrl.evaluate import cpu_model

REPO = Path(__file__).resolve().parents[1]
DOC = REPO / "docs" / "performance.md"
SECTION = "## Environment throughput"


def loadavg() -> str:
    try:
        return " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "n/a"


def steps_for(B: int, steps: int) -> int:
    """Fewer timed steps for the large batches (each takes milliseconds)."""
    return max(10, steps // 10) if B >= 4096 else steps


def time_env_step(B: int, steps: int, repeats: int, backend: str = "torch") -> tuple[float, float]:
    """Best (wall, cpu) seconds per env.step over ``repeats`` runs of ``steps`` steps."""
    env = SwarmAvoidanceEnv(3, 2, batch_size=B, seed=0, backend=backend)
    zero = torch.zeros(B, 3, 1)
    td = env.reset()
    td["agents", "action"] = zero
    for _ in range(10):
        td = env.step_mdp(env.step(td))
        td["agents", "action"] = zero
    best_w = best_c = float("inf")
    for _ in range(repeats):
        w = c = 0.0
        for _ in range(steps):
            w0, c0 = time.perf_counter(), time.thread_time()
            td = env.step(td)
            w += time.perf_counter() - w0
            c += time.thread_time() - c0
            td = env.step_mdp(td)
            td["agents", "action"] = zero
        best_w, best_c = min(best_w, w / steps), min(best_c, c / steps)
    return best_w, best_c


def time_rollout(B: int, steps: int, repeats: int, backend: str = "torch") -> tuple[float, float]:
    """Best (wall, cpu) seconds per env-step batch of ``env.rollout`` with auto-reset on."""
    env = SwarmAvoidanceEnv(3, 2, batch_size=B, seed=0, backend=backend)
    zero = torch.zeros(B, 3, 1)

    def policy(td):
        return td.set(("agents", "action"), zero)

    env.rollout(5, policy, auto_reset=True, break_when_any_done=False)
    best_w = best_c = float("inf")
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.thread_time()
        env.rollout(steps, policy, auto_reset=True, break_when_any_done=False)
        best_w = min(best_w, (time.perf_counter() - w0) / steps)
        best_c = min(best_c, (time.thread_time() - c0) / steps)
    return best_w, best_c


def time_vmas(B: int, steps: int, repeats: int) -> float | None:
    """Best wall seconds per VMAS navigation step (3 agents, random continuous actions)."""
    try:
        import vmas
    except ImportError:
        return None
    env = vmas.make_env("navigation", num_envs=B, n_agents=3, device="cpu", continuous_actions=True, seed=0)
    env.reset()
    gen = torch.Generator().manual_seed(0)

    def actions():
        return [torch.rand(B, 2, generator=gen) * 2 - 1 for _ in range(3)]

    for _ in range(5):
        env.step(actions())
    best = float("inf")
    for _ in range(repeats):
        acts = [actions() for _ in range(steps)]
        t0 = time.perf_counter()
        for a in acts:
            env.step(a)
        best = min(best, (time.perf_counter() - t0) / steps)
    return best


def torchrl_floor(steps: int, repeats: int) -> float:
    """Wall seconds of EnvBase.step at B = 1 for an env whose _step returns a prebuilt tensordict."""

    class Prebuilt(SwarmAvoidanceEnv):
        def _step(self, tensordict):
            return self._prebuilt.copy()

    env = Prebuilt(3, 2, batch_size=1, seed=0)
    td = env.reset()
    td["agents", "action"] = torch.zeros(1, 3, 1)
    env._prebuilt = SwarmAvoidanceEnv._step(env, td)
    best = float("inf")
    for _ in range(repeats):
        t = 0.0
        for _ in range(steps):
            t0 = time.perf_counter()
            out = env.step(td)
            t += time.perf_counter() - t0
            out.pop("next")
        best = min(best, t / steps)
    copy = min(_time(lambda: env._prebuilt.copy(), steps) for _ in range(repeats))
    return best - copy


def _time(fn, n: int) -> float:
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t0) / n


def fmt_rate(x: float | None) -> str:
    if x is None:
        return "–"
    return f"{x / 1e6:.2f} M" if x >= 1e6 else f"{x / 1e3:.1f} k"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 64, 1024, 16384])
    parser.add_argument("--steps", type=int, default=200, help="timed steps per run (batches >= 4096: steps/10)")
    parser.add_argument("--repeats", type=int, default=3, help="runs per measurement; the best is reported")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--backends", nargs="+", choices=["torch", "native"], default=["torch", "native"])
    parser.add_argument("--skip-vmas", action="store_true")
    parser.add_argument("--no-write", action="store_true", help=f"print only, do not update {DOC.relative_to(REPO)}")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    load_before = loadavg()
    rows = []
    if "native" in args.backends:
        SwarmAvoidanceEnv(3, 2, backend="native")  # build the compiled kernel (once per machine) before timing
    for B in args.batch_sizes:
        n = steps_for(B, args.steps)
        vm = None if args.skip_vmas else time_vmas(B, max(5, n // 4), args.repeats)
        for backend in args.backends:
            wall, cpu = time_env_step(B, n * (5 if B == 1 else 1), args.repeats, backend)
            roll, roll_cpu = time_rollout(B, min(n, 60), args.repeats, backend)
            rows.append((backend, B, wall, cpu, roll, roll_cpu, vm))
            print(f"{backend} B={B}: env.step {wall * 1e6:.0f} us (cpu {cpu * 1e6:.0f} us), rollout "
                  f"{roll * 1e6:.0f} us/step (cpu {roll_cpu * 1e6:.0f} us)"
                  + ("" if vm is None else f", vmas {vm * 1e6:.0f} us/step"), flush=True)
    floor = torchrl_floor(2000, args.repeats)
    load_after = loadavg()

    lines = [
        "| backend | B | `env.step` (µs) | env-steps/s, `env.step` | same, CPU time | env-steps/s, `rollout` "
        "(auto-reset) | same, CPU time | VMAS `navigation` env-steps/s | ratio to VMAS |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for backend, B, wall, cpu, roll, roll_cpu, vm in rows:
        ratio = "–" if vm is None else f"{vm / wall:.0f}×"
        lines.append(f"| {backend} | {B} | {wall * 1e6:,.0f} | {fmt_rate(B / wall)} | {fmt_rate(B / cpu)} "
                     f"| {fmt_rate(B / roll)} | {fmt_rate(B / roll_cpu)} | {fmt_rate(None if vm is None else B / vm)} "
                     f"| {ratio} |")
    table = "\n".join(lines)
    versions = f"torch {torch.__version__}, torchrl {_version('torchrl')}, tensordict {_version('tensordict')}"
    if not args.skip_vmas:
        versions += f", vmas {_version('vmas')}"
    cmd = "python " + " ".join([Path(sys.argv[0]).as_posix().split(str(REPO) + "/")[-1], *sys.argv[1:]])
    header = (
        f"Measured {datetime.date.today().isoformat()} on {cpu_model()} ({os.cpu_count()} cores), "
        f"{args.threads} thread(s) (`torch.set_num_threads({args.threads})`), {versions}, Python "
        f"{platform.python_version()}. Command: `{cmd}`. Load average before/after: {load_before} / {load_after} "
        "(the machine is shared; CPU-time rates leave out the time spent waiting for a core)."
    )
    body = (
        f"{header}\n\n{table}\n\n"
        f"Scenario 3U2O, zero actions; backend `torch` is the tensor kernel (the default), `native` the "
        f"compiled one (`SwarmAvoidanceEnv(backend=\"native\")`). env-steps = B × steps. "
        f"`env.step` is timed alone in a loop of "
        f"`env.step` + `env.step_mdp` (no reset: finished episodes keep flying, which costs the same). "
        f"`rollout` = `env.rollout(T, policy, auto_reset=True, break_when_any_done=False)`, i.e. auto-reset "
        f"on (finished environments are reset inside the rollout) and the steps stacked into a `[B, T]` "
        f"tensordict. VMAS: `vmas.make_env(\"navigation\", num_envs=B, n_agents=3, device=\"cpu\", "
        f"continuous_actions=True)`, random actions. TorchRL's own `EnvBase.step` around a `_step` that "
        f"returns a prebuilt tensordict costs {floor * 1e6:.0f} µs at B = 1 (the floor for any TorchRL env)."
    )
    print()
    print(body)
    if not args.no_write:
        write_section(body)
        print(f"\nwritten to {DOC.relative_to(REPO)} under '{SECTION}'")


def _version(mod: str) -> str:
    try:
        return __import__(mod).__version__
    except Exception:  # noqa: BLE001
        return "n/a"


BEGIN, END = "<!-- env_throughput:begin (written by bench/env_throughput.py) -->", "<!-- env_throughput:end -->"


def write_section(body: str) -> None:
    """Put the measurements between the markers inside '## Environment throughput'; keep the rest of the file."""
    text = DOC.read_text() if DOC.exists() else "# Performance\n"
    block = f"{BEGIN}\n\n{body}\n\n{END}"
    if BEGIN in text and END in text:
        start, stop = text.index(BEGIN), text.index(END) + len(END)
        text = text[:start] + block + text[stop:]
    elif SECTION in text:
        m = re.search(rf"^{re.escape(SECTION)}\n.*?(?=^## |\Z)", text, re.S | re.M)
        text = text[: m.end()].rstrip("\n") + "\n\n" + block + "\n\n" + text[m.end():]
    else:
        text = text.rstrip("\n") + f"\n\n{SECTION}\n\n{block}\n"
    DOC.parent.mkdir(parents=True, exist_ok=True)
    DOC.write_text(text.rstrip("\n") + "\n")


if __name__ == "__main__":
    main()
