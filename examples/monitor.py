#!/usr/bin/env python3
"""An external monitor in Python: hobble's messages are plain protobuf on zenoh.

    pip install "eclipse-zenoh==1.10.*" protobuf grpcio-tools
    python3 examples/monitor.py [--connect tcp/127.0.0.1:7448] [--seconds 10]
                                [--credentials deploy/credentials]

With --credentials (the file deploy/setup writes; deploy/up's bus needs it) it authenticates as
the read-only `monitor` user; deploy/'s access list keeps `hobble/service/**` from that user, so
the services' dropped-message counts are not printed then. tests/services.rs runs this file
against an authenticated sim.

Compiles proto/hobble/v1/*.proto with grpcio-tools' bundled protoc into a temporary folder, then
prints every robot's position, speed and damage once a second, and any dropped-message counts the
services report. Nothing here is hobble-specific beyond the key expressions (ARCHITECTURE.md).
"""
import argparse
import glob
import json
import os
import sys
import tempfile
import time

import zenoh
from grpc_tools import protoc

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def load_schema():
    out = tempfile.mkdtemp(prefix="hobble-proto-")
    files = sorted(glob.glob(os.path.join(ROOT, "proto", "hobble", "v1", "*.proto")))
    if protoc.main(["protoc", f"-I{os.path.join(ROOT, 'proto')}", f"--python_out={out}", *files]) != 0:
        sys.exit("protoc failed on proto/")
    sys.path.insert(0, out)
    from hobble.v1 import robot_pb2, stats_pb2  # noqa: E402
    return robot_pb2, stats_pb2


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--connect", action="append", default=None)
    parser.add_argument("--seconds", type=float, default=None)
    parser.add_argument("--credentials", default=None,
                        help="user:password file; authenticates as the read-only `monitor` user")
    args = parser.parse_args()
    robot_pb2, stats_pb2 = load_schema()

    config = zenoh.Config()
    config.insert_json5("mode", '"peer"')
    config.insert_json5("scouting/multicast/enabled", "false")
    endpoints = args.connect or ["tcp/127.0.0.1:7447", "tcp/127.0.0.1:7448", "tcp/127.0.0.1:7449"]
    config.insert_json5("connect/endpoints", str(endpoints).replace("'", '"'))
    if args.credentials:
        with open(args.credentials) as f:
            users = dict(line.strip().split(":", 1) for line in f if line.strip())
        if "monitor" not in users:
            sys.exit(f"{args.credentials} has no `monitor` user")
        usrpwd = {"user": "monitor", "password": users["monitor"]}
        config.insert_json5("transport/auth/usrpwd", json.dumps(usrpwd))
    robots, services = {}, {}

    def on_state(sample):
        state = robot_pb2.State()
        try:
            state.ParseFromString(bytes(sample.payload.to_bytes()))
        except Exception as error:  # a bad message is reported, never fatal
            print(f"undecodable state on {sample.key_expr}: {error}")
            return
        robots[state.robot_id] = state

    def on_stats(sample):
        stats = stats_pb2.ServiceStats()
        stats.ParseFromString(bytes(sample.payload.to_bytes()))
        services[stats.instance] = stats

    with zenoh.open(config) as session:
        session.declare_subscriber("hobble/*/state", on_state)
        session.declare_subscriber("hobble/service/*/stats", on_stats)
        began = time.time()
        while args.seconds is None or time.time() - began < args.seconds:
            time.sleep(1.0)
            for robot, s in sorted(robots.items()):
                speed = (s.linear_velocity[0] ** 2 + s.linear_velocity[1] ** 2) ** 0.5
                broken = [i for i, d in enumerate(s.damage) if d < 1.0]
                print(f"{robot}: step {s.header.sequence} x {s.position[0]:.2f} y {s.position[1]:.2f} "
                      f"speed {speed:.2f} m/s damaged motors {broken or 'none'}")
            for name, st in sorted(services.items()):
                dropped = sum(st.errors.values())
                print(f"  {name}: up {st.uptime_s:.0f} s, {dropped} dropped messages")


if __name__ == "__main__":
    main()
