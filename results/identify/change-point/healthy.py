"""False alarms on a healthy robot: `hobble evaluate --damage none --damage-source estimated`
folders (no fault), every change of the estimate counted.

    python3 results/identify/change-point/healthy.py DIR [DIR ...]

A run stopped before its end has no summary.json: then its log (DIR.log, the per-episode lines
`hobble evaluate` prints as each episode ends) is read instead, every episode in it complete and
`--log-seconds` long (default 120, the length healthy.sh and the change-point runs use).
"""
import json, os, re, sys

args = sys.argv[1:]
log_seconds = 120.0
if "--log-seconds" in args:
    i = args.index("--log-seconds")
    log_seconds = float(args[i + 1])
    del args[i : i + 2]


def field(line, key):
    """The value of `key=value` (or `key="value"`) in a log line."""
    return re.search(rf"\b{key}=\"?([^\" ]+)", line).group(1)


def from_log(path):
    """The episodes of a stopped run, from its log's `episode k/n` and `damage estimate` lines."""
    text = re.sub(r"\x1b\[[0-9;]*m", "", open(path).read())
    episodes = []
    for line in text.splitlines():
        if " episode " in line and "controller=" in line:
            episodes.append({"damage": field(line, "damage"), "seconds": log_seconds, "falls": int(field(line, "falls")),
                             "distance_before_first_fall_m": float(field(line, "distance_before_first_fall_m"))})
        elif "damage estimate" in line and episodes:
            episodes[-1]["identification"] = {"changes": int(field(line, "changes")),
                                              "final_estimate": field(line, "final_estimate"),
                                              "correct_share": float(field(line, "correct_share"))}
    return [e for e in episodes if "identification" in e]


eps = []
for d in args:
    if os.path.exists(f"{d}/summary.json"):
        eps += [e for e in json.load(open(f"{d}/summary.json"))["episodes"] if e.get("identification")]
    else:
        stopped = from_log(f"{d}.log")
        print(f"{d}: stopped, {len(stopped)} complete episodes read from {d}.log")
        eps += stopped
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
