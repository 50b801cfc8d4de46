#!/usr/bin/env python3
"""Paired differences of plan-quality.csv: each state planned by both presets at each scale.

    python3 results/icem/plan-quality/paired.py results/icem/plan-quality/plan-quality.csv

Prints, per scale, the mean over states of B - A's expected return (B: walking-icem, A: walking)
with its standard error and the share of states on which B is ahead; then, per preset, the mean
expected return per scale pooled over the cases, and the smallest B scale whose mean reaches A's
at each A scale (rows needed for equal quality).
"""
import csv
import math
import sys
from collections import defaultdict

A, B = "walking", "walking-icem"


def main(path):
    value = {}
    rows = {}
    for r in csv.DictReader(open(path)):
        key = (r["damage"], int(r["state"]), float(r["scale"]))
        value[(r["preset"],) + key] = float(r["expected_return"])
        rows[(r["preset"], float(r["scale"]))] = int(r["rows_per_plan"])
    scales = sorted({k[3] for k in value})
    states = sorted({k[1:3] for k in value})
    print(f"| scale | rows/plan {A} / {B} | {B} - {A}, mean ± se over states | states where {B} is ahead |")
    print("|---|---|---|---|")
    for s in scales:
        d = [value[(B,) + st + (s,)] - value[(A,) + st + (s,)] for st in states
             if (A,) + st + (s,) in value and (B,) + st + (s,) in value]
        m = sum(d) / len(d)
        se = math.sqrt(sum((x - m) ** 2 for x in d) / (len(d) - 1) / len(d))
        ahead = sum(x > 0 for x in d) / len(d)
        print(f"| {s:g} | {rows[(A, s)]} / {rows[(B, s)]} | {m:+.2f} ± {se:.2f} | {100 * ahead:.0f}% of {len(d)} |")
    means = defaultdict(dict)
    for preset in (A, B):
        for s in scales:
            v = [value[(preset,) + st + (s,)] for st in states if (preset,) + st + (s,) in value]
            means[preset][s] = sum(v) / len(v)
    print()
    for preset in (A, B):
        print(f"{preset}: " + ", ".join(f"x{s:g} {means[preset][s]:.2f}" for s in scales))
    for s in scales:
        reach = [t for t in scales if means[B][t] >= means[A][s]]
        need = f"x{reach[0]:g} ({rows[(B, reach[0])]} rows)" if reach else "none of the scales"
        print(f"{A} x{s:g} ({rows[(A, s)]} rows, {means[A][s]:.2f}) is reached by {B} at {need}")


if __name__ == "__main__":
    main(sys.argv[1])
