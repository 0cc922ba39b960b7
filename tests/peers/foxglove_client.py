#!/usr/bin/env python3
"""Independent live-view client for tests/live_view.rs: Python `websockets` speaking the
Foxglove WebSocket protocol v1 (subprotocol `foxglove.sdk.v1`, the SDK's name for what was
`foxglove.websocket.v1`: inline schemas in `advertise`, binary messages 0x01). Connects (retrying until the server is up), subscribes to
/pose/fused and /camera/image, decodes poses with the protobuf schema the server advertised
(via mcap-protobuf-support's decoder), and prints one JSON line per message received:
  {"topic": "/pose/fused", "t_ns": ..., "frame_id": ..., "pose": [x, y, z, qw, qx, qy, qz]}
  {"topic": "/camera/image", "t_ns": ..., "format": "png", "png": true, "bytes": N}
then exits after POSES poses and IMAGES images, or after TIMEOUT seconds.
usage: foxglove_client.py URL POSES IMAGES TIMEOUT"""
import asyncio
import base64
import json
import struct
import sys
import time

import websockets
from mcap.records import Schema
from mcap_protobuf.decoder import DecoderFactory


async def main(url, want_poses, want_images, timeout):
    deadline = time.monotonic() + timeout
    ws = None
    while ws is None:
        try:
            ws = await websockets.connect(url, subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"],
                                          max_size=None)
        except OSError:
            if time.monotonic() > deadline:
                print(json.dumps({"error": "no server"}), flush=True)
                return
            await asyncio.sleep(0.1)
    factory = DecoderFactory()
    subs = {}  # subscription id -> (topic, decoder)
    poses = images = 0
    async with ws:
        print(json.dumps({"connected": ws.subprotocol}), flush=True)
        while time.monotonic() < deadline and (poses < want_poses or images < want_images):
            try:
                msg = await asyncio.wait_for(ws.recv(), timeout=max(0.1, deadline - time.monotonic()))
            except (asyncio.TimeoutError, websockets.ConnectionClosed) as e:
                print(json.dumps({"closed": repr(e)}), flush=True)
                break
            if isinstance(msg, str):
                m = json.loads(msg)
                if m.get("op") == "advertise":
                    new = []
                    for c in m["channels"]:
                        if c["topic"] in ("/pose/fused", "/camera/image"):
                            sid = len(subs) + 1
                            schema = Schema(id=c["id"], name=c["schemaName"],
                                            encoding=c["schemaEncoding"],
                                            data=base64.b64decode(c["schema"]))
                            subs[sid] = (c["topic"], factory.decoder_for(c["encoding"], schema))
                            new.append({"id": sid, "channelId": c["id"]})
                            print(json.dumps({"advertised": c["topic"],
                                              "schema": c["schemaName"]}), flush=True)
                    if new:
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                continue
            if msg[0] != 0x01:
                continue
            sid, t_ns = struct.unpack_from("<IQ", msg, 1)
            topic, decode = subs[sid]
            obj = decode(msg[13:])
            if topic == "/pose/fused":
                p = obj.pose
                print(json.dumps({"topic": topic, "t_ns": t_ns, "frame_id": obj.frame_id,
                                  "pose": [p.position.x, p.position.y, p.position.z,
                                           p.orientation.w, p.orientation.x,
                                           p.orientation.y, p.orientation.z]}), flush=True)
                poses += 1
            else:
                data = bytes(obj.data)
                print(json.dumps({"topic": topic, "t_ns": t_ns, "format": obj.format,
                                  "png": data[:8] == b"\x89PNG\r\n\x1a\n",
                                  "bytes": len(data)}), flush=True)
                images += 1
    print(json.dumps({"done": True, "poses": poses, "images": images}), flush=True)


if __name__ == "__main__":
    asyncio.run(main(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4])))
