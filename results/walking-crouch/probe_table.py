"""The probes' episodes side by side: one row per damage, one column per evaluation, headed by the
reward keys in which the evaluations differ.

    python3 results/walking-crouch/probe_table.py results/walking-crouch/probe/dead-knees-h{0.34,0.30,0.28,0.26} > results/walking-crouch/probe-dead-knees.md
    python3 results/walking-crouch/probe_table.py results/walking-crouch/probe/locked-knees-pairs-h{0.34,0.28} > results/walking-crouch/probe-locked-knees-pairs.md

Each cell: falls per seed, mean speed along +x (m/s) per seed, |heading drift| (°/min) per seed.
"""
import json, sys

folders = sys.argv[1:]
runs, rewards = [], []
for folder in folders:
    summary = json.load(open(f"{folder}/summary.json"))
    rewards.append(summary["spec"]["reward"])
    eps = [e for e in summary["episodes"] if e["controller"] == "mpc"]
    runs.append((summary["spec"]["seconds"], eps))
differ = [k for k in rewards[0] if any(r.get(k) != rewards[0][k] for r in rewards)]
label = lambda r: ", ".join(f"{k} {r[k]:g}" for k in differ) or "same reward"
seconds = {s for s, _ in runs}
if len(seconds) != 1:
    sys.exit(f"probe_table: episodes of different lengths {sorted(seconds)}")
cases = list(dict.fromkeys(e["damage"] for _, eps in runs for e in eps))
print(f"{seconds.pop():g} s episodes; per cell, seed by seed: falls / speed m/s / |drift| °/min.\n")
print("| damage | " + " | ".join(label(r) for r in rewards) + " |")
print("|---|" + "---|" * len(runs))
for damage in cases:
    cells = []
    for _, eps in runs:
        mine = sorted((e for e in eps if e["damage"] == damage), key=lambda e: e["seed"])
        cells.append(
            " / ".join(
                [
                    ",".join(str(e["falls"]) for e in mine),
                    ",".join(f"{e['mean_speed_m_s']:.2f}" for e in mine),
                    ",".join(f"{abs(e['heading_drift_deg_per_min']):.0f}" for e in mine),
                ]
            )
        )
    print(f"| {damage} | " + " | ".join(cells) + " |")
