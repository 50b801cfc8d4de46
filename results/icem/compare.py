#!/usr/bin/env python3
"""Two planners' walks, case by case, from two `hobble evaluate` folders (A: e.g. CEM, `walking`;
B: e.g. iCEM, `walking-icem`, or one of its options alone).

    python3 results/icem/compare.py A_DIR B_DIR [A_NAME] [B_NAME] > compare.md

Each row: falls, distance before the first fall (m), mean speed (m/s) and |heading drift| per
minute of the first upright stretch, mean over the seeds both folders hold (the seeds listed);
the last columns say which is farther along +x before its first fall and which falls less.
"""
import csv
import sys
from collections import defaultdict


def load(folder):
    rows = defaultdict(dict)
    with open(f"{folder}/episodes.csv") as f:
        for r in csv.DictReader(f):
            if r["controller"] == "mpc":
                rows[r["damage"]][int(r["seed"])] = r
    return rows


def mean(values):
    return sum(values) / len(values) if values else float("nan")


def main(cem_dir, icem_dir, a_name="A", b_name="B"):
    cem, icem = load(cem_dir), load(icem_dir)
    print(f"| damage | seeds | {a_name}: falls, dist. before 1st fall m, speed m/s, \\|drift\\| °/min | {b_name}: the same | farther | fewer falls |")
    print("|---|---|---|---|---|---|")
    wins = {"farther": [0, 0], "falls": [0, 0, 0]}
    for damage in cem:
        seeds = sorted(set(cem[damage]) & set(icem.get(damage, {})))
        if not seeds:
            continue

        def figures(rows):
            pick = [rows[s] for s in seeds]
            return (
                mean([float(r["falls"]) for r in pick]),
                mean([float(r["distance_before_first_fall_m"]) for r in pick]),
                mean([float(r["mean_speed_m_s"]) for r in pick]),
                mean([abs(float(r["heading_drift_deg_per_min"])) for r in pick]),
            )

        c, i = figures(cem[damage]), figures(icem[damage])
        farther = b_name if i[1] > c[1] else a_name
        wins["farther"][0 if i[1] > c[1] else 1] += 1
        falls = "same" if i[0] == c[0] else (b_name if i[0] < c[0] else a_name)
        wins["falls"][2 if i[0] == c[0] else (0 if i[0] < c[0] else 1)] += 1
        fmt = lambda f: f"{f[0]:.1f}, {f[1]:.1f}, {f[2]:.2f}, {f[3]:.0f}"
        print(f"| {damage} | {','.join(map(str, seeds))} | {fmt(c)} | {fmt(i)} | {farther} | {falls} |")
    print()
    print(f"farther before the first fall: {b_name} in {wins['farther'][0]} cases, {a_name} in {wins['farther'][1]}; "
          f"fewer falls: {b_name} in {wins['falls'][0]}, {a_name} in {wins['falls'][1]}, the same in {wins['falls'][2]}")


if __name__ == "__main__":
    main(*sys.argv[1:5])
