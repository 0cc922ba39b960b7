#!/usr/bin/env python3
"""Independent MCAP reader for the export tests: the `mcap` package's reader with
`mcap-protobuf-support`'s decoder (protobuf channels decoded from the schema the file carries;
JSON channels with json.loads). Decodes every message of every channel and prints one JSON
object: per topic its schema name, schema and message encodings, count, and a few decoded
fields; and every /pose/fused message as [log_time_ns, x, y, z, qw, qx, qy, qz]."""
import json
import sys

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory


def main(path):
    topics = {}
    fused = []
    first = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        factory = DecoderFactory()
        last_time = -1
        ordered = True
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if message.log_time < last_time:
                ordered = False
            last_time = message.log_time
            t = topics.setdefault(channel.topic, {
                "schema": schema.name if schema else None,
                "schema_encoding": schema.encoding if schema else None,
                "message_encoding": channel.message_encoding,
                "count": 0,
            })
            t["count"] += 1
            if channel.message_encoding == "json":
                obj = json.loads(message.data)
            else:
                decode = factory.decoder_for(channel.message_encoding, schema)
                if decode is None:
                    raise SystemExit(f"{channel.topic}: no decoder for {channel.message_encoding}")
                obj = decode(message.data)
            if channel.topic == "/pose/fused":
                p = obj.pose
                fused.append([message.log_time, p.position.x, p.position.y, p.position.z,
                              p.orientation.w, p.orientation.x, p.orientation.y, p.orientation.z])
                assert obj.frame_id == "camera", obj.frame_id
                assert obj.timestamp.seconds * 10**9 + obj.timestamp.nanos == message.log_time
            if channel.topic not in first:
                first[channel.topic] = summary(channel.topic, obj)
        summ = reader.get_summary()
    print(json.dumps({
        "topics": topics,
        "fused": fused,
        "first": first,
        "ordered": ordered,
        "has_summary": summ is not None,
        # Every advertised channel (also those with no message), from the summary section.
        "channels": {c.topic: summ.schemas[c.schema_id].name for c in summ.channels.values()}
        if summ else {},
    }))


def summary(topic, obj):
    """A few fields of the first message of a topic, decoded."""
    if isinstance(obj, dict):
        return obj
    if topic == "/camera/image":
        return {"format": obj.format, "png": bytes(obj.data[:8]) == b"\x89PNG\r\n\x1a\n",
                "frame_id": obj.frame_id}
    if topic == "/camera/calibration":
        return {"width": obj.width, "height": obj.height, "k": list(obj.K),
                "model": obj.distortion_model}
    if topic == "/camera/annotations":
        return {"points": len(obj.points), "circles": len(obj.circles),
                "texts": [t.text for t in obj.texts]}
    if topic == "/tf":
        return {"children": [t.child_frame_id for t in obj.transforms],
                "parents": [t.parent_frame_id for t in obj.transforms]}
    if topic == "/log":
        return {"message": obj.message, "level": obj.level}
    if hasattr(obj, "pose"):
        return {"frame_id": obj.frame_id, "z": obj.pose.position.z}
    return {}


if __name__ == "__main__":
    main(sys.argv[1])
