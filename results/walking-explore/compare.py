"""Two `hobble evaluate` folders of the same spec, case by case on the seeds both ran.

    python3 results/walking-explore/compare.py results/walking-12k results/walking-height-20 > results/walking-explore/compare.md
"""
import json, statistics, sys

def load(d):
    eps = [e for e in json.load(open(f"{d}/summary.json"))["episodes"] if e["controller"] == "mpc"]
    return {(e["damage"], e["seed"]): e for e in eps}

a, b = load(sys.argv[1]), load(sys.argv[2])
seeds = sorted({s for (_, s) in b} & {s for (_, s) in a})
cases = []
for (dmg, _) in b:
    if dmg not in cases:
        cases.append(dmg)

def cell(eps):
    m = lambda k: statistics.mean(e["metrics"][k] if "metrics" in e else e[k] for e in eps)
    drift = statistics.mean(abs(e["metrics"]["heading_drift_deg_per_min"] if "metrics" in e else e["heading_drift_deg_per_min"]) for e in eps)
    return f"{m('falls_per_minute'):.1f} | {m('distance_before_first_fall_m'):.1f} | {m('mean_speed_m_s'):.2f} | {drift:.0f}"

print(f"Seeds {seeds}, 60 s each; per model: falls/min, m before the first fall, speed m/s, |heading drift| deg/min (means).\n")
print(f"| damage | {sys.argv[1]}: falls/min | m | m/s | °/min | {sys.argv[2]}: falls/min | m | m/s | °/min |")
print("|---|---|---|---|---|---|---|---|---|")
for dmg in cases:
    ea = [a[(dmg, s)] for s in seeds if (dmg, s) in a]
    eb = [b[(dmg, s)] for s in seeds if (dmg, s) in b]
    print(f"| {dmg} | {cell(ea)} | {cell(eb)} |")
