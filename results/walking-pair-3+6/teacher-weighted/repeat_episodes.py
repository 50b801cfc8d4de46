#!/usr/bin/env python3
"""Write a replay snapshot that is another with copies of its last N segments appended (results/walking-pair-3+6/teacher-weighted).

The diluted teacher run's replay (runs/walking-model-teacher-1+4) ends with the six teachers' episodes
(ids 2000000-2000005): 3,000 transitions of the oracle walking under 1+4, 3.2% of the 94.4k it holds.
Appending them REPEATS more times weighs the walk up without dropping what the model knew (the
teachers-only fine-tune dropped it all and forgot the rest). The copies get episode ids
3000000 + 10 * copy + i. No dependency but the standard library: a hobble replay is a safetensors
file whose tensors are `<segment>.actions`, `<segment>.context` and `<segment>.states`, with the
segments' episode ids in the metadata's `episodes`.

    python3 results/walking-pair-3+6/teacher-weighted/repeat_episodes.py \
        runs/walking-model-teacher-1+4/replay.safetensors runs/teach/teacher-x10/replay.safetensors 6 9
"""
import json
import os
import struct
import sys


def main(source: str, target: str, last: int, repeats: int) -> None:
    with open(source, "rb") as f:
        (header_len,) = struct.unpack("<Q", f.read(8))
        header = json.loads(f.read(header_len))
        base = 8 + header_len
        meta = header["__metadata__"]
        if meta.get("format") != "hobble-replay":
            sys.exit(f"{source}: not a hobble replay (format {meta.get('format')!r})")
        episodes = json.loads(meta["episodes"])
        if not 0 < last <= len(episodes) or repeats < 1:
            sys.exit(f"{source} has {len(episodes)} segments; cannot repeat the last {last} {repeats} times")
        order = list(range(len(episodes))) + list(range(len(episodes) - last, len(episodes))) * repeats
        new_ids = list(episodes) + [
            3_000_000 + 10 * copy + i for copy in range(repeats) for i in range(last)
        ]
        tensors, blobs, offset = {}, [], 0
        steps = {"original": 0, "appended": 0}
        for new, old in enumerate(order):
            for part in ("actions", "context", "states"):
                info = header[f"{old}.{part}"]
                start, end = info["data_offsets"]
                f.seek(base + start)
                data = f.read(end - start)
                tensors[f"{new}.{part}"] = {
                    "dtype": info["dtype"],
                    "shape": info["shape"],
                    "data_offsets": [offset, offset + len(data)],
                }
                blobs.append(data)
                offset += len(data)
            steps["original" if new < len(episodes) else "appended"] += header[f"{old}.actions"]["shape"][0]
    print(f"{len(episodes)} segments ({steps['original']} transitions) + {len(order) - len(episodes)} copies ({steps['appended']})")
    kept_meta = dict(meta, episodes=json.dumps(new_ids, separators=(",", ":")))
    encoded = json.dumps({"__metadata__": kept_meta, **tensors}, separators=(",", ":")).encode()
    encoded += b" " * (-len(encoded) % 8)
    os.makedirs(os.path.dirname(target) or ".", exist_ok=True)
    with open(target, "wb") as g:
        g.write(struct.pack("<Q", len(encoded)))
        g.write(encoded)
        for data in blobs:
            g.write(data)


if __name__ == "__main__":
    if len(sys.argv) != 5:
        sys.exit(__doc__)
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]))
