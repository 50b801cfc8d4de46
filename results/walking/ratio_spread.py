"""The paper's ratio with its spread, from a `hobble evaluate` folder's summary.json (issue 12).

    python3 results/walking/ratio_spread.py results/walking-shipped-speed/every-case \
        > results/walking-shipped-speed/ratio-spread.md

The ratio is targets.py's: the unseen single dead motors' mean distance (the episode's total along
+x, summed over its segments) over the training damages' (the healthy robot included, as the
paper's table; and without it). Its spread comes from the episodes: every case's episodes are
resampled with replacement, independently per case (the cases' episode seeds are not paired),
and the ratio recomputed, 10,000 times from a fixed seed. Printed: the point estimate, the
bootstrap's 95% percentile interval and the share of resamples at or above the 87.5% target.
Standard library only.
"""
import json
import random
import sys

RESAMPLES = 10_000
TARGET = 0.875


def main(folder: str) -> None:
    summary = json.load(open(f"{folder}/summary.json"))
    by_case = {}
    for e in summary["episodes"]:
        if e["controller"] != "mpc":
            continue
        by_case.setdefault((e["split"], e["damage"]), []).append(e["distance_total_m"])

    def single_dead(damage: str) -> bool:
        return "," not in damage and "locked" not in damage

    unseen = [d for (split, dmg), d in by_case.items() if split == "test_single" and single_dead(dmg)]
    train = [d for (split, dmg), d in by_case.items() if split == "train" and single_dead(dmg)]
    train_damaged = [d for (split, dmg), d in by_case.items()
                     if split == "train" and single_dead(dmg) and dmg != "none"]
    if not unseen or not train_damaged:
        sys.exit(f"{folder}: the ratio needs unseen single dead motors and training damages")

    def ratio(unseen_cases, train_cases) -> float:
        mean = lambda cases: sum(sum(c) / len(c) for c in cases) / len(cases)
        return mean(unseen_cases) / mean(train_cases)

    rng = random.Random(0)
    resample = lambda cases: [[rng.choice(c) for _ in c] for c in cases]
    episodes = sum(len(c) for c in unseen + train)
    print(f"The paper's ratio from {folder}/summary.json: {len(unseen)} unseen single dead motors, "
          f"{len(train)} training damages ({episodes} episodes); bootstrap over each case's episodes, "
          f"{RESAMPLES:,} resamples, seed 0.\n")
    print("| training damages | ratio | 95% interval | resamples ≥ 87.5% |")
    print("|---|---|---|---|")
    for name, cases in (("with the healthy robot (the paper's)", train),
                        ("without the healthy robot", train_damaged)):
        draws = sorted(ratio(resample(unseen), resample(cases)) for _ in range(RESAMPLES))
        low, high = draws[int(0.025 * RESAMPLES)], draws[int(0.975 * RESAMPLES) - 1]
        above = sum(r >= TARGET for r in draws) / RESAMPLES
        print(f"| {name} | {100 * ratio(unseen, cases):.1f}% | {100 * low:.1f}-{100 * high:.1f}% "
              f"| {100 * above:.0f}% |")


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    main(sys.argv[1])
