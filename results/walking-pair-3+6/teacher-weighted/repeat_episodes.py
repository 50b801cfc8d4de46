#!/usr/bin/env python3
"""Write a replay snapshot that is another with copies of its last N segments appended (results/walking-pair-3+6/teacher-weighted).

The diluted teacher run's replay (runs/walking-model-teacher-1+4) ends with the six teachers' episodes
(ids 2000000-2000005): 3,000 transitions of the oracle walking under 1+4, 3.2% of the 94.4k it holds.
Appending them REPEATS more times weighs the walk up without dropping what the model knew (the
teachers-only fine-tune dropped it all and forgot the rest). The copies get episode ids
3000000 + 10 * copy + i. It rewrites the snapshot with results/replay_snapshot.py (standard library only).

    python3 results/walking-pair-3+6/teacher-weighted/repeat_episodes.py \
        runs/walking-model-teacher-1+4/replay.safetensors runs/teach/teacher-x10/replay.safetensors 6 9
"""
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", ".."))
from replay_snapshot import rewrite  # noqa: E402 (results/replay_snapshot.py)


def main(source: str, target: str, last: int, repeats: int) -> None:
    originals = []

    def choose(ids):
        originals.extend(ids)
        if not 0 < last <= len(ids) or repeats < 1:
            return f"has {len(ids)} segments; cannot repeat the last {last} {repeats} times"
        order = list(range(len(ids))) + list(range(len(ids) - last, len(ids))) * repeats
        new_ids = list(ids) + [3_000_000 + 10 * copy + i for copy in range(repeats) for i in range(last)]
        return order, new_ids

    written = rewrite(source, target, choose)
    original = sum(steps for _, steps in written[: len(originals)])
    appended = sum(steps for _, steps in written[len(originals):])
    print(f"{len(originals)} segments ({original} transitions) + {len(written) - len(originals)} copies ({appended})")


if __name__ == "__main__":
    if len(sys.argv) != 5:
        sys.exit(__doc__)
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]))
