#!/usr/bin/env python3
"""Write a replay snapshot holding only the last N segments of another (results/walking-pair-3+6/teacher-1+4).

The diluted run's replay ends with the episodes it collected itself: the one planning robot's and the six
teachers' (ids 0 and 2000000-2000005). The teachers-only fine-tune rehearses those alone. It rewrites the
snapshot with results/replay_snapshot.py (standard library only).

    python3 results/walking-pair-3+6/teacher-1+4/teacher_episodes.py \
        runs/walking-model-teacher-1+4/replay.safetensors runs/teach/teacher-only/replay.safetensors 7
"""
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", ".."))
from replay_snapshot import rewrite  # noqa: E402 (results/replay_snapshot.py)


def main(source: str, target: str, last: int) -> None:
    episodes = []

    def choose(ids):
        episodes.extend(ids)
        if not 0 < last <= len(ids):
            return f"has {len(ids)} segments; cannot keep the last {last}"
        keep = list(range(len(ids) - last, len(ids)))
        return keep, [ids[i] for i in keep]

    for new, (old, steps) in enumerate(rewrite(source, target, choose)):
        print(f"segment {new}: episode {episodes[old]}, {steps} steps")


if __name__ == "__main__":
    if len(sys.argv) != 4:
        sys.exit(__doc__)
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]))
