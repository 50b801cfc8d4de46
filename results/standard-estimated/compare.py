"""proposed-estimated (results/standard-estimated) against proposed (results/standard-plain), per
seed both finished: distance along +x and falls over the last two iterations' all-case
evaluation, by split, and the iteration at which the two runs' models first differ.

    python3 results/standard-estimated/compare.py
"""
import csv, os
A = "results/standard-plain/proposed"
B = "results/standard-estimated/proposed-estimated"
def rows(d, s):
    p = f"{d}/seed-{s}/metrics.csv"
    return list(csv.DictReader(open(p))) if os.path.exists(p) else []
print("| seed | split | proposed (true vector): m summed, falls | proposed-estimated: m summed, falls | models first differ at iteration |")
print("|---|---|---|---|---|")
tot = {}
for s in range(5):
    a, b = rows(A, s), rows(B, s)
    if not b or max(int(r["iteration"]) for r in b) < 5:
        continue
    differ = next((x["iteration"] for x, y in zip(a, b) if x["model_validation_nll"] != y["model_validation_nll"]), "never")
    for split in ["train", "test_single", "test_pair"]:
        pick = lambda rs: [r for r in rs if r["iteration"] in ("4", "5") and r["split"] == split]
        da = sum(float(r["distance_x"]) for r in pick(a)); fa = sum(int(r["falls"]) for r in pick(a))
        db = sum(float(r["distance_x"]) for r in pick(b)); fb = sum(int(r["falls"]) for r in pick(b))
        t = tot.setdefault(split, [0, 0, 0, 0]); t[0] += da; t[1] += fa; t[2] += db; t[3] += fb
        print(f"| {s} | {split} | {da:.2f}, {fa} | {db:.2f}, {fb} | {differ} |")
for split, (da, fa, db, fb) in tot.items():
    print(f"| all | {split} | {da:.2f}, {fa} | {db:.2f}, {fb} | |")
