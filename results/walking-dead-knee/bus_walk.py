#!/usr/bin/env python3
"""The walk from the fault on, from `hobble record` files of hobble/r0/state (bus.sh): per file,
when motor 3 (fr_knee) reads 0 in the states' damage vector, then from there to the recording's
end the simulated seconds, falls, the distance along +x before the first fall and in all (a fall's
reset is not counted as walking), the speed, the heading drift and the mean torso height.

    PYTHONPATH=target/tmp/python-mcap python3 results/walking-dead-knee/bus_walk.py FILE.mcap ...
    ... bus_walk.py --motor 0 FILE.mcap ...     # another motor's fault (results/walking-dead-hip)
"""
import math
import sys

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

args = sys.argv[1:]
MOTOR = 3
if args[:1] == ["--motor"]:
    MOTOR, args = int(args[1]), args[2:]


def yaw(q):
    w, x, y, z = q
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


print("| file | fault at sim s | sim s after | falls | m before 1st fall | m in all | m/s | heading drift °/min | mean torso height m |")
print("|---|---|---|---|---|---|---|---|---|")
for path in args:
    states = []
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, _, _, m in reader.iter_decoded_messages():
            states.append(m)
    states.sort(key=lambda m: (m.sim_time_s, m.header.sequence))
    after = [m for m in states if len(m.damage) > MOTOR and m.damage[MOTOR] == 0.0]
    if not after:
        print(f"| {path} | no fault seen | | | | | | | |")
        continue
    t0 = after[0].sim_time_s
    falls, total, before_fall, turned = 0, 0.0, None, 0.0
    heights = []
    for a, b in zip(after, after[1:]):
        heights.append(b.position[2])
        if b.fallen and not a.fallen:
            falls += 1
            if before_fall is None:
                before_fall = total + (b.position[0] - a.position[0])
        if b.episode != a.episode:
            continue  # a reset: not walking
        total += b.position[0] - a.position[0]
        d = yaw(b.orientation_wxyz) - yaw(a.orientation_wxyz)
        turned += (d + math.pi) % (2 * math.pi) - math.pi
    seconds = after[-1].sim_time_s - t0
    if before_fall is None:
        before_fall = total
    print(
        f"| {path} | {t0:.1f} | {seconds:.1f} | {falls} | {before_fall:.2f} | {total:.2f} | "
        f"{total / seconds:.3f} | {math.degrees(turned) / seconds * 60:.0f} | "
        f"{sum(heights) / len(heights):.3f} |"
    )
