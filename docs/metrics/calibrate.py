"""Which reading of the paper's J, A, V and JR reproduces its Random-8-12-8 rows?

Reads `trainer rollout` CSVs of untrained policies (one per seed and distribution) and
prints, for every reading tried, the mean over seeds next to the paper's values:

    forehand (Table II): J 1.5, A 1.0, V 0.9, JR 6.1
    full     (Table III): J 0.7, A 0.5, V 0.8, JR 8.6

Usage: python3 docs/metrics/calibrate.py DIR   (DIR holds rSEED_forehand.csv, rSEED_full.csv;
docs/TRAINER.md, "The paper's metrics", gives the commands that make them).
"""
import csv
import glob
import itertools
import math
import os
import sys
from collections import defaultdict

DT = 0.01
JOINTS = ["axis_x", "axis_y", "j1", "j2", "j3", "j4", "j5", "j6"]
PAPER = {"forehand": (1.5, 1.0, 0.9, 6.1), "full": (0.7, 0.5, 0.8, 8.6)}


def episodes(path):
    current, rows = None, []
    with open(path) as f:
        for row in csv.DictReader(f):
            if row["episode"] != current and rows:
                yield rows
                rows = []
            current = row["episode"]
            rows.append(row)
    if rows:
        yield rows


def series(rows, prefix, joints):
    return [[float(r[f"{prefix}_{j}"]) for j in joints] for r in rows]


def diff(x, scale):
    return [[(b - a) / scale for a, b in zip(p, q)] for p, q in zip(x, x[1:])]


def aggregate(x, how):
    if not x:
        return None
    if how == "step_max":  # per step max over joints, mean over steps
        return sum(max(abs(v) for v in row) for row in x) / len(x)
    if how == "mean_abs":  # mean over steps and joints
        return sum(sum(abs(v) for v in row) for row in x) / (len(x) * len(x[0]))
    if how == "joint_max_mean":  # per joint max over steps, mean over joints
        n = len(x[0])
        return sum(max(abs(row[j]) for row in x) for j in range(n)) / n
    if how == "episode_max":  # max over steps and joints
        return max(max(abs(v) for v in row) for row in x)
    raise ValueError(how)


def readings(path):
    """{reading name: (J, A, V, JR)} for one CSV."""
    out = defaultdict(lambda: [[], [], [], None])
    eps = list(episodes(path))
    for joint_set_name, joints in (("all8", JOINTS), ("arm6", JOINTS[2:])):
        lows = {j: math.inf for j in joints}
        highs = {j: -math.inf for j in joints}
        per_episode_range = []
        for rows in eps:
            q = series(rows, "q", joints)
            for i, j in enumerate(joints):
                lo = min(p[i] for p in q)
                hi = max(p[i] for p in q)
                lows[j] = min(lows[j], lo)
                highs[j] = max(highs[j], hi)
            per_episode_range.append(
                sum(max(p[i] for p in q) - min(p[i] for p in q) for i in range(len(joints)))
            )
            sources = {
                "v_real": series(rows, "v", joints),
                "v_cmd": series(rows, "cmd", joints),
                "v_pos": diff(q, DT),
            }
            for (source, v), (units, (sa, sj)), how in itertools.product(
                sources.items(),
                {"si": (DT, DT), "per_step": (1.0, 1.0), "a_si_j_step": (DT, 1.0)}.items(),
                ("step_max", "mean_abs", "joint_max_mean", "episode_max"),
            ):
                a = diff(v, sa)
                j = diff(a, sj)
                key = (joint_set_name, source, units, how)
                values = out[key]
                for slot, x in ((0, j), (1, a), (2, v)):
                    value = aggregate(x, how)
                    if value is not None:
                        values[slot].append(value)
        union = sum(highs[j] - lows[j] for j in joints)
        mean_range = sum(per_episode_range) / len(per_episode_range)
        for key in list(out):
            if key[0] == joint_set_name:
                out[key][3] = (union, mean_range)
    result = {}
    for key, (js, as_, vs, jr) in out.items():
        mean = lambda xs: sum(xs) / len(xs)
        result[key] = (mean(js), mean(as_), mean(vs), jr)
    return result


def main(folder):
    table = {}
    for dist in ("forehand", "full"):
        per_seed = [readings(p) for p in sorted(glob.glob(os.path.join(folder, f"r*_{dist}.csv")))]
        keys = per_seed[0].keys()
        table[dist] = {
            key: tuple(
                sum(r[key][i] for r in per_seed) / len(per_seed) for i in range(3)
            )
            + (
                sum(r[key][3][0] for r in per_seed) / len(per_seed),
                sum(r[key][3][1] for r in per_seed) / len(per_seed),
            )
            for key in keys
        }
        print(f"{dist}: {len(per_seed)} seeds")
    # Score: mean absolute log ratio to the paper over J, A, V of both tables.
    scored = []
    for key in table["forehand"]:
        error = 0.0
        for dist in ("forehand", "full"):
            ours = table[dist][key]
            for i in range(3):
                error += abs(math.log(max(ours[i], 1e-9) / PAPER[dist][i]))
        scored.append((error / 6, key))
    scored.sort()
    print("reading (joints, velocity source, units, aggregation) | forehand J A V | full J A V | score")
    for error, key in scored:
        f, u = table["forehand"][key], table["full"][key]
        print(
            f"{'/'.join(key):45s} | {f[0]:8.2f} {f[1]:7.2f} {f[2]:5.2f} | {u[0]:8.2f} {u[1]:7.2f} {u[2]:5.2f} | {error:.2f}"
        )
    print("JR (joints, union over episodes | per-episode mean): forehand, full; paper 6.1, 8.6")
    for joints in ("all8", "arm6"):
        key = next(k for k in table["forehand"] if k[0] == joints)
        f, u = table["forehand"][key], table["full"][key]
        print(f"{joints}: union {f[3]:.2f}, {u[3]:.2f} | per-episode {f[4]:.2f}, {u[4]:.2f}")


if __name__ == "__main__":
    main(sys.argv[1])
