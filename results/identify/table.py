"""Damage identification (issue 14, core) beside planning with the true vector, per case.

    python3 results/identify/table.py results/identify/estimated results/identify/true > results/identify/table.md
"""
import json, sys

est = {e["damage"]: e for e in json.load(open(f"{sys.argv[1]}/summary.json"))["episodes"] if e["controller"] == "mpc"}
tru = {e["damage"]: e for e in json.load(open(f"{sys.argv[2]}/summary.json"))["episodes"] if e["controller"] == "mpc"}
split = {"none": "train", "1:dead": "train", "2:dead": "train", "4:dead": "train", "7:dead": "train"}
print("| damage | model saw it | named exactly after s | right motors after s | share of steps right (exact / motors) | final estimate | changes | estimated: falls, m before 1st fall | true vector: falls, m before 1st fall |")
print("|---|---|---|---|---|---|---|---|---|")
fmt = lambda v: "never" if v is None else f"{v:.2f}"
for dmg, e in est.items():
    i = e["identification"]; t = tru.get(dmg)
    seen = "yes" if dmg in split else ("dead, never weak" if dmg == "2:weak=0.3" else "no")
    truth = f"{t['falls']}, {t['distance_before_first_fall_m']:.1f}" if t else "-"
    print(f"| {dmg} | {seen} | {fmt(i['correct_after_s'])} | {fmt(i['motors_correct_after_s'])} | "
          f"{i['correct_share']:.2f} / {i['motors_correct_share']:.2f} | {i['final_estimate']} | {i['changes']} | "
          f"{e['falls']}, {e['distance_before_first_fall_m']:.1f} | {truth} |")
