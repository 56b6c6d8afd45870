"""The choice of the tuning search (``code-train -m +experiment=tuning_search``), by its fixed rule.

Each algorithm ran once at each point of the learning-rate grid (``conf/lr/``). A run's score is
its mean validation success over its last ``--last`` validations (``eval/success_rate``), a point's
the mean over its seeds; a point
replaces the shared tuning's only when its score is higher by more than ``--margin``, and then
the best such point wins (the rule written in ``conf/experiment/tuning_search.yaml`` before the
runs). Prints one row per algorithm: every point's score and the chosen point.

    python bench/tuning_choice.py runs/tuning_search [--json docs/figures/tuning_search.json]
        [--write-tuning conf] [--per-seed]

``--write-tuning CONF`` writes the choice as a tuning: ``CONF/tuning/searched.yaml`` and, for each
algorithm whose choice is not the shared point, ``CONF/tuning_keys/searched_<algo>.yaml`` with its
two learning rates (``code-train tuning=searched`` then trains every algorithm at its chosen point).
"""
from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

from code_torchrl.report import Run, find_runs, read_run_scalars

SHARED = (5e-4, 1e-3)  # conf/tuning/shared.yaml's learning rates: the search's centre


def point_of(run: Run) -> tuple[float, float]:
    """(actor_lr, critic_lr) of a run, from its saved config."""
    return float(run.config["algo"]["actor_lr"]), float(run.config["algo"]["critic_lr"])


def score(run: Run, last: int) -> float | None:
    """Mean validation success over the run's last ``last`` validations (None before it has them)."""
    rates = read_run_scalars(run.path, "eval/success_rate")
    return statistics.fmean(rates[-last:]) if len(rates) >= last else None


def choose(scores: dict[tuple[float, float], float], margin: float) -> tuple[float, float]:
    """The rule: the shared point unless another scores more than ``margin`` above it, then the best."""
    if SHARED not in scores:
        raise ValueError(f"no finished run at the shared learning rates {SHARED}; the rule needs it")
    best = max(scores, key=lambda p: (scores[p], p == SHARED))
    return best if scores[best] > scores[SHARED] + margin else SHARED


def write_tuning(conf: Path, choices: dict[str, tuple[float, float]], sweep: Path) -> list[Path]:
    """``tuning=searched``: the group file, and the keys of every algorithm the search moved off the shared point.

    The choice is written whole: an algorithm the search keeps at the shared point loses the keys an
    earlier choice wrote for it (otherwise they would still apply)."""
    written = [conf / "tuning" / "searched.yaml"]
    written[0].parent.mkdir(parents=True, exist_ok=True)
    written[0].write_text(
        "# @package _global_\n"
        "# The learning rates chosen by the tuning search (conf/experiment/tuning_search.yaml, the rule there),\n"
        f"# written by bench/tuning_choice.py from {sweep.as_posix()}: conf/tuning_keys/searched_<algo>.yaml for the\n"
        "# algorithms it moved off the shared point; every other algorithm keeps the shared tuning.\n")
    (conf / "tuning_keys").mkdir(parents=True, exist_ok=True)
    for name, (actor_lr, critic_lr) in sorted(choices.items()):
        path = conf / "tuning_keys" / f"searched_{name}.yaml"
        if (actor_lr, critic_lr) == SHARED:
            path.unlink(missing_ok=True)
            continue
        path.write_text(f"# tuning=searched for algo={name} (bench/tuning_choice.py)\n"
                        f"actor_lr: {actor_lr:g}\ncritic_lr: {critic_lr:g}\n")
        written.append(path)
    return written


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("sweep", type=Path, help="the search's sweep folder")
    parser.add_argument("--last", type=int, default=3, help="validations averaged per run (default 3)")
    parser.add_argument("--margin", type=float, default=0.05, help="how much a point must beat the shared one by")
    parser.add_argument("--json", type=Path, help="every score and the choices")
    parser.add_argument("--write-tuning", type=Path, metavar="CONF",
                        help="write the choice as tuning=searched under CONF")
    parser.add_argument("--per-seed", action="store_true",
                        help="also print every point's per-seed scores and their standard deviation")
    args = parser.parse_args(argv)
    if not args.sweep.is_dir():
        parser.error(f"sweep={str(args.sweep)!r} is not a folder; allowed: the tuning search's sweep folder")
    runs = [run for run in find_runs(args.sweep) if run.summary is not None]
    per_seed: dict[str, dict[tuple[float, float], list[float]]] = {}
    for run in sorted(runs, key=lambda r: int(r.config.get("seed", 0))):
        value = score(run, args.last)
        if value is not None:
            per_seed.setdefault(run.algo, {}).setdefault(point_of(run), []).append(value)
    # a point run with several seeds scores their mean
    table = {algo: {p: statistics.fmean(v) for p, v in scores.items()} for algo, scores in per_seed.items()}
    if not table:
        parser.error(f"sweep={str(args.sweep)!r} holds no finished run with {args.last} validations")
    points = sorted({p for scores in table.values() for p in scores})
    print("| algorithm | " + " | ".join(f"{a:g} / {c:g}" for a, c in points) + " | chosen (actor / critic lr) |")
    print("|---|" + "---:|" * len(points) + "---|")
    choices = {}
    names = {run.algo: run.config["algo"]["name"] for run in runs}  # "code[dpg]" -> "code"
    for algo in sorted(table):
        scores = table[algo]
        try:
            chosen = choose(scores, args.margin)
        except ValueError as err:
            chosen = None
            note = str(err)
        cells = [f"{scores[p]:.2f}" if p in scores else "—" for p in points]
        label = note if chosen is None else f"{chosen[0]:g} / {chosen[1]:g}" + (" (shared)" if chosen == SHARED else "")
        print(f"| {algo} | " + " | ".join(cells) + f" | {label} |")
        choices[algo] = chosen
    if args.per_seed:
        print("\n| algorithm | " + " | ".join(f"{a:g} / {c:g}: per seed (sd)" for a, c in points) + " |")
        print("|---|" + "---|" * len(points))
        for algo in sorted(per_seed):
            cells = []
            for p in points:
                values = per_seed[algo].get(p, [])
                spread = f" ({statistics.stdev(values):.2f})" if len(values) > 1 else ""
                cells.append(", ".join(f"{v:.2f}" for v in values) + spread if values else "—")
            print(f"| {algo} | " + " | ".join(cells) + " |")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({
            "last": args.last, "margin": args.margin,
            "scores": {a: {f"{p[0]:g}/{p[1]:g}": s for p, s in table[a].items()} for a in table},
            "chosen": {a: None if c is None else {"actor_lr": c[0], "critic_lr": c[1]} for a, c in choices.items()},
        }, indent=1) + "\n")
    if args.write_tuning:
        missing = sorted(a for a, c in choices.items() if c is None)
        if missing:
            parser.error(f"--write-tuning needs a choice for every algorithm; "
                         f"{', '.join(missing)} has no run at the shared point")
        for path in write_tuning(args.write_tuning, {names[a]: c for a, c in choices.items()}, args.sweep):
            print(f"wrote {path}")


if __name__ == "__main__":
    main()
