"""E2Coop on the authors' own test (3 UAVs on a circle, one intruder at 0–10 m per step).

    python bench/e2coop_authors.py                                  # authors' and project variants, 5 seeds
    python bench/e2coop_authors.py --variants authors --speeds 0 5 --seeds 2 --particles 50 --iterations 20
    python bench/e2coop_authors.py --uav-steps env                  # every UAV at one speed (the env's own rule)
    python bench/e2coop_authors.py --no-formation --uav-steps env --uav-speed 10    # the task's episode rule and speed

The scenario is ``code_torchrl.envs.presets`` (geometry of ``runmeE2Coop.m``, episodes ending
when the formation is restored unless ``--no-formation``; each UAV's step as the authors'
script sets it unless ``--uav-steps env``). For every speed and planner
seed one run; per run: energy (total turning Σ|Δheading| over the 3 UAVs, rad; also up to
the step when every UAV has passed the intruder, and the turning of the planned arcs
themselves, as the authors' UAVs fly them), minimum
UAV–intruder and UAV–UAV distance (the env's swept distances), collision, heading sign
reversals (sign changes between successive turns larger than ``--turn-eps`` rad, summed
over the UAVs; also with turns over 1° and over 5° only) and planning time per avoiding UAV
(policy-call wall time / UAVs that ran the PSO in it, over calls with any). Runs are grouped
v = 0–4 and v = 5–10, next to the numbers of the authors' MATLAB code (GNU Octave
7.3, 3 runs per speed; 1.2–1.4 s per avoiding UAV; docs/results/e2coop.md) and of one run per speed of their
script under Octave (``bench/e2coop_octave_phases.py``; docs/results/e2coop.md).

A variant is ``authors`` or ``project`` optionally followed by ``:key=value,...`` planner
options, e.g. ``project:collision_weight=0`` or ``authors:pso=adaptive``.
"""
from __future__ import annotations

import argparse
import inspect
import json
import math
import os
import statistics
import sys
import time
from pathlib import Path

import torch
from torchrl.envs.utils import step_mdp

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from code_torchrl.envs.physics import wrap_angle  # noqa: E402
from code_torchrl.envs.presets import E2CoopAuthorsEpisode  # noqa: E402
from code_torchrl.evaluate import cpu_model  # noqa: E402
from code_torchrl.planners import E2CoopPolicy  # noqa: E402
from code_torchrl.planners.e2coop import VARIANTS  # noqa: E402

AUTHORS_REFERENCE = {  # the authors' code under GNU Octave 7.3, 3 runs per speed
    "5–10": {"energy": "10.8 ± 1.3", "u2o": "17.9 (min 13.95)", "u2u": "32.2 (min 31.1)", "collisions": "0 / 18",
             "reversals": "4–5", "planning_ms": "1200–1400"},
    "0–4": {"energy": "7.5 ± 0.4", "u2o": "17.9 (min 16.75)", "u2u": "31.8", "collisions": "0 / 15",
            "reversals": "5 (v = 0)", "planning_ms": "1200–1400"},
}
# the authors' script under GNU Octave, 1 run per speed, by bench/e2coop_octave_phases.py (docs/results/e2coop.md)
AUTHORS_OCTAVE = {
    "5–10": {"energy": "10.9 ± 1.3", "phases": "9.4 / 1.5", "u2o": "17.9 (min 14.11)", "u2o_ends": "18.4 (min 14.12)",
             "reversals": "4–9 (mean 5.5; 4–7; 4–6)", "over_6": "1 / 6", "reversals_phases": "5.5, 9"},
    "0–4": {"energy": "7.5 ± 0.3", "phases": "6.4 / 1.0", "u2o": "18.4 (min 17.20)", "u2o_ends": "18.5 (min 17.27)",
            "reversals": "5–11 (mean 7.2; 5–7; 4–5)", "over_6": "2 / 5", "reversals_phases": "7.2, 11"},
}
GROUPS = {"0–4": range(0, 5), "5–10": range(5, 11)}


