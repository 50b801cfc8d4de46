"""The targets' cases under two rewards, paired seed by seed (the same case list and seeds give
each episode the same random seed in both folders).

    python3 results/walking/compare_rewards.py results/walking-heading-10 results/walking > results/walking/compare-heading-10.md

Per case: falls per minute, distance along +x before the first fall, mean speed and |heading
drift| per minute (of the first upright stretch), each as the mean over seeds in A and in B, then
the paired difference B - A of the distance (mean ± sd over seeds, the paired t statistic, and in
how many seeds B went farther).
"""
import json, math, statistics, sys


def load(folder):
    summary = json.load(open(f"{folder}/summary.json"))
    eps = {(e["damage"], e["seed"]): e for e in summary["episodes"] if e["controller"] == "mpc"}
    return eps, summary["spec"]["seconds"]


a_dir, b_dir = sys.argv[1], sys.argv[2]
(a, a_seconds), (b, b_seconds) = load(a_dir), load(b_dir)
if a_seconds != b_seconds:
    sys.exit(f"compare_rewards: episodes of {a_seconds} s and {b_seconds} s do not pair")
seeds = sorted({s for (_, s) in a} & {s for (_, s) in b})
# The cases both folders ran (B's order); the others are named below the table.
cases = list(dict.fromkeys(d for (d, _) in b if any((d, s) in a for s in seeds)))
only_b = sorted({d for (d, _) in b} - set(cases))
print(f"A = {a_dir}, B = {b_dir}; seeds {seeds}, {a_seconds:g} s episodes; means over seeds.\n")
print("| damage | falls/min A | B | m before 1st fall A | B | speed m/s A | B | \\|drift\\| °/min A | B "
      "| distance B - A, m | t | B farther |")
print("|---|---|---|---|---|---|---|---|---|---|---|---|")
for damage in cases:
    pairs = [(a[(damage, s)], b[(damage, s)]) for s in seeds if (damage, s) in a and (damage, s) in b]
    mean = lambda side, key: statistics.mean(p[side][key] for p in pairs)
    drift = lambda side: statistics.mean(abs(p[side]["heading_drift_deg_per_min"]) for p in pairs)
    diffs = [q["distance_before_first_fall_m"] - p["distance_before_first_fall_m"] for p, q in pairs]
    sd = statistics.stdev(diffs) if len(diffs) > 1 else float("nan")
    t = statistics.mean(diffs) / (sd / math.sqrt(len(diffs))) if sd > 0 else float("nan")
    farther = sum(d > 0 for d in diffs)
    print(
        f"| {damage} | {mean(0, 'falls_per_minute'):.1f} | {mean(1, 'falls_per_minute'):.1f} "
        f"| {mean(0, 'distance_before_first_fall_m'):.1f} | {mean(1, 'distance_before_first_fall_m'):.1f} "
        f"| {mean(0, 'mean_speed_m_s'):.2f} | {mean(1, 'mean_speed_m_s'):.2f} "
        f"| {drift(0):.0f} | {drift(1):.0f} "
        f"| {statistics.mean(diffs):+.1f} ± {sd:.1f} | {t:+.2f} | {farther}/{len(diffs)} |"
    )
if only_b:
    print(f"\nNot in A: {', '.join(only_b)}.")
