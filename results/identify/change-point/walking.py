"""Walking when the planner is told the estimate against the truth, case by case over the same
episodes (same cases, seeds and fault times): two `hobble evaluate` folders.

    python3 results/identify/change-point/walking.py ESTIMATED_DIR TRUE_DIR
"""
import json, sys


def load(folder):
    return {(e["damage"], e["seed"]): e for e in json.load(open(f"{folder}/summary.json"))["episodes"]}


estimated, truth = load(sys.argv[1]), load(sys.argv[2])
assert estimated.keys() == truth.keys(), "not the same episodes"
cases = list(dict.fromkeys(damage for damage, _ in estimated))
summed = lambda eps: (sum(e["falls"] for e in eps), sum(e["distance_before_first_fall_m"] for e in eps),
                      sum(e["distance_total_m"] for e in eps))
print("| damage | episodes | estimate: falls, m before the first fall, m in all | true vector: falls, m before the first fall, m in all |")
print("|---|---|---|---|")
totals = {"e": [], "t": []}
for case in cases:
    keys = [k for k in estimated if k[0] == case]
    e, t = [estimated[k] for k in keys], [truth[k] for k in keys]
    totals["e"] += e
    totals["t"] += t
    (fe, be, ae), (ft, bt, at) = summed(e), summed(t)
    print(f"| {case} | {len(keys)} | {fe}, {be:.1f}, {ae:.1f} | {ft}, {bt:.1f}, {at:.1f} |")
(fe, be, ae), (ft, bt, at) = summed(totals["e"]), summed(totals["t"])
print(f"| **all** | {len(totals['e'])} | {fe}, {be:.1f}, {ae:.1f} | {ft}, {bt:.1f}, {at:.1f} |")
print(f"\nwith the estimate: {100 * be / bt:.1f}% of the true vector's distance before the first fall, "
      f"{100 * ae / at:.1f}% of its distance in all")