def parse_variant(spec: str) -> tuple[str, dict]:
    """``name[:key=value,...]`` → (variant, planner kwargs); one clear error line on bad input."""
    name, _, rest = spec.partition(":")
    if name not in VARIANTS:
        raise SystemExit(f"e2coop_authors: variant {name!r} is invalid; "
                         f"allowed: {' | '.join(VARIANTS)}[:key=value,...]")
    kwargs: dict = {}
    for item in filter(None, rest.split(",")):
        key, eq, value = item.partition("=")
        if not eq:
            raise SystemExit(f"e2coop_authors: option {item!r} of {spec!r} is invalid; allowed: key=value")
        allowed = [k for k in inspect.signature(E2CoopPolicy).parameters
                   if k not in ("variant", "particles", "iterations", "seed")]
        if key not in allowed:
            raise SystemExit(f"e2coop_authors: option {key!r} of {spec!r} is invalid; allowed: {' | '.join(allowed)}")
        try:
            kwargs[key] = float(value)
        except ValueError:
            kwargs[key] = value
    try:
        E2CoopPolicy(name, **kwargs)
    except (ValueError, TypeError) as err:
        raise SystemExit(f"e2coop_authors: {spec!r}: {err}") from None
    return name, kwargs


def sign_reversals(turns: torch.Tensor, eps: float) -> int:
    """Sign changes between successive turns with |turn| > eps, summed over UAVs; ``turns`` [T, n]."""
    total = 0
    for col in turns.t():
        signs = torch.sign(col[col.abs() > eps])
        total += int((signs[1:] != signs[:-1]).sum())
    return total


@torch.no_grad()
def run(speed: float, seed: int, variant: str, kwargs: dict, args) -> dict:
    """One run of the authors' test; its metrics."""
    centre = None if args.centre_step < 0 else args.centre_step
    ep = E2CoopAuthorsEpisode.make(speed, formation=args.formation, uav_speed=args.uav_speed, max_steps=args.max_steps,
                                   centre_step=centre, steps=args.uav_steps)
    env = ep.env
    td = ep.reset()
    kwargs = {"centre_step": ep.centre_step, **kwargs}  # the planner's field trail follows the episode's centre
    planner = E2CoopPolicy(variant, particles=args.particles, iterations=args.iterations, seed=seed, **kwargs).bind(env)
    turns, per_uav_s = [], []
    # the turning of the planned arcs themselves, as the authors' UAVs fly them: at a planned
    # step the kink to the arc's initial heading plus |κ| ΔS, otherwise the env's turn
    tangent = env.uav_heading[0].clone()
    arc_energy = torch.zeros(env.n_uavs)
    step = env.uav_speed * env.dt
    ends_u2o = float((env.uav_pos - env.obs_pos).norm(dim=-1).min())  # at step ends, as the authors' code measures
    energy_at_pass = None  # the env's energy when every UAV has passed the intruder
    steps_at_pass = None  # policy calls made until then
    for _ in range(env.max_steps):
        ep.before_step()
        if energy_at_pass is None and bool(ep.passed().all()):
            energy_at_pass = env.metric["energy"][0].clone()
            steps_at_pass = len(turns)
        active = ~env.arrived[0]
        t0 = time.perf_counter()
        td = planner(td)
        dt = time.perf_counter() - t0
        if planner.last_planned:
            per_uav_s.append(dt / planner.last_planned)
        turn = td.get(("agents", "action"))[0, :, 0].clamp(-1, 1) * env.max_turn * active
        turns.append(turn)
        new_tangent = wrap_angle(env.uav_heading[0] + turn)
        kink = wrap_angle(new_tangent - tangent).abs()
        if planner.last_arcs is not None:
            _, i, omega, kappa = planner.last_arcs
            kink[i] = wrap_angle(omega - tangent[i]).abs() + kappa.abs() * step
            new_tangent[i] = wrap_angle(omega + kappa * step)
        arc_energy += kink * active
        tangent = new_tangent
        td = env.step(td)
        ends_u2o = min(ends_u2o, float(((env.uav_pos - env.obs_pos).norm(dim=-1)[0] + 1e9 * env.arrived[0]).min()))
        done = bool(td.get(("next", "done")).any())
        metrics = td.get(("next", "metrics"))
        if done:
            break
        td = step_mdp(td)
    turns_t = torch.stack(turns)
    n_pass = steps_at_pass if steps_at_pass is not None else len(turns)
    out_of_arena = (not bool(metrics["success"][0]) and not bool(metrics["collision"][0])
                    and int(metrics["steps"][0]) < env.max_steps)
    return {
        "speed": speed, "seed": seed,
        "energy": float(metrics["energy"][0].sum()), "arc_energy": float(arc_energy.sum()),
        "u2o": float(metrics["min_dist_u2o"][0]), "u2o_ends": ends_u2o, "u2u": float(metrics["min_dist_u2u"][0]),
        "collision": bool(metrics["collision"][0]), "success": bool(metrics["success"][0]),
        "left_arena": out_of_arena, "steps": int(metrics["steps"][0]),
        "reversals": sign_reversals(turns_t, args.turn_eps),
        "reversals_1deg": sign_reversals(turns_t, math.radians(1.0)),
        "reversals_5deg": sign_reversals(turns_t, math.radians(5.0)),
        "energy_avoidance": (float(energy_at_pass.sum()) if energy_at_pass is not None
                             else float(metrics["energy"][0].sum())),
        # the same split of the reversals: until every UAV has passed the intruder / on the way back
        "reversals_avoidance": sign_reversals(turns_t[:n_pass], args.turn_eps), "steps_avoidance": n_pass,
        "turns_deg": [[round(math.degrees(float(u)), 2) for u in row] for row in turns_t],
        "planning_s": per_uav_s,
    }


