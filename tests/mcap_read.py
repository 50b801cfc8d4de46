"""Reads an MCAP recording with PyPI's `mcap` + `mcap-protobuf-support` (a reader no one here
wrote), decodes every message from the schemas inside the file, and prints the count per topic as
JSON. Used by tests/services.rs; works with any recording of `hobble record`:

    python3 tests/mcap_read.py FILE.mcap
"""
import collections
import json
import sys

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

counts = collections.Counter()
with open(sys.argv[1], "rb") as f:
    reader = make_reader(f, decoder_factories=[DecoderFactory()])
    for schema, channel, message, decoded in reader.iter_decoded_messages():
        if decoded.header.schema_version != 1:
            sys.exit(f"{channel.topic}: schema_version {decoded.header.schema_version}")
        if schema.name != "hobble.v1." + type(decoded).__name__:
            sys.exit(f"{channel.topic}: schema {schema.name} decoded as {type(decoded).__name__}")
        counts[channel.topic] += 1
print(json.dumps(counts, sort_keys=True))
