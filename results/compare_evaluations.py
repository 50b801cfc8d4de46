#!/usr/bin/env python3
"""Two recipes' `hobble evaluate` folders side by side, case by case, seed by seed.

    python3 results/compare_evaluations.py --a NAME DIR [DIR ...] --b NAME DIR [DIR ...]

Each DIR is an evaluation folder (its summary.json); the episodes of one side's folders are
pooled (a case run alone in several folders, or a case missing from the first folder). Per case
(the planner's episodes only, in the order side A first names them): falls per minute (mean,
worst seed), distance along the heading before the first fall (mean ± sd) and mean speed of
each side, and on how many of the seeds both ran side A went farther before its first fall.
Episodes of the same seed and case are the same episode seed in both (`hobble evaluate` seeds
each case's episodes from its seed alone when a case is run by itself), so the count is paired.
"""
import argparse
import json
import statistics
import sys


def episodes(dirs):
    out, order = {}, []
    for d in dirs:
        with open(f"{d}/summary.json") as f:
            summary = json.load(f)
        for e in summary["episodes"]:
            if e["controller"] != "mpc":
                continue
            if e["damage"] not in out:
                out[e["damage"]] = {}
                order.append(e["damage"])
            out[e["damage"]][e["seed"]] = e
    return out, order


def describe(values):
    mean = statistics.fmean(values)
    sd = statistics.stdev(values) if len(values) > 1 else 0.0
    return mean, sd


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--a", nargs="+", required=True, metavar=("NAME", "DIR"))
    parser.add_argument("--b", nargs="+", required=True, metavar=("NAME", "DIR"))
    args = parser.parse_args()
    if len(args.a) < 2 or len(args.b) < 2:
        sys.exit("each side needs a name and at least one folder")
    (name_a, *dirs_a), (name_b, *dirs_b) = args.a, args.b
    a, order = episodes(dirs_a)
    b, _ = episodes(dirs_b)
    print(f"| damage | {name_a}: falls/min mean (max) | m before 1st fall | speed m/s "
          f"| {name_b}: falls/min mean (max) | m before 1st fall | speed m/s "
          f"| {name_a} farther on seeds |")
    print("|---|---|---|---|---|---|---|---|")
    for damage in order:
        cells = []
        for side in (a, b):
            eps = list(side.get(damage, {}).values())
            if not eps:
                cells.append("- | - | -")
                continue
            fpm = [e["falls_per_minute"] for e in eps]
            dist = describe([e["distance_before_first_fall_m"] for e in eps])
            speed = describe([e["mean_speed_m_s"] for e in eps])
            cells.append(f"{statistics.fmean(fpm):.1f} ({max(fpm):.0f}) | {dist[0]:.1f} ± {dist[1]:.1f} "
                         f"| {speed[0]:.2f} ± {speed[1]:.2f}")
        both = sorted(set(a.get(damage, {})) & set(b.get(damage, {})))
        farther = sum(a[damage][s]["distance_before_first_fall_m"] > b[damage][s]["distance_before_first_fall_m"]
                      for s in both)
        print(f"| {damage} | {cells[0]} | {cells[1]} | {farther} of {len(both)} |")


if __name__ == "__main__":
    main()
