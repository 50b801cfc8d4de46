"""Two `hobble evaluate` folders side by side, case by case, on the seeds both ran (the mpc rows).

    python3 results/walking-angvel/compare.py results/walking results/walking-angvel > results/walking-angvel/compare.md

Per case: falls per minute, distance along +x before the first fall, mean speed (all segments)
and |heading drift| per minute of the first upright stretch, each the mean over the common seeds
(sd where more than one), for A (first folder) and B (second).
"""
import csv, statistics, sys


def rows(folder):
    with open(f"{folder}/episodes.csv") as f:
        return [r for r in csv.DictReader(f) if r["controller"] == "mpc"]


a_rows, b_rows = rows(sys.argv[1]), rows(sys.argv[2])
seeds = sorted({r["seed"] for r in a_rows} & {r["seed"] for r in b_rows}, key=int)
cases = list(dict.fromkeys(r["damage"] for r in b_rows))


def stat(rs, key, absolute=False):
    values = [abs(float(r[key])) if absolute else float(r[key]) for r in rs]
    if not values:
        return "-"
    mean = statistics.mean(values)
    return f"{mean:.2f}" if len(values) == 1 else f"{mean:.2f} ± {statistics.stdev(values):.2f}"


print(f"A = {sys.argv[1]}, B = {sys.argv[2]}; seeds {', '.join(seeds)}\n")
print("| damage | split | falls/min A | B | dist. before 1st fall m A | B | speed m/s A | B | \\|drift\\| °/min A | B |")
print("|---|---|---|---|---|---|---|---|---|---|")
for case in cases:
    pick = lambda rs: [r for r in rs if r["damage"] == case and r["seed"] in seeds]
    a, b = pick(a_rows), pick(b_rows)
    if not a or not b:
        continue
    cells = [case, b[0]["split"]]
    for key, absolute in [("falls_per_minute", False), ("distance_before_first_fall_m", False),
                          ("mean_speed_m_s", False), ("heading_drift_deg_per_min", True)]:
        cells += [stat(a, key, absolute), stat(b, key, absolute)]
    print("| " + " | ".join(cells) + " |")
