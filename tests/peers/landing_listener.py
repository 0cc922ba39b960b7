#!/usr/bin/env python3
"""A minimal autopilot for `crhf replay --mavlink`: pymavlink over UDP on loopback.

Binds a UDP port (prints `PORT <n>`), sends a HEARTBEAT (ArduPilot, quadrotor, sysid 1) every
0.5 s to whoever talks to it, and prints one JSON line per LANDING_TARGET received:
{"time_usec", "frame", "position_valid", "x", "y", "z", "distance", "angle_x", "angle_y", "type",
"t_recv", "offset_s", "t_capture_peer"}.

TIMESYNC as an autopilot does it: the sender's requests are answered with our clock, and our
own requests (10 Hz) give `offset_s` = sender's clock - ours (tc1 - midpoint of the round trip,
from the fastest of the last 20 replies, as round trips delayed on either side skew the
midpoint; null until one) and `t_capture_peer` = time_usec mapped onto our clock
(time_usec - offset_s). `t_recv` is the arrival on our clock (monotonic, s).
Exits after `--idle` seconds without a LANDING_TARGET once one has arrived (or `--timeout`).
"""

import argparse
import json
import os
import socket
import sys
import time

os.environ["MAVLINK20"] = "1"

from pymavlink.dialects.v20 import common as mav  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--idle", type=float, default=1.5)
    ap.add_argument("--timeout", type=float, default=120.0)
    a = ap.parse_args()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.1)
    print("PORT", sock.getsockname()[1], flush=True)
    m = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    peer = None
    start = time.time()
    last_target = None
    last_hb = 0.0
    last_sync = 0.0
    offset_s = None
    samples = []  # (round trip ns, offset s) of the latest replies
    while True:
        now = time.time()
        if now - start > a.timeout:
            break
        if last_target is not None and now - last_target > a.idle:
            break
        if peer is not None and now - last_hb > 0.5:
            hb = m.heartbeat_encode(
                mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, mav.MAV_STATE_ACTIVE
            )
            sock.sendto(hb.pack(m), peer)
            last_hb = now
        if peer is not None and now - last_sync > 0.1:
            sock.sendto(m.timesync_encode(0, max(time.monotonic_ns(), 1)).pack(m), peer)
            last_sync = now
        try:
            data, addr = sock.recvfrom(4096)
        except socket.timeout:
            continue
        t_recv_ns = time.monotonic_ns()
        peer = addr
        for msg in m.parse_buffer(data) or []:
            if msg.get_type() == "TIMESYNC":
                if msg.tc1 == 0:
                    reply = m.timesync_encode(max(time.monotonic_ns(), 1), msg.ts1)
                    sock.sendto(reply.pack(m), peer)
                elif 0 < msg.ts1 <= t_recv_ns:
                    samples.append((t_recv_ns - msg.ts1, (msg.tc1 - (msg.ts1 + t_recv_ns) / 2) * 1e-9))
                    samples = samples[-20:]
                    offset_s = min(samples)[1]
                continue
            if msg.get_type() != "LANDING_TARGET":
                continue
            last_target = time.time()
            print(
                json.dumps(
                    {
                        "time_usec": msg.time_usec,
                        "frame": msg.frame,
                        "position_valid": msg.position_valid,
                        "x": msg.x,
                        "y": msg.y,
                        "z": msg.z,
                        "distance": msg.distance,
                        "angle_x": msg.angle_x,
                        "angle_y": msg.angle_y,
                        "type": msg.type,
                        "t_recv": t_recv_ns * 1e-9,
                        "offset_s": offset_s,
                        "t_capture_peer": None
                        if offset_s is None
                        else msg.time_usec * 1e-6 - offset_s,
                    }
                ),
                flush=True,
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
