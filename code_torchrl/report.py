"""``code-report RUN_DIR``: Table 1, learning curves and evaluation summary of a sweep.

Reads every run below ``RUN_DIR`` (a folder with ``config.yaml`` and TensorBoard events
or TorchRL CSV scalars, as ``code-train`` writes them with ``logger=tensorboard|csv``), groups runs by
scenario × reward × algorithm and aggregates over seeds:

* ``table1.md`` / ``table1.csv``: mean ± std across seeds of each run's mean training
  reward over its last 100 episodes (and the paper's within-run std, pooled), and beside it
  the interquartile mean with its 95 % stratified-bootstrap CI across seeds (``rliable``,
  the ``stats`` extra; left out without it);
* ``learning_curves.png`` / ``.pdf``: one panel per scenario × reward, per algorithm the
  seed-mean of a 100-episode moving average with a ±1 std band across seeds;
* ``table1_vs_paper.md``: our Table 1 beside the paper's (its values and ranks) for the
  settings the paper reports;
* ``evaluation.md``: success and collision rates on the held-back test seeds of the actor
  chosen on validation seeds, the last actor's success rate, wall time and the time to
  90 % / 95 % validation success (``summary.json``) where present, and ``test_metrics.md``:
  the test success and collision rates as settings × algorithms tables.

Unfinished runs (no ``summary.json``) are used with what they have logged and listed.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import statistics
import sys
import warnings
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib
import numpy as np
import yaml
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from code_torchrl.config import comparable_saved

REWARD_TAG = "train/episode_reward"
ALGO_ORDER = ("code", "naive_default", "maddpg", "vdn", "coma", "shapley", "iql")

# The paper's Table 1: mean ± std of the reward over the last 100 training episodes
# (its std is within one run's 100 episodes). Reference data, typed in from the paper.
PAPER_TABLE1: dict[tuple[str, str], dict[str, tuple[float, float]]] = {
    ("2u1o", "ave"): {"code": (10.3548, 7.4983), "naive_default": (7.5414, 5.9884), "vdn": (-3.7882, 4.3642),
                      "coma": (3.1346, 6.2866), "shapley": (-6.5211, 2.3877), "iql": (1.9271, 5.4299)},
    ("3u2o", "ave"): {"code": (8.1630, 3.5079), "naive_default": (1.5522, 4.9130), "vdn": (1.2905, 4.2112),
                      "coma": (-2.3754, 5.0504), "shapley": (1.6017, 6.9373), "iql": (-3.8316, 8.0040)},
    ("2u1o", "min"): {"code": (15.0234, 2.7736), "naive_default": (4.6630, 2.6657), "vdn": (1.9819, 4.2387),
                      "coma": (-8.4646, 5.0645), "shapley": (-7.0930, 0.1360), "iql": (2.3201, 6.4832)},
    ("3u2o", "min"): {"code": (5.8231, 5.2555), "naive_default": (0.3393, 3.7980), "vdn": (1.3205, 2.5263),
                      "coma": (-8.7307, 6.5867), "shapley": (-7.4533, 0.0911), "iql": (-3.2055, 6.4764)},
}


@dataclass
class Run:
    path: Path
    env: str
    reward: str
    algo: str
    seed: int
    rewards: list[float] = field(default_factory=list)
    summary: dict | None = None
    config: dict = field(default_factory=dict)

    @property
    def group(self) -> tuple[str, str]:
        return self.env, self.reward


def read_scalars(tb_dir: Path, tag: str) -> list[float]:
    """Values of ``tag`` from all event files below ``tb_dir``, ordered by step."""
    points: dict[int, float] = {}
    for path in sorted(tb_dir.rglob("events.out.tfevents.*")):
        acc = EventAccumulator(str(path), size_guidance={"scalars": 0})
        acc.Reload()
        if tag in acc.Tags().get("scalars", []):
            for event in acc.Scalars(tag):
                points[event.step] = event.value  # a resumed run re-logs nothing twice; last write wins
    return [points[step] for step in sorted(points)]


def read_csv_scalars(csv_dir: Path, tag: str) -> list[float]:
    """Values of ``tag`` from TorchRL's CSV logger (``csv/scalars/<tag>.csv``: ``step,value`` rows), by step."""
    path = csv_dir / "scalars" / f"{tag}.csv"
    points: dict[int, float] = {}
    if path.is_file():
        for line in path.read_text().splitlines():
            step, _, value = line.partition(",")
            if value:
                points[int(step)] = float(value)  # a resumed run re-logs the episodes after its checkpoint: last wins
    return [points[step] for step in sorted(points)]


