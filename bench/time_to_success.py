"""Wall time to a validation success level against ``train.num_envs`` and ``algo.updates_per_episode``.

Reads the finished runs of a sweep such as ``code-train -m +experiment=time_to_success``
(each run stops at the first validation that reaches ``train.stop_at_success``) and gives, per
(num_envs, updates per episode) cell over its seeds: the wall time and the training episodes to
the level, the gradient steps taken by then, the seeds that reached it, and the test success of
the chosen and of the last actor. Prints a markdown table; ``--figure`` draws the wall time
against ``num_envs``, one line per updates-per-episode value (mean, with each seed's point);
``--json`` keeps the per-run numbers.

    python bench/time_to_success.py runs/time_to_success --level 0.90 \\
        --figure docs/figures/time_to_success_3u2o.png --json docs/figures/time_to_success_3u2o.json
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

from code_torchrl.report import Run, find_runs, iqm_ci


def cell_of(run: Run) -> tuple[int, float]:
    """(num_envs, updates per episode) of a run, from its saved config."""
    return int(run.config["train"]["num_envs"]), float(run.config["algo"]["updates_per_episode"])


def run_row(run: Run, level: str) -> dict:
    """What one finished run says about reaching ``level`` (times are None where it never did)."""
    s = run.summary
    envs, upe = cell_of(run)
    reached = level in s.get("time_to_success_s", {})
    # a run stopped at the level ended at the validation that reached it: its counts are the level's
    stopped = reached and s.get("stopped_at_success") is not None
    timers = s.get("time_s", {})
    return {
        "num_envs": envs, "updates_per_episode": upe, "seed": run.seed,
        "path": str(run.path), "reached": reached,
        "time_s": s["time_to_success_s"][level] if reached else None,
        "episodes": s["episodes"] if stopped else None,
        "gradient_steps": s["gradient_steps"]["critic"] if stopped else None,
        "wall_time_s": s["wall_time_s"],
        "collection_s": timers.get("collection_s"), "update_s": timers.get("update_s"),
        "test_success_chosen": s["eval"]["success_rate"], "test_success_last": s["eval_last"]["success_rate"],
    }


def _mean_std(values: list[float]) -> str:
    """``mean ± std`` in whole units (seconds, episodes, steps); code_torchrl.report's keeps two decimals."""
    if not values:
        return "—"
    std = statistics.stdev(values) if len(values) > 1 else 0.0
    return f"{statistics.fmean(values):,.0f} ± {std:,.0f}"


def _shares(cell: list[dict]) -> str:
    """Mean share of the runs' wall time spent collecting and updating (where the time goes)."""
    timed = [r for r in cell if r["collection_s"] is not None and r["update_s"] is not None]
    if not timed:
        return "—"
    total = sum(r["wall_time_s"] for r in timed)
    return (f"{sum(r['collection_s'] for r in timed) / total:.0%} / "
            f"{sum(r['update_s'] for r in timed) / total:.0%}")


def table(rows: list[dict]) -> str:
    """The markdown table, one line per cell, ordered by updates per episode, then num_envs."""
    lines = ["| updates / episode | `num_envs` | reached | wall time to the level (s) | IQM [95 % CI] (s) "
             "| episodes | gradient steps | collection / updates, share of the run | test success, chosen / last |",
             "|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for upe, envs in sorted({(r["updates_per_episode"], r["num_envs"]) for r in rows}):
        cell = [r for r in rows if r["num_envs"] == envs and r["updates_per_episode"] == upe]
        done = [r for r in cell if r["reached"]]
        times = [r["time_s"] for r in done]
        ci = iqm_ci(times) if len(times) > 1 else None
        chosen = statistics.fmean(r["test_success_chosen"] for r in cell)
        last = statistics.fmean(r["test_success_last"] for r in cell)
        lines.append(
            f"| {upe:g} | {envs} | {len(done)}/{len(cell)} | {_mean_std(times)} | "
            + ("—" if ci is None else f"{ci[0]:,.0f} [{ci[1]:,.0f}, {ci[2]:,.0f}]")
            + f" | {_mean_std([r['episodes'] for r in done if r['episodes'] is not None])}"
            f" | {_mean_std([r['gradient_steps'] for r in done if r['gradient_steps'] is not None])}"
            f" | {_shares(cell)} | {chosen:.2f} / {last:.2f} |")
    return "\n".join(lines)


def figure(rows: list[dict], level: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for upe in sorted({r["updates_per_episode"] for r in rows}):
        envs = sorted({r["num_envs"] for r in rows if r["updates_per_episode"] == upe})
        seeds = {e: [r["time_s"] for r in rows
                     if r["updates_per_episode"] == upe and r["num_envs"] == e and r["reached"]]
                 for e in envs}
        means = [statistics.fmean(seeds[e]) if seeds[e] else float("nan") for e in envs]
        (line,) = ax.plot(envs, means, marker="o", label=f"{upe:g} updates / episode")
        for e in envs:  # each seed's run, in its line's colour
            ax.scatter([e] * len(seeds[e]), seeds[e], s=12, alpha=0.5, color=line.get_color())
    ax.set_xscale("log", base=2)
    ax.set_xlabel("train.num_envs (environments collected side by side)")
    ax.set_ylabel(f"wall time to {float(level):.0%} validation success (s)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("sweep", type=Path, help="a sweep folder (its finished runs are read)")
    parser.add_argument("--level", default="0.90", help="the success level, as summary.json names it (default 0.90)")
    parser.add_argument("--figure", type=Path, help="PNG of the wall time against num_envs")
    parser.add_argument("--json", type=Path, help="the per-run numbers")
    args = parser.parse_args(argv)
    if not args.sweep.is_dir():
        parser.error(f"sweep={str(args.sweep)!r} is not a folder; allowed: a code-train sweep folder")
    runs = [run for run in find_runs(args.sweep) if run.summary is not None]
    if not runs:
        parser.error(f"sweep={str(args.sweep)!r} holds no finished run (no summary.json below it)")
    rows = [run_row(run, args.level) for run in runs]
    print(table(rows))
    if args.figure:
        figure(rows, args.level, args.figure)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"level": args.level, "command": " ".join(["python", *sys.argv]), "runs": rows},
                                        indent=1) + "\n")


if __name__ == "__main__":
    main()
