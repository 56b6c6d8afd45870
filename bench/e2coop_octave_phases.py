"""Energy and heading sign reversals of logged runs of the E2Coop authors' script, split at the pass.

    python bench/e2coop_octave_phases.py logs/v0.csv logs/v10.csv

The logs come from a scratch copy of ``runmeE2Coop.m`` (github sunningshore/E2Coop, no
licence: not part of this repository) run under GNU Octave; the edits are listed in
docs/results/e2coop.md ("Per speed, against the authors' script"). ``LOG.csv`` has one row per
step and UAV (``ep,v,t,uav,avoiding,stop,state_after,x,y,plan_s``: step-end position,
the script's pass indicator after the step), ``LOG.csv.traj`` the 100 samples of every
flown arc. Energy as ``bench/e2coop_authors.py`` counts it: Σ|Δheading| of the step-end
chords (start heading 45°, hovering steps skipped), and of the 100-sample arcs; the
phase split is the first step after which every UAV has passed the intruder; reversals
count sign changes between turns larger than 1e-3 rad (also over 1° and over 5° only).
The minimum UAV–intruder distance at the step ends (as the script records it) and swept
(the 100 samples of each arc, flown uniformly over the step, against the intruder moving
from (180, 180) at −135°).
"""

import collections
import csv
import math
import sys
from pathlib import Path


def wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi

def load(path):
    rows = list(csv.DictReader(open(path)))
    traj = list(csv.DictReader(open(path + '.traj')))
    return rows, traj

def analyse(path, eps=1e-3):
    rows, traj = load(path)
    runs = collections.defaultdict(list)
    for r in rows:
        runs[(int(r['ep']), float(r['v']))].append(r)
    tr = collections.defaultdict(list)
    for r in traj:
        tr[(int(r['ep']), float(r['v']), int(r['uav']))].append((int(r['t']), float(r['x']), float(r['y'])))
    out = []
    for (ep, v), rs in runs.items():
        T = max(int(r['t']) for r in rs)
        by_t = collections.defaultdict(dict)
        for r in rs:
            by_t[int(r['t'])][int(r['uav'])] = r
        # first step after which every UAV has passed
        t_pass = next((t for t in range(1, T + 1) if all(float(by_t[t][k]['state_after']) < 0 for k in by_t[t])), T)
        starts = {k + 1: (95 + 20 * math.cos(a), 95 + 20 * math.sin(a))
                  for k, a in enumerate([-math.pi, -math.pi / 3, math.pi / 3])}
        e_total = e_pass = 0.0
        e_arc = e_arc_pass = 0.0
        rev = 0
        rev_pass = 0
        rev1 = 0
        rev5 = 0
        # the intruder from (180, 180) at -135°, v m per step; at step t it is at intruder(t) (0: the start)
        ix, iy = v * math.cos(math.radians(-135)), v * math.sin(math.radians(-135))
        intruder = lambda t: (180 + t * ix, 180 + t * iy)  # noqa: E731
        u2o_ends = min(math.dist((float(r['x']), float(r['y'])), intruder(int(r['t']))) for r in rs)
        per_uav = {}
        for k in (1, 2, 3):
            prev = starts[k]
            head = math.radians(45)
            turns = []
            for t in range(1, T + 1):
                x, y = float(by_t[t][k]['x']), float(by_t[t][k]['y'])
                d = math.hypot(x - prev[0], y - prev[1])
                if d > 1e-6:
                    h = math.atan2(y - prev[1], x - prev[0])
                    turn = wrap(h - head)
                    head = h
                else:
                    turn = 0.0
                turns.append((t, turn))
                prev = (x, y)
            e = sum(abs(u) for _, u in turns)
            ep_ = sum(abs(u) for t, u in turns if t <= t_pass)
            e_total += e
            e_pass += ep_
            def revs(seq, eps):
                s = [math.copysign(1, u) for u in seq if abs(u) > eps]
                return sum(1 for a, b in zip(s, s[1:]) if a != b)
            rev += revs([u for _, u in turns], eps)
            rev_pass += revs([u for t, u in turns if t <= t_pass], eps)
            rev1 += revs([u for _, u in turns], math.radians(1))
            rev5 += revs([u for _, u in turns], math.radians(5))
            # arc turning over the 100-sample trajectory
            pts = [starts[k]] + [(x, y) for _, x, y in sorted(tr[(ep, v, k)], key=lambda p: p[0])]
            tt = [0] + [t for t, _, _ in sorted(tr[(ep, v, k)], key=lambda p: p[0])]
            head = math.radians(45)
            ea = eap = 0.0
            for i in range(1, len(pts)):
                dx, dy = pts[i][0] - pts[i - 1][0], pts[i][1] - pts[i - 1][1]
                if math.hypot(dx, dy) < 1e-6:
                    continue
                h = math.atan2(dy, dx)
                u = abs(wrap(h - head))
                head = h
                ea += u
                if tt[i] <= t_pass:
                    eap += u
            e_arc += ea
            e_arc_pass += eap
            per_uav[k] = [round(math.degrees(u), 1) for _, u in turns]
        avoid_steps = sum(int(r['avoiding']) for r in rs)
        # swept: the 100 samples of each step's arc, flown uniformly over the step, against the moving intruder
        u2o_swept = u2o_ends
        for (ep_k, v_k, _), samples in tr.items():
            if (ep_k, v_k) != (ep, v):
                continue
            by_step = collections.defaultdict(list)
            for t, x, y in samples:
                by_step[t].append((x, y))
            for t, pts in by_step.items():
                for i, p in enumerate(pts):
                    f = i / max(len(pts) - 1, 1)
                    u2o_swept = min(u2o_swept, math.dist(p, intruder(t - 1 + f)))
        out.append(dict(ep=ep, v=v, steps=T, t_pass=t_pass,
                        energy=e_total, energy_pass=e_pass, energy_return=e_total - e_pass,
                        arc_energy=e_arc, arc_energy_pass=e_arc_pass, reversals=rev, reversals_pass=rev_pass,
                        reversals_1deg=rev1, reversals_5deg=rev5, u2o_ends=u2o_ends, u2o_swept=u2o_swept,
                        avoid_uav_steps=avoid_steps, per_uav=per_uav))
    return out

if __name__ == '__main__':
    if len(sys.argv) < 2:
        raise SystemExit('e2coop_octave_phases: no log given; '
                         'allowed: one or more LOG.csv files (each with LOG.csv.traj)')
    for p in sys.argv[1:]:
        if not Path(p).is_file() or not Path(p + '.traj').is_file():
            raise SystemExit(f'e2coop_octave_phases: {p!r} is invalid; '
                             'allowed: a step log LOG.csv next to its LOG.csv.traj')
        for o in analyse(p):
            pu = o.pop('per_uav')
            print(p, {k: (round(v, 2) if isinstance(v, float) else v) for k, v in o.items()})
            for k, s in pu.items():
                print('   uav', k, 'turns (deg):', s)
