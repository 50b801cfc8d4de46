"""Torso height and one joint's angle from `hobble evaluate --full-state` runs (physics.csv, not
committed: 1.4 MB per two 20 s episodes), after the first 2 s.

    python3 results/walking/torso_height.py 14 /tmp/knee7-h20 /tmp/knee7-h300 > results/walking/knee7/torso-height.md

The first argument is the joint's qpos column: 7 + motor index (14 = hr_knee, motor 7). Each run is
labelled by the height term of the reward its summary.json records.
"""
import csv, json, statistics, sys

column, folders = f"qpos{sys.argv[1]}", sys.argv[2:]
print("| reward's height term | damage | torso z mean m | p10 | p90 | joint mean rad | min | max |")
print("|---|---|---|---|---|---|---|---|")
for folder in folders:
    reward = json.load(open(f"{folder}/summary.json"))["spec"]["reward"]
    label = f"{reward['height_target']} m at {reward['height_cost']:g}"
    rows = [r for r in csv.DictReader(open(f"{folder}/physics.csv")) if float(r["t"]) >= 2.0]
    for damage in dict.fromkeys(r["damage"] for r in rows):
        z = sorted(float(r["qpos2"]) for r in rows if r["damage"] == damage)
        q = [float(r[column]) for r in rows if r["damage"] == damage]
        print(
            f"| {label} | {damage} | {statistics.mean(z):.3f} | {z[len(z) // 10]:.3f} | "
            f"{z[9 * len(z) // 10]:.3f} | {statistics.mean(q):.2f} | {min(q):.2f} | {max(q):.2f} |"
        )
