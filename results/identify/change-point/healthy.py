"""False alarms on a healthy robot: `hobble evaluate --damage none --damage-source estimated`
folders (no fault), every change of the estimate counted.

    python3 results/identify/change-point/healthy.py DIR [DIR ...]
"""
import json, sys

eps = [e for d in sys.argv[1:] for e in json.load(open(f"{d}/summary.json"))["episodes"] if e.get("identification")]
assert all(e["damage"] == "none" for e in eps), "healthy folders only"
seconds = sum(e["seconds"] for e in eps)
changes = [e["identification"]["changes"] for e in eps]
# An alarm is a change away from healthy; each is undone by a change back unless it is the last.
away = sum((c + 1) // 2 for c in changes)
never_healthy = [e for e in eps if e["identification"]["final_estimate"] != "none"]
print(f"episodes {len(eps)}, healthy walking {seconds:.0f} s ({seconds / 3600:.2f} h)")
print(f"estimate changes per episode: {changes}")
print(f"false alarms (changes away from healthy): {away}, {away / (seconds / 3600):.1f} per hour; "
      f"episodes ending on a wrong estimate: {len(never_healthy)}")
print(f"share of steps on healthy: {min(e['identification']['correct_share'] for e in eps):.3f} (worst episode)")
print(f"falls {sum(e['falls'] for e in eps)}, m walked before the first fall: "
      f"{sum(e['distance_before_first_fall_m'] for e in eps):.1f} summed, "
      f"{min(e['distance_before_first_fall_m'] for e in eps):.1f}-{max(e['distance_before_first_fall_m'] for e in eps):.1f} per episode")