def read_run_scalars(run_dir: Path, tag: str) -> list[float]:
    """``tag`` of a run logged with ``logger=tensorboard`` (``tensorboard/``) or ``logger=csv`` (``csv/``)."""
    if (run_dir / "tensorboard").is_dir():
        return read_scalars(run_dir / "tensorboard", tag)
    return read_csv_scalars(run_dir / "csv", tag)


def _run_of(run_dir: Path, cfg_path: Path) -> Run:
    """The run described by ``config.yaml``; ``ValueError`` naming what is wrong with it."""
    try:
        cfg = yaml.safe_load(cfg_path.read_text())
    except yaml.YAMLError as err:
        raise ValueError(f"config.yaml is not valid YAML ({str(err).splitlines()[0]})") from None
    if not isinstance(cfg, dict):
        raise ValueError("config.yaml is not a mapping of settings")
    try:
        algo = cfg["algo"]["name"]
        if algo in ("code", "naive_default"):
            algo += f"[{cfg['algo'].get('actor_update')}]"  # the two actor updates are different learners
        run = Run(run_dir, cfg["env"]["name"], cfg["reward"], algo, int(cfg["seed"]), config=cfg)
    except KeyError as err:
        raise ValueError(f"config.yaml has no {err} (expected algo.name, env.name, reward and seed)") from None
    except (TypeError, ValueError) as err:
        raise ValueError(f"config.yaml has an unusable algo.name, env.name, reward or seed ({err})") from None
    summary_path = run_dir / "summary.json"
    try:
        run.summary = json.loads(summary_path.read_text()) if summary_path.is_file() else None
    except ValueError as err:
        raise ValueError(f"summary.json is not valid JSON ({err})") from None
    return run


def find_runs(root: Path, skipped: list[str] | None = None) -> list[Run]:
    """The runs below ``root``; a run whose files cannot be read is left out with a warning on
    stderr (and in ``skipped``), so one damaged folder does not stop the report."""
    runs = []
    for cfg_path in sorted(root.rglob("config.yaml")):
        run_dir = cfg_path.parent
        logged = (run_dir / "tensorboard").is_dir() or (run_dir / "csv").is_dir()
        if not logged or any(p.startswith("previous-") for p in run_dir.parts):
            continue
        try:
            run = _run_of(run_dir, cfg_path)
        except ValueError as err:
            note = f"{run_dir.relative_to(root) if run_dir != root else run_dir}: {err}"
            print(f"code-report: warning: skipped {note}", file=sys.stderr)
            if skipped is not None:
                skipped.append(note)
            continue
        run.rewards = read_run_scalars(run_dir, REWARD_TAG)
        runs.append(run)
    return runs


def _base(label: str) -> str:
    """The algorithm of a label: ``code[dpg]`` -> ``code``."""
    return label.split("[")[0]


def _setting(group: tuple[str, str]) -> str:
    """Row label of a scenario × reward, e.g. ``2U1O r_ave``."""
    return f"{group[0].upper()} r_{group[1]}"


def _matrix(corner: str, algos: list[str], rows: list[tuple[str, list[str]]]) -> str:
    """Markdown table: one row per setting, one column per algorithm."""
    lines = [f"| {corner} | " + " | ".join(algos) + " |", "|" + "---|" * (len(algos) + 1)]
    lines += ["| " + " | ".join([label, *cells]) + " |" for label, cells in rows]
    return "\n".join(lines) + "\n"


