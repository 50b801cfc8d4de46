"""Merges `hobble evaluate` folders of the same spec run on different seeds into one folder.

    python3 results/merge_evaluations.py OUT IN1 IN2 ...
    python3 results/merge_evaluations.py --cases OUT IN1 IN2 ...   # inputs of other damage cases too
    target/release/hobble report OUT      # recomputes the statistics and table.md from the episodes

With `--cases` the inputs may also differ in their damage cases (`damage`, `splits`), which the
merged spec lists in their first appearance's order. An episode's random seed depends on its case's
index in the list it was run with, so such a folder is not one `hobble evaluate` run: say how each
input was made.

Episodes keep their order: case by case (as in the spec's list), seed by seed. paths.csv comes from
the first input (the first seed's paths, as `hobble evaluate` writes them). The spec's `seeds`
becomes the union.
"""
import csv
import json
import os
import shutil
import sys

args = sys.argv[1:]
union_cases = args[:1] == ["--cases"]
if union_cases:
    args = args[1:]
out, inputs = args[0], args[1:]
summaries = [json.load(open(os.path.join(d, "summary.json"))) for d in inputs]
merged = summaries[0]
# A key newer than some input's binary is absent there; it counts as equal when the newer spec
# holds it off (false, empty or unset), as every new spec key defaults to.
keys = set().union(*(s["spec"] for s in summaries)) - {"seeds"}
if union_cases:
    keys -= {"damage", "splits"}
optional = {k for k in keys if any(k not in s["spec"] for s in summaries)}
if any(s["spec"].get(k) not in (None, False, [], {}) for s in summaries for k in optional):
    sys.exit("merge_evaluations: a spec key missing from some input is set in another")
specs = [{k: v for k, v in s["spec"].items() if k in keys - optional} for s in summaries]
if any(spec != specs[0] for spec in specs) or any(s["model"] != merged["model"] for s in summaries):
    sys.exit("merge_evaluations: the inputs differ in more than their seeds")
order = {}
for s in summaries:
    for e in s["episodes"]:
        order.setdefault((e["controller"], e["damage"]), len(order))
episodes = [e for s in summaries for e in s["episodes"]]
episodes.sort(key=lambda e: (order[(e["controller"], e["damage"])], e["seed"]))
merged["episodes"] = episodes
merged["spec"]["seeds"] = sorted({seed for s in summaries for seed in s["spec"]["seeds"]})
if union_cases:
    merged["spec"]["damage"] = list(dict.fromkeys(d for s in summaries for d in s["spec"].get("damage", [])))
os.makedirs(out, exist_ok=True)
rows = []
for d in inputs:
    with open(os.path.join(d, "episodes.csv")) as f:
        reader = csv.DictReader(f)
        fields = reader.fieldnames
        rows.extend(reader)
rows.sort(key=lambda r: (order[(r["controller"], r["damage"])], int(r["seed"])))
with open(os.path.join(out, "episodes.csv"), "w", newline="") as f:
    writer = csv.DictWriter(f, fieldnames=fields)
    writer.writeheader()
    writer.writerows(rows)
json.dump(merged, open(os.path.join(out, "summary.json"), "w"), indent=2)
for name in ["paths.csv", "paths.png"]:
    if os.path.isfile(os.path.join(inputs[0], name)):
        shutil.copy(os.path.join(inputs[0], name), os.path.join(out, name))
print(f"{out}: {len(episodes)} episodes from {len(inputs)} folders")