def summarise(rows: list[dict]) -> dict:
    energy = [r["energy"] for r in rows]
    plan = [s for r in rows for s in r["planning_s"]]
    rev = [r["reversals"] for r in rows]
    rev1 = [r["reversals_1deg"] for r in rows]
    rev5 = [r["reversals_5deg"] for r in rows]
    return {
        "runs": len(rows), "energy_mean": statistics.fmean(energy), "energy_std": statistics.pstdev(energy),
        "arc_energy_mean": statistics.fmean(r["arc_energy"] for r in rows),
        "arc_energy_std": statistics.pstdev([r["arc_energy"] for r in rows]),
        "u2o_mean": statistics.fmean(r["u2o"] for r in rows), "u2o_min": min(r["u2o"] for r in rows),
        "u2o_ends_mean": statistics.fmean(r["u2o_ends"] for r in rows),
        "u2o_ends_min": min(r["u2o_ends"] for r in rows),
        "u2u_mean": statistics.fmean(r["u2u"] for r in rows), "u2u_min": min(r["u2u"] for r in rows),
        "collisions": sum(r["collision"] for r in rows), "left_arena": sum(r["left_arena"] for r in rows),
        "success": sum(r["success"] for r in rows), "reversals_min": min(rev), "reversals_max": max(rev),
        "reversals_mean": statistics.fmean(rev), "reversals_1deg_min": min(rev1), "reversals_1deg_max": max(rev1),
        "reversals_5deg_min": min(rev5), "reversals_5deg_max": max(rev5), "reversals_over_6": sum(x > 6 for x in rev),
        "energy_avoidance_mean": statistics.fmean(r["energy_avoidance"] for r in rows),
        "energy_return_mean": statistics.fmean(r["energy"] - r["energy_avoidance"] for r in rows),
        "reversals_avoidance_mean": statistics.fmean(r["reversals_avoidance"] for r in rows),
        "reversals_avoidance_max": max(r["reversals_avoidance"] for r in rows),
        "planning_ms_p50": 1e3 * statistics.median(plan) if plan else None,
        "planning_ms_mean": 1e3 * statistics.fmean(plan) if plan else None,
    }


