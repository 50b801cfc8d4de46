#!/usr/bin/env python3
"""Whether two `hobble evaluate` folders hold the same episodes: every column of episodes.csv but
the wall time, row by row (controller, damage, seed in the same order).

    python3 results/walking-dead-knee/same_episodes.py A B
    python3 results/walking-dead-knee/same_episodes.py --subset A B   # B's episodes, found in A
"""
import csv
import sys

subset = sys.argv[1] == "--subset"
a, b = (list(csv.DictReader(open(f"{d}/episodes.csv"))) for d in sys.argv[1 + subset:3 + subset])
ignored = {"wall_seconds"}
if subset:
    key = lambda r: (r["controller"], r["damage"], r["seed"])
    in_a = {key(r): r for r in a}
    missing = [key(r) for r in b if key(r) not in in_a]
    if missing:
        sys.exit(f"not in A: {missing}")
    a = [in_a[key(r)] for r in b]
if len(a) != len(b):
    sys.exit(f"{len(a)} episodes against {len(b)}")
differ = 0
for ra, rb in zip(a, b):
    keys = (set(ra) & set(rb)) - ignored
    diff = {k: (ra[k], rb[k]) for k in sorted(keys) if ra[k] != rb[k]}
    if diff:
        differ += 1
        print(ra["controller"], ra["damage"], ra["seed"], diff)
columns = len((set(a[0]) & set(b[0])) - ignored) if a else 0
print(f"{len(a)} episodes, {columns} columns compared (all but {', '.join(sorted(ignored))}): "
      f"{len(a) - differ} identical, {differ} differ")
sys.exit(1 if differ else 0)
