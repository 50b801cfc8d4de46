"""Rewrite a hobble replay snapshot with its segments chosen and reordered (the results' scripts).

No dependency but the standard library: a hobble replay is a safetensors file whose tensors are
`<segment>.actions`, `<segment>.context` and `<segment>.states`, with the segments' episode ids in
the metadata's `episodes` (JSON) and `format = "hobble-replay"`.
"""
import json
import os
import struct
import sys


def rewrite(source: str, target: str, choose) -> list:
    """Writes `target` holding `source`'s segments in the order `choose(episodes)` returns.

    `choose` gets the source's episode ids and returns `(order, new_ids)`: the source segment of
    each new one, and the new segments' episode ids (the same length), or a message to exit with.
    Returns `(source index, steps)` per new segment.
    """
    with open(source, "rb") as f:
        (header_len,) = struct.unpack("<Q", f.read(8))
        if header_len > os.fstat(f.fileno()).st_size - 8:
            sys.exit(f"{source}: not a safetensors file (its header length {header_len} passes its end)")
        try:
            header = json.loads(f.read(header_len))
        except ValueError as error:
            sys.exit(f"{source}: not a safetensors file (header: {error})")
        base = 8 + header_len
        meta = header["__metadata__"]
        if meta.get("format") != "hobble-replay":
            sys.exit(f"{source}: not a hobble replay (format {meta.get('format')!r})")
        chosen = choose(json.loads(meta["episodes"]))
        if isinstance(chosen, str):
            sys.exit(f"{source} {chosen}")
        order, new_ids = chosen
        tensors, blobs, offset, written = {}, [], 0, []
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
            written.append((old, header[f"{old}.actions"]["shape"][0]))
    kept_meta = dict(meta, episodes=json.dumps(list(new_ids), separators=(",", ":")))
    encoded = json.dumps({"__metadata__": kept_meta, **tensors}, separators=(",", ":")).encode()
    encoded += b" " * (-len(encoded) % 8)
    os.makedirs(os.path.dirname(target) or ".", exist_ok=True)
    with open(target, "wb") as g:
        g.write(struct.pack("<Q", len(encoded)))
        g.write(encoded)
        for data in blobs:
            g.write(data)
    return written
