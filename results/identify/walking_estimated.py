"""Walking with the estimated damage against the true vector, case by case on the seeds both ran.

    python3 results/identify/walking_estimated.py results/identify/walking-estimated results/walking-height-20
"""
import json
import sys

est_dir, true_dir = sys.argv[1], sys.argv[2]
est = [e for e in json.load(open(f"{est_dir}/summary.json"))["episodes"] if e["controller"] == "mpc"]
true = {(e["damage"], e["seed"]): e for e in json.load(open(f"{true_dir}/summary.json"))["episodes"] if e["controller"] == "mpc"}
print("| damage | split | named exactly after s | right motors after s | final estimate | changes | estimated: falls, m before 1st fall | true vector: falls, m before 1st fall |")
print("|---|---|---|---|---|---|---|---|")
sums = {"est": 0.0, "true": 0.0}
for e in est:
    t = true[(e["damage"], e["seed"])]
    i = e.get("identification") or {}
    fmt = lambda v: "never" if v is None else f"{v:.2f}"
    print(f"| {e['damage']} | {e['split']} | {fmt(i.get('correct_after_s'))} | {fmt(i.get('motors_correct_after_s'))} | "
          f"{i.get('final_estimate')} | {i.get('changes')} | {e['falls']}, {e['distance_before_first_fall_m']:.1f} | "
          f"{t['falls']}, {t['distance_before_first_fall_m']:.1f} |")
    sums["est"] += e["distance_before_first_fall_m"]
    sums["true"] += t["distance_before_first_fall_m"]
print(f"\nsummed distance before the first fall: estimated {sums['est']:.1f} m, true vector {sums['true']:.1f} m "
      f"({100 * sums['est'] / sums['true']:.0f}%; goal >= 90%)")
