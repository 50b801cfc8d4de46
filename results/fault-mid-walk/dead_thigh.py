"""Where the dead hl_hip's thigh hangs, from `hobble evaluate --full-state`'s physics.csv.

    python3 results/fault-mid-walk/dead_thigh.py RUN_DIR [RUN_DIR ...]

A dead motor gives no torque, so its thigh swings where gravity and the ground put it. While the
robot walks on, the dead hl_hip hangs forward of the stand pose (0.67-1.31 rad in dead-thigh); in
the stalls it rests on one of its joint limits (-0.7 or 1.9 rad, assets/quadruped.xml) and the
robot goes nowhere. Per episode this prints, from the fault on: the first time the thigh sat within
`PINNED_RAD` of a limit for a whole `WINDOW_S` window, the share of such windows, and the speed
over the pinned and over the free windows. It writes RUN_DIR/dead_thigh.csv, one row per window.
"""
import csv
import collections
import os
import sys

HIP_QPOS = "qpos11"  # hl_hip: the free joint's 7 values, then the hinges in motor order
HEALTH = "health4"
LIMITS = (-0.7, 1.9)
PINNED_RAD = 0.1
WINDOW_S = 1.0


def windows(points):
    """(start, mean hip angle, forward speed, mean torso height) per WINDOW_S after the fault."""
    damaged = [p for p in points if float(p[HEALTH]) == 0.0]
    if not damaged:
        return []
    t0, out = float(damaged[0]["t"]), []
    start = t0
    while True:
        seg = [p for p in damaged if start <= float(p["t"]) < start + WINDOW_S]
        if len(seg) < 2:
            return out
        mean = lambda key: sum(float(p[key]) for p in seg) / len(seg)
        dt = float(seg[-1]["t"]) - float(seg[0]["t"])
        speed = (float(seg[-1]["qpos0"]) - float(seg[0]["qpos0"])) / dt
        out.append((start - t0, mean(HIP_QPOS), speed, mean("qpos2")))
        start += WINDOW_S


def pinned(angle):
    return min(abs(angle - limit) for limit in LIMITS) < PINNED_RAD


for run in sys.argv[1:]:
    episodes = collections.defaultdict(list)
    with open(os.path.join(run, "physics.csv")) as f:
        for row in csv.DictReader(f):
            episodes[(row["damage"], row["seed"])].append(row)
    rows = []
    print(f"{run}: seed, first pinned s after the fault, pinned share, m/s pinned, m/s free")
    for (damage, seed), points in episodes.items():
        ws = windows(points)
        for w in ws:
            rows.append([damage, seed, f"{w[0]:.1f}", f"{w[1]:.3f}", f"{w[2]:.3f}", f"{w[3]:.3f}", int(pinned(w[1]))])
        hit = [w for w in ws if pinned(w[1])]
        free = [w for w in ws if not pinned(w[1])]
        speed = lambda group: sum(w[2] for w in group) / len(group) if group else float("nan")
        first = f"{hit[0][0]:.0f}" if hit else "-"
        print(f"  {seed}: {first}, {len(hit)}/{len(ws)}, {speed(hit):+.2f}, {speed(free):+.2f}")
    with open(os.path.join(run, "dead_thigh.csv"), "w", newline="") as f:
        out = csv.writer(f)
        out.writerow(["damage", "seed", "s_after_fault", "hip_rad", "speed_m_s", "height_m", "pinned"])
        out.writerows(rows)
