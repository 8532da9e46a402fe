#!/usr/bin/env python3
"""Read a black-box recording with the MCAP project's reader and decode every
CDR channel from the ROS 2 schemas embedded in the file, as Foxglove does.
Nothing here knows the product's message layouts.

Prints one JSON object: per topic the number of messages decoded, the
schema name and encoding, the fields of the last message, and the metadata
record names.

    read_recording.py DIR_OR_FILE
"""
import glob
import json
import math
import os
import sys

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory


def jsonable(x):
    if isinstance(x, float) and not math.isfinite(x):
        return repr(x)
    return x


def main(path):
    files = sorted(glob.glob(os.path.join(path, "*.mcap"))) if os.path.isdir(path) else [path]
    out = {"files": len(files), "topics": {}, "metadata": []}
    for f in files:
        with open(f, "rb") as fh:
            reader = make_reader(fh, decoder_factories=[DecoderFactory()])
            summary = reader.get_summary()
            for ch in summary.channels.values():
                t = out["topics"].setdefault(ch.topic, {"count": 0})
                t["message_encoding"] = ch.message_encoding
                if ch.schema_id:
                    s = summary.schemas[ch.schema_id]
                    t["schema_name"] = s.name
                    t["schema_encoding"] = s.encoding
            for m in reader.iter_metadata():
                if m.name not in out["metadata"]:
                    out["metadata"].append(m.name)
            fh.seek(0)
            reader = make_reader(fh, decoder_factories=[DecoderFactory()])
            cdr = [c.topic for c in summary.channels.values() if c.message_encoding == "cdr"]
            for _schema, channel, _message, decoded in reader.iter_decoded_messages(topics=cdr):
                t = out["topics"][channel.topic]
                t["count"] += 1
                t["last"] = {k: jsonable(getattr(decoded, k)) for k in decoded.__slots__}
    print(json.dumps(out, indent=1, sort_keys=True))


if __name__ == "__main__":
    main(sys.argv[1])