def table(results: dict[str, dict[str, dict]]) -> str:
    lines = ["| v | planner | energy (rad, 3 UAVs) | until all passed the intruder / return "
             "| of the planned arcs (rad) | min UAV–intruder (m) | at step ends (m) | min UAV–UAV (m) "
             "| collisions | left the arena "
             "| heading sign reversals per run (turns > 1°; > 5°) | runs with more than 6 "
             "| of them until all passed (mean, max) | planning per avoiding UAV (ms, p50 / mean) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for group in GROUPS:
        ref = AUTHORS_REFERENCE[group]
        lines.append(f"| {group} | *authors' code (Octave)* | {ref['energy']} | | | | {ref['u2o']} | {ref['u2u']} | "
                     f"{ref['collisions']} | | {ref['reversals']} | | | {ref['planning_ms']} |")
        octave = AUTHORS_OCTAVE[group]
        lines.append(f"| {group} | *authors' code, Octave, 1 run per speed* | "
                     f"{octave['energy']} | {octave['phases']} | | "
                     f"{octave['u2o']} | {octave['u2o_ends']} | | | | {octave['reversals']} | {octave['over_6']} | "
                     f"{octave['reversals_phases']} | |")
        for label, groups in results.items():
            s = groups.get(group)
            if s is None:
                continue
            plan = "—" if s["planning_ms_p50"] is None else f"{s['planning_ms_p50']:.1f} / {s['planning_ms_mean']:.1f}"
            lines.append(
                f"| {group} | {label} | {s['energy_mean']:.1f} ± {s['energy_std']:.1f} | "
                f"{s['energy_avoidance_mean']:.1f} / {s['energy_return_mean']:.1f} | "
                f"{s['arc_energy_mean']:.1f} ± {s['arc_energy_std']:.1f} | "
                f"{s['u2o_mean']:.1f} (min {s['u2o_min']:.2f}) | "
                f"{s['u2o_ends_mean']:.1f} (min {s['u2o_ends_min']:.2f}) | "
                f"{s['u2u_mean']:.1f} (min {s['u2u_min']:.2f}) | {s['collisions']} / {s['runs']} | {s['left_arena']} | "
                f"{s['reversals_min']}–{s['reversals_max']} (mean {s['reversals_mean']:.1f}; "
                f"{s['reversals_1deg_min']}–{s['reversals_1deg_max']}; "
                f"{s['reversals_5deg_min']}–{s['reversals_5deg_max']}) | "
                f"{s['reversals_over_6']} / {s['runs']} | "
                f"{s['reversals_avoidance_mean']:.1f}, {s['reversals_avoidance_max']} | {plan} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--variants", nargs="+", default=["authors", "project"])
    ap.add_argument("--speeds", nargs="+", type=float, default=[float(v) for v in range(11)])
    ap.add_argument("--seeds", type=int, default=5, help="planner seeds 0 … seeds-1 per speed")
    ap.add_argument("--particles", type=int, default=200)
    ap.add_argument("--iterations", type=int, default=100)
    ap.add_argument("--uav-speed", type=float, default=None, help="default: the authors' step length max(v, 5)")
    ap.add_argument("--uav-steps", choices=("authors", "env"), default="authors",
                    help="authors (default): each UAV's step as the authors' script sets it (max(v, 5) while avoiding, "
                         "5 m otherwise, none within 5 m of its slot); env: every UAV flies the env's one speed")
    ap.add_argument("--centre-step", type=float, default=-1.0,
                    help="the virtual centre's move per step after the first, in the episode and the planner's field "
                         "(the authors' script: 5 m); -1 (default): 5 m with --uav-steps authors, "
                         "the UAV step with env")
    ap.add_argument("--no-formation", dest="formation", action="store_false",
                    help="the task's episode rule instead of the authors' formation restoration")
    ap.add_argument("--max-steps", type=int, default=80)
    ap.add_argument("--turn-eps", type=float, default=1e-3, help="turns at or below this (rad) do not count as a sign")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", type=Path, default=None, help="write every run and the summaries here")
    args = ap.parse_args(argv)
    if args.centre_step < 0 and args.centre_step != -1:
        raise SystemExit(f"e2coop_authors: centre_step={args.centre_step} is invalid; "
                         "allowed: -1 (the UAV step) or a number >= 0")
    if args.seeds < 1 or args.particles < 2 or args.iterations < 0 or args.threads < 1 or args.max_steps < 1:
        raise SystemExit(f"e2coop_authors: seeds={args.seeds} (>= 1), particles={args.particles} (>= 2), "
                         f"iterations={args.iterations} (>= 0), threads={args.threads} (>= 1), "
                         f"max_steps={args.max_steps} (>= 1)")
    if args.uav_steps == "authors" and not args.formation:
        raise SystemExit("e2coop_authors: --uav-steps authors needs the formation rule; "
                         "allowed with --no-formation: --uav-steps env")
    bad = [v for v in args.speeds if v < 0]
    if bad:
        raise SystemExit(f"e2coop_authors: speeds {bad} are invalid; allowed: numbers >= 0 (metres per step)")
    variants = [(spec, *parse_variant(spec)) for spec in args.variants]
    torch.set_num_threads(args.threads)
    all_rows: dict[str, list[dict]] = {}
    results: dict[str, dict[str, dict]] = {}
    for spec, name, kwargs in variants:
        rows = [run(v, seed, name, kwargs, args) for v in args.speeds for seed in range(args.seeds)]
        all_rows[spec] = rows
        results[spec] = {g: summarise([r for r in rows if int(r["speed"]) in rng])
                         for g, rng in GROUPS.items() if any(int(r["speed"]) in rng for r in rows)}
        print(f"{spec}: {len(rows)} runs done", file=sys.stderr, flush=True)
    md = table(results)
    machine = (f"{cpu_model()}, {os.cpu_count()} logical CPUs (load average {os.getloadavg()[0]:.1f} at the end), "
               f"no GPU used, torch {torch.__version__}, {args.threads} thread(s)")
    print(md + f"\nMachine: {machine}. "
          f"Command: python bench/e2coop_authors.py {' '.join(argv if argv is not None else sys.argv[1:])}")
    payload = {"machine": machine, "args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
               "summary": results, "runs": all_rows, "authors_reference": AUTHORS_REFERENCE,
               "authors_octave": AUTHORS_OCTAVE}
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(payload, indent=1))
    return payload


if __name__ == "__main__":
    main()
