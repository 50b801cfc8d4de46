"""Detection after a mid-episode fault, per case over seeds, from a `hobble evaluate
--damage-source estimated --fault-after A,B` folder.

    python3 results/identify/faults.py results/identify/faults > results/identify/faults.md
"""
import json, statistics, sys

episodes = [e for e in json.load(open(f"{sys.argv[1]}/summary.json"))["episodes"] if e.get("identification")]
cases = {}
for e in episodes:
    cases.setdefault(e["damage"], []).append(e["identification"])
print("| damage | trials | exact within 1 s | right motors within 1 s | exact delay s, median (max) | false alarms before the fault | exact share after the fault |")
print("|---|---|---|---|---|---|---|")
for dmg, ids in cases.items():
    n = len(ids)
    exact = [i["correct_after_s"] for i in ids if i["correct_after_s"] is not None]
    motors = [i["motors_correct_after_s"] for i in ids if i["motors_correct_after_s"] is not None]
    within = lambda ts: sum(t <= 1.0 for t in ts)
    delay = f"{statistics.median(exact):.2f} ({max(exact):.2f})" if exact else "never"
    print(f"| {dmg} | {n} | {within(exact)}/{n} | {within(motors)}/{n} | {delay} | {sum(i['false_alarms'] for i in ids)} | "
          f"{statistics.mean(i['correct_share'] for i in ids):.2f} |")
