"""The issue-12 targets, case by case, from a `hobble evaluate` folder's summary.json.

    python3 results/walking/targets.py results/walking > results/walking/targets.md
    python3 results/walking/targets.py results/walking results/walking-dead-knee/heading-5

With several folders, a later folder's cases replace the earlier ones' of the same controller and
damage (cases rerun under another spec), in the first folder's order. `--only "0:dead;1:dead"`
before a folder takes only those damages from it (a folder that also holds a probe of another
case).

Per case (mean over seeds unless said): episodes without a fall; falls per minute (mean, worst
seed); distance along +x before the first fall (mean ± sd); mean speed (all segments); |heading
drift| of the first upright stretch per minute (mean, worst seed); the trot's distance and speed on
the same case and seeds; and whether the issue's targets are met:
- healthy: no fall in any seed, speed >= 0.35 m/s, |heading drift| <= 15 deg in every seed;
- single dead or locked motor: falls/min <= 1, speed >= 0.15 m/s, drift <= 30 deg/min (means
  over seeds), and farther before the first fall than the trot;
- pairs: speed >= 0.08 m/s and falls/min <= 2.
Then the paper's ratio: unseen single dead motors' mean distance (summed over the episode's
segments) over the training damages'.
"""
import json, sys

cases = {}
args, only = sys.argv[1:], None
while args:
    if args[0] == "--only":
        only, args = set(args[1].split(";")), args[2:]
        continue
    folder, args = args[0], args[1:]
    d = json.load(open(f"{folder}/summary.json"))
    cases.update({(c["controller"], c["damage"]): c for c in d["cases"] if only is None or c["damage"] in only})
    only = None
print("| damage | split | mpc: no-fall eps | falls/min mean (max) | dist. before 1st fall m | speed m/s "
      "| \\|heading drift\\| °/min mean (max) | trot: dist. before 1st fall m | trot speed m/s | targets met |")
print("|---|---|---|---|---|---|---|---|---|---|")
for (controller, damage), c in cases.items():
    if controller != "mpc":
        continue
    g = cases.get(("gait", damage))
    n_faults = 0 if damage == "none" else damage.count(",") + 1
    fpm, dist, v, hd = c["falls_per_minute"], c["distance_before_first_fall_m"], c["mean_speed_m_s"], c["abs_heading_drift_deg_per_min"]
    if damage == "none":
        ok = c["episodes_without_fall"] == c["episodes"] and v["mean"] >= 0.35 and hd["max"] <= 15
        rule = "no fall, ≥0.35 m/s, drift ≤15°"
    elif n_faults == 1:
        ok = fpm["mean"] <= 1 and v["mean"] >= 0.15 and hd["mean"] <= 30 and g is not None and dist["mean"] > g["distance_before_first_fall_m"]["mean"]
        rule = "≤1 fall/min, ≥0.15 m/s, ≤30°/min, beats trot"
    else:
        ok = v["mean"] >= 0.08 and fpm["mean"] <= 2
        rule = "≥0.08 m/s, ≤2 falls/min"
    trot = f"{g['distance_before_first_fall_m']['mean']:.1f} | {g['mean_speed_m_s']['mean']:.2f}" if g else "- | -"
    print(f"| {damage} | {c['split']} | {c['episodes_without_fall']}/{c['episodes']} | {fpm['mean']:.1f} ({fpm['max']:.0f}) "
          f"| {dist['mean']:.1f} ± {dist['sd']:.1f} | {v['mean']:.2f} ± {v['sd']:.2f} | {hd['mean']:.0f} (max {hd['max']:.0f}) "
          f"| {trot} | {'**yes**' if ok else 'no'} ({rule}) |")

def mean_distance(split, single_dead_only=True):
    rows = [c for (ctl, dmg), c in cases.items() if ctl == "mpc" and c["split"] == split
            and (not single_dead_only or ("," not in dmg and "locked" not in dmg))]
    return (sum(c["distance_total_m"]["mean"] for c in rows) / len(rows) if rows else None), len(rows)

unseen, _ = mean_distance("test_single")
train, _ = mean_distance("train")
train_rows = [c for (ctl, dmg), c in cases.items() if ctl == "mpc" and c["split"] == "train" and dmg != "none"]
print()
if unseen is None or not train_rows:
    # A subset of the cases (a probe): the ratio needs unseen single dead motors and training damages.
    print("the paper's ratio: not computed (these cases lack unseen single dead motors or training damages)")
    sys.exit(0)
train_damaged = sum(c["distance_total_m"]["mean"] for c in train_rows) / len(train_rows)
print(f"unseen single dead motors' mean distance {unseen:.2f} m vs training damages' {train:.2f} m: "
      f"{100 * unseen / train:.0f}% (target ≥ 87.5%)")
print(f"(training damages without the healthy robot: {train_damaged:.2f} m, ratio {100 * unseen / train_damaged:.0f}%)")