def _algos(runs: list[Run]) -> list[str]:
    """Algorithms present, in the paper's column order (variants beside their base)."""
    def rank(label: str) -> tuple[int, str]:
        base = _base(label)
        return (ALGO_ORDER.index(base) if base in ALGO_ORDER else len(ALGO_ORDER), label)

    return sorted({r.algo for r in runs}, key=rank)


def _fmt(values: list[float]) -> str:
    """``mean ± std`` across values; one value alone has no spread to show."""
    if not values:
        return "—"
    if len(values) == 1:
        return f"{values[0]:.2f}"
    return f"{statistics.fmean(values):.2f} ± {statistics.stdev(values):.2f}"


def _cells(runs: list[Run]) -> dict[tuple, list[Run]]:
    """Runs with logged episodes by ``((env, reward), algo)``."""
    cells: dict[tuple, list[Run]] = defaultdict(list)
    for r in runs:
        if r.rewards:
            cells[(r.group, r.algo)].append(r)
    return cells


def pooled_config_differences(runs: list[Run]) -> list[str]:
    """One line per table cell whose seeds were run with different settings (seed and budget keys aside)."""
    lines = []
    for (group, algo), chosen in sorted(_cells(runs).items()):
        configs = [comparable_saved({k: v for k, v in r.config.items() if k != "seed"}) for r in chosen]
        keys = sorted({key for c in configs for key in c if len({repr(other.get(key)) for other in configs}) > 1})
        if keys:
            values = "; ".join(f"{key} ({' | '.join(sorted({repr(c.get(key)) for c in configs}))})" for key in keys)
            lines.append(f"{_setting(group)} {algo} pools {len(chosen)} runs whose configs differ in {values}")
    return lines


STATS_MISSING = ("IQM and bootstrap CIs left out: they need rliable, "
                 "pip install -c constraints.txt -e '.[stats]'")


def has_rliable() -> bool:
    """Whether rliable imports (the ``stats`` extra; it also fails to import beside pandas 3)."""
    try:
        import rliable.library  # noqa: F401  (the optional stats extra)
    except (ImportError, TypeError):
        return False
    return True


def iqm_ci(values: list[float], reps: int = 2000, seed: int = 0) -> tuple[float, float, float] | None:
    """Interquartile mean across seeds and its 95 % stratified-bootstrap CI (rliable, ``reps``
    resamples from a fixed seed, so the report is reproducible); ``None`` without rliable."""
    if not has_rliable():
        return None
    from rliable import library, metrics  # the optional stats extra, present (has_rliable)

    scores = {"cell": np.asarray(values, dtype=float).reshape(-1, 1)}  # runs x tasks, one task per cell
    # rliable's stratified bootstrap draws from numpy's global generator whatever random_state
    # says, so the global state is seeded here and given back afterwards
    outer = np.random.get_state()
    np.random.seed(seed)
    try:
        with warnings.catch_warnings():  # arch deprecates the RandomState that rliable passes on
            warnings.simplefilter("ignore", FutureWarning)
            point, interval = library.get_interval_estimates(
                scores, lambda x: np.array([metrics.aggregate_iqm(x)]), reps=reps,
                random_state=np.random.RandomState(seed))
    finally:
        np.random.set_state(outer)
    return float(point["cell"][0]), float(interval["cell"][0, 0]), float(interval["cell"][1, 0])


def _fmt_stats(values: list[float]) -> str:
    """``mean ± std`` and, with rliable and two or more seeds, ``IQM [95 % CI]``, in one cell."""
    text = _fmt(values)
    stats = iqm_ci(values) if len(values) > 1 else None
    return text if stats is None else f"{text}<br>IQM {stats[0]:.2f} [{stats[1]:.2f}, {stats[2]:.2f}]"


def _ranks(means: dict[str, float]) -> dict[str, int]:
    order = sorted(means, key=means.get, reverse=True)
    return {algo: order.index(algo) + 1 for algo in means}


