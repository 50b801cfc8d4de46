#!/usr/bin/env python3
"""Write a replay snapshot holding only the last N segments of another (results/walking-pair-3+6/teacher-1+4).

The diluted run's replay ends with the episodes it collected itself: the one planning robot's and the six
teachers' (ids 0 and 2000000-2000005). The teachers-only fine-tune rehearses those alone. No dependency but
the standard library: a hobble replay is a safetensors file whose tensors are `<segment>.actions`,
`<segment>.context` and `<segment>.states`, with the segments' episode ids in the metadata's `episodes`.

    python3 results/walking-pair-3+6/teacher-1+4/teacher_episodes.py \
        runs/walking-model-teacher-1+4/replay.safetensors runs/teach/teacher-only/replay.safetensors 7
"""
import json
import struct
import sys


def main(source: str, target: str, last: int) -> None:
    with open(source, "rb") as f:
        (header_len,) = struct.unpack("<Q", f.read(8))
        header = json.loads(f.read(header_len))
        base = 8 + header_len
        meta = header["__metadata__"]
        if meta.get("format") != "hobble-replay":
            sys.exit(f"{source}: not a hobble replay (format {meta.get('format')!r})")
        episodes = json.loads(meta["episodes"])
        if not 0 < last <= len(episodes):
            sys.exit(f"{source} has {len(episodes)} segments; cannot keep the last {last}")
        keep = range(len(episodes) - last, len(episodes))
        tensors, blobs, offset = {}, [], 0
        for new, old in enumerate(keep):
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
            print(f"segment {new}: episode {episodes[old]}, {header[f'{old}.actions']['shape'][0]} steps")
    kept_meta = dict(meta, episodes=json.dumps([episodes[i] for i in keep], separators=(",", ":")))
    encoded = json.dumps({"__metadata__": kept_meta, **tensors}, separators=(",", ":")).encode()
    encoded += b" " * (-len(encoded) % 8)
    with open(target, "wb") as g:
        g.write(struct.pack("<Q", len(encoded)))
        g.write(encoded)
        for data in blobs:
            g.write(data)


if __name__ == "__main__":
    if len(sys.argv) != 4:
        sys.exit(__doc__)
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]))
