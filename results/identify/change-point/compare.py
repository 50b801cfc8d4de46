"""The estimator's rules side by side on the same episodes (same cases, seeds and fault times):
one row per `hobble evaluate --damage-source estimated --fault-after A,B` folder.

    python3 results/identify/change-point/compare.py LABEL=DIR [LABEL=DIR ...]

Singles and pairs are counted apart; "exact" is the estimated vector equal to the truth (dead
read as 0, weak as its factor), "motors" the right set of broken motors at any level.
"""
import json, statistics, sys


def episodes(folder):
    return [e for e in json.load(open(f"{folder}/summary.json"))["episodes"] if e.get("identification")]


def within(ids, key, limit):
    return sum(1 for i in ids if i[key] is not None and i[key] <= limit)


print("| estimator | singles: exact within 1 s | of them unseen (test_single) / training | singles: right motors within 1 s | pairs: exact within 2 s "
      "| exact share after the fault | changes after the fault, median (max) | false alarms before the fault "
      "| falls | m before the first fall, summed |")
print("|---|---|---|---|---|---|---|---|---|---|")
for arg in sys.argv[1:]:
    label, folder = arg.split("=", 1)
    eps = episodes(folder)
    ids = [e["identification"] for e in eps]
    singles = [e["identification"] for e in eps if "," not in e["damage"]]
    pairs = [e["identification"] for e in eps if "," in e["damage"]]
    split = lambda name: [e["identification"] for e in eps if "," not in e["damage"] and e["split"] == name]
    unseen, training = split("test_single"), split("train")
    changes = [i["changes"] for i in ids]
    pct = lambda k, n: f"{k}/{n} ({100 * k / n:.0f}%)" if n else "-"
    print(f"| {label} | {pct(within(singles, 'correct_after_s', 1.0), len(singles))} "
          f"| {within(unseen, 'correct_after_s', 1.0)}/{len(unseen)} / {within(training, 'correct_after_s', 1.0)}/{len(training)} "
          f"| {pct(within(singles, 'motors_correct_after_s', 1.0), len(singles))} "
          f"| {pct(within(pairs, 'correct_after_s', 2.0), len(pairs))} "
          f"| {statistics.mean(i['correct_share'] for i in ids):.2f} "
          f"| {statistics.median(changes):g} ({max(changes)}) | {sum(i['false_alarms'] for i in ids)} "
          f"| {sum(e['falls'] for e in eps)} | {sum(e['distance_before_first_fall_m'] for e in eps):.1f} |")