def table1(runs: list[Run], last: int, out: Path) -> str:
    groups = sorted({r.group for r in runs})
    algos = _algos(runs)
    cells = _cells(runs)
    rows, rows_csv = [], []
    for group in groups:
        row = []
        for algo in algos:
            chosen = cells.get((group, algo), [])
            per_seed = [statistics.fmean(r.rewards[-last:]) for r in chosen]
            pooled = [v for r in chosen for v in r.rewards[-last:]]
            row.append(f"{_fmt_stats(per_seed)} (n={len(per_seed)})" if per_seed else "—")
            stats = iqm_ci(per_seed) if len(per_seed) > 1 else None
            rows_csv.append({
                "scenario": group[0], "reward": group[1], "algo": algo, "seeds": len(per_seed),
                "mean": statistics.fmean(per_seed) if per_seed else math.nan,
                "std_across_seeds": statistics.stdev(per_seed) if len(per_seed) > 1 else math.nan,
                "std_pooled_episodes": statistics.pstdev(pooled) if pooled else math.nan,
                "episodes_per_seed": ",".join(str(len(r.rewards)) for r in chosen),
                "iqm": stats[0] if stats else math.nan,
                "iqm_ci95_low": stats[1] if stats else math.nan,
                "iqm_ci95_high": stats[2] if stats else math.nan,
            })
        rows.append((_setting(group), row))
    text = _matrix("scenario", algos, rows)
    (out / "table1.md").write_text(text)
    with open(out / "table1.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows_csv[0]) if rows_csv else ["scenario"])
        writer.writeheader()
        writer.writerows(rows_csv)
    return text


def paper_comparison(runs: list[Run], last: int, out: Path) -> str | None:
    """Our Table 1 beside the paper's, with the rank of each algorithm in both.

    Only the ordering compares: the paper's environment differs from ours in details that
    set the reward scale (docs/environment.md). Our ± is across seeds, the paper's within
    one run's last 100 episodes; ``episode std`` is ours pooled over seeds, its nearest match.
    """
    cells = _cells(runs)
    groups = [g for g in PAPER_TABLE1 if any(key[0] == g for key in cells)]
    if not groups:
        return None
    lines = ["| scenario | algorithm | paper | paper rank | here (across seeds) | here: episode std | here rank |",
             "|---|---|---|---|---|---|---|"]
    for group in groups:
        paper = PAPER_TABLE1[group]
        ours = {algo: [statistics.fmean(r.rewards[-last:]) for r in cells[(group, algo)]]
                for algo in _algos(runs) if (group, algo) in cells and _base(algo) in paper}
        paper_rank = _ranks({algo: mean for algo, (mean, _) in paper.items()})
        our_rank = _ranks({algo: statistics.fmean(v) for algo, v in ours.items()})
        for algo in sorted(paper, key=paper_rank.get):
            mean, std = paper[algo]
            head = f"| {_setting(group)} | {{}} | {mean:.2f} ± {std:.2f} | {paper_rank[algo]} |"
            variants = [label for label in ours if _base(label) == algo]
            if not variants:
                lines.append(head.format(algo) + " — | — | — |")
            for label in variants:
                pooled = [v for r in cells[(group, label)] for v in r.rewards[-last:]]
                lines.append(head.format(label) + f" {_fmt(ours[label])} (n={len(ours[label])}) | "
                             f"{statistics.pstdev(pooled):.2f} | {our_rank[label]} |")
    text = "\n".join(lines) + "\n"
    (out / "table1_vs_paper.md").write_text(text)
    return text


def moving_average(values: list[float], window: int) -> np.ndarray:
    x = np.asarray(values, dtype=float)
    if len(x) < window:
        window = max(len(x), 1)
    kernel = np.ones(window) / window
    return np.convolve(x, kernel, mode="valid")


CURVE_LEGEND = "line: mean over seeds; band: ± 1 std across seeds"


def learning_curves(runs: list[Run], window: int, out: Path) -> list[tuple[tuple[str, str], str, int]]:
    """Draw the curves; returns ``(setting, legend label, points)`` of each line drawn."""
    matplotlib.use("Agg")  # headless; chosen before pyplot loads, so pyplot is imported here
    import matplotlib.pyplot as plt

    groups = sorted({r.group for r in runs if r.rewards})
    drawn: list[tuple[tuple[str, str], str, int]] = []
    if not groups:
        return drawn
    cols = min(2, len(groups))
    rows = math.ceil(len(groups) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(6 * cols, 4 * rows), squeeze=False)
    algos = _algos(runs)
    # one colour per algorithm in every panel
    colors = {algo: plt.get_cmap("tab10")(i % 10) for i, algo in enumerate(algos)}
    for ax, group in zip(axes.flat, groups):
        # runs shorter than the window are smoothed less, so that they still draw a curve
        shortest = min(len(r.rewards) for r in runs if r.group == group and r.rewards)
        w = min(window, max(1, shortest // 5))
        for algo in algos:
            curves = [moving_average(r.rewards, w) for r in runs if r.group == group and r.algo == algo and r.rewards]
            if not curves:
                continue
            length = min(len(c) for c in curves)
            stack = np.stack([c[:length] for c in curves])
            mean, std = stack.mean(0), stack.std(0)
            x = np.arange(length) + w
            label = f"{algo} ({len(curves)} seed{'s' if len(curves) > 1 else ''})"
            ax.plot(x, mean, label=label, color=colors[algo], marker="o" if length == 1 else None)
            drawn.append((group, label, length))
            ax.fill_between(x, mean - std, mean + std, alpha=0.2, color=colors[algo])
        ax.set_title(f"{group[0].upper()} with r_{group[1]}")
        ax.set_xlabel("training episode")
        ax.set_ylabel(f"episode reward ({w}-episode mean)" + (f", window cut from {window}" if w < window else ""))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, title=CURVE_LEGEND, title_fontsize=7)
    for ax in list(axes.flat)[len(groups):]:
        ax.set_visible(False)
    fig.tight_layout()
    fig.savefig(out / "learning_curves.png", dpi=120)
    fig.savefig(out / "learning_curves.pdf")
    plt.close(fig)
    return drawn


def _reached(summaries: list[dict], level: str) -> str:
    """Mean ± std wall time to a success rate, over the seeds that reached it (k/n)."""
    times = [s["time_to_success_s"][level] for s in summaries if level in s.get("time_to_success_s", {})]
    return f"{_fmt(times)} ({len(times)}/{len(summaries)})" if times else f"— (0/{len(summaries)})"


def _recorded(summaries: list[dict], key: str) -> str:
    """Mean ± std of a summary field over the runs that recorded it (k/n when some did not: runs
    finished before the field existed, or resumed from such a checkpoint)."""
    values = [s[key] for s in summaries if s.get(key) is not None]
    return _fmt(values) + (f" ({len(values)}/{len(summaries)})" if values and len(values) < len(summaries) else "")


def evaluation(finished: list[Run], out: Path) -> str:
    """``evaluation.md`` of the runs with a final test evaluation."""
    lines = ["| scenario | algo | seeds | success rate | collision rate | eval reward | last actor: success "
             "| wall time (s) | CPU time (s) | peak memory (MB) | reached 90 % (s) | reached 95 % (s) |",
             "|" + "---|" * 12]
    for group in sorted({r.group for r in finished}):
        for algo in _algos(finished):
            summaries = [r.summary for r in finished if r.group == group and r.algo == algo]
            if summaries:
                chosen = [s["eval"] for s in summaries]
                lines.append(
                    f"| {_setting(group)} | {algo} | {len(chosen)} | "
                    f"{_fmt_stats([c['success_rate'] for c in chosen])} | "
                    f"{_fmt([c['collision_rate'] for c in chosen])} | {_fmt([c['episode_reward'] for c in chosen])} | "
                    f"{_fmt([s.get('eval_last', s['eval'])['success_rate'] for s in summaries])} | "
                    f"{_fmt([s['wall_time_s'] for s in summaries])} | {_recorded(summaries, 'cpu_time_s')} | "
                    f"{_recorded(summaries, 'peak_memory_mb')} | "
                    f"{_reached(summaries, '0.90')} | {_reached(summaries, '0.95')} |"
                )
    text = "\n".join(lines) + "\n"
    (out / "evaluation.md").write_text(text)
    return text


def test_metric_tables(finished: list[Run]) -> str:
    """Test success and collision rates laid out like Table 1 (settings × algorithms)."""
    algos = _algos(finished)
    groups = sorted({r.group for r in finished})
    return "\n".join(
        _matrix(title, algos, [
            (_setting(group), [_fmt_stats([r.summary["eval"][key] for r in finished
                                           if r.group == group and r.algo == algo])
                               for algo in algos])
            for group in groups
        ])
        for key, title in (("success_rate", "test success"), ("collision_rate", "test collisions"))
    )


def report(root: Path, out: Path | None = None, last: int = 100, window: int = 100) -> str:
    if not root.exists():
        raise FileNotFoundError(f"run folder {str(root)!r} does not exist")
    if not root.is_dir():
        raise NotADirectoryError(f"{str(root)!r} is not a directory; allowed: a folder holding code-train runs")
    skipped: list[str] = []
    runs = find_runs(root, skipped)
    if not runs:
        raise ValueError(f"no runs under {str(root)!r}: "
                         "expected folders with config.yaml and tensorboard/ or csv/ (written by code-train)")
    out = out or root / "report"
    out.mkdir(parents=True, exist_ok=True)
    empty = [r for r in runs if not r.rewards]
    unfinished = [r for r in runs if r.summary is None]
    used = [r for r in runs if r.rewards]
    notes = [f"runs used: {len(used)} of {len(runs)} under {root}"]
    if unfinished:
        notes.append("unfinished (no summary.json; their logged episodes are used): "
                     + ", ".join(f"{r.path.relative_to(root)} ({len(r.rewards)} episodes)" for r in unfinished))
    if empty:
        notes.append("without any logged episode (left out): "
                     + ", ".join(str(r.path.relative_to(root)) for r in empty))
    if skipped:
        notes.append("unreadable (left out): " + "; ".join(skipped))
    if not has_rliable():
        notes.append(STATS_MISSING)
    else:
        notes.append("IQM [95 % CI]: interquartile mean across seeds, stratified bootstrap (rliable, 2000 resamples)")
    for line in pooled_config_differences(used):
        print(f"code-report: warning: {line}", file=sys.stderr)
        notes.append(f"warning: {line}")
    text = "## Table 1\n\n" + table1(used, last, out)
    beside = paper_comparison(used, last, out)
    if beside:
        text += "\n## Beside the paper's Table 1\n\n" + beside
    learning_curves(used, window, out)
    finished = [r for r in used if r.summary and r.summary.get("eval")]
    if finished:
        text += "\n## Evaluation\n\n" + evaluation(finished, out)
        (out / "test_metrics.md").write_text(test_metric_tables(finished))
    text += "\n" + "\n".join(f"- {n}" for n in notes) + "\n"
    (out / "report.md").write_text(text)
    return text


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="code-report", description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path, help="folder holding code-train runs (a sweep or runs/)")
    parser.add_argument("--out", type=Path, default=None, help="output folder (default RUN_DIR/report)")
    parser.add_argument("--last", type=int, default=100, help="training episodes per run in Table 1 (default 100)")
    parser.add_argument("--window", type=int, default=100, help="moving-average window of the curves (default 100)")
    args = parser.parse_args(argv)
    for name in ("last", "window"):
        if getattr(args, name) < 1:
            parser.error(f"--{name}={getattr(args, name)} is invalid; allowed: an integer >= 1")
    try:
        text = report(args.run_dir, args.out, args.last, args.window)
    except (OSError, ValueError) as err:
        print(f"code-report: error: {err}", file=sys.stderr)
        sys.exit(2)
    print(text)
    print(f"written to {args.out or args.run_dir / 'report'}")


if __name__ == "__main__":
    main()
