#!/usr/bin/env python3
"""A pymavlink peer on any of pymavlink's own transports (`mavutil.mavlink_connection(URL)`):
`tcpin:HOST:PORT`, `tcp:HOST:PORT`, `udpin:HOST:PORT`, `udpout:HOST:PORT`, ...

--role autopilot (default): sysid 1 compid 1, HEARTBEAT (ArduPilot, quadrotor) every 0.25 s and
a TIMESYNC request every 0.2 s; counts what crhf sends it.
--role gcs: sysid 255 compid 190, HEARTBEAT (GCS) every 0.25 s, and a COMMAND_LONG
(MAV_CMD_REQUEST_MESSAGE, param1 = 1000 + k, target 1/1) every 0.2 s once the autopilot's
HEARTBEAT has been seen; counts what reaches it.

Prints `PORT <the URL's port>` once the connection exists (listening or connected), one JSON line per message received from anyone but
itself ({"msg", "src", "seq", ...}: LANDING_TARGET with z and time_usec, COMMAND_LONG with
param1 and its target), and at the end (after --duration s) a line
`SUMMARY {"LANDING_TARGET": n, "HEARTBEAT_FROM": {"sys/comp": n}, "timesync_answers": n,
"commands_sent": n, "duplicates": n}` where a duplicate is a frame whose (sys, comp, seq,
msgid) repeats within a second.
"""

import argparse
import json
import os
import sys
import time

os.environ["MAVLINK20"] = "1"

from pymavlink import mavutil  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--url", required=True)
    ap.add_argument("--role", choices=["autopilot", "gcs"], default="autopilot")
    ap.add_argument("--duration", type=float, default=4.0)
    a = ap.parse_args()
    if a.role == "autopilot":
        sysid, compid = 1, 1
    else:
        sysid, compid = 255, 190
    conn = mavutil.mavlink_connection(a.url, source_system=sysid, source_component=compid)
    m = conn.mav
    print("PORT", a.url.rsplit(":", 1)[1], flush=True)
    t0 = time.time()
    last_hb = 0.0
    last_sync = 0.0
    last_cmd = 0.0
    commands = 0
    landing = 0
    answers = 0
    hb_from = {}
    seen = {}
    dup = 0
    autopilot_seen = False
    while time.time() - t0 < a.duration:
        now = time.time()
        if now - last_hb > 0.25:
            if a.role == "autopilot":
                m.heartbeat_send(
                    mavutil.mavlink.MAV_TYPE_QUADROTOR,
                    mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                    0,
                    0,
                    mavutil.mavlink.MAV_STATE_ACTIVE,
                )
            else:
                m.heartbeat_send(
                    mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0
                )
            last_hb = now
        if a.role == "autopilot" and now - last_sync > 0.2:
            m.timesync_send(0, max(time.monotonic_ns(), 1))
            last_sync = now
        if a.role == "gcs" and autopilot_seen and now - last_cmd > 0.2:
            commands += 1
            m.command_long_send(
                1, 1, mavutil.mavlink.MAV_CMD_REQUEST_MESSAGE, 0, 1000 + commands, 0, 0, 0, 0, 0, 0
            )
            last_cmd = now
        msg = conn.recv_match(blocking=True, timeout=0.05)
        if msg is None:
            continue
        t = msg.get_type()
        if t == "BAD_DATA":
            continue
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if src == (sysid, compid):
            print(json.dumps({"msg": "ECHO", "type": t}), flush=True)
            continue
        # Sequence numbers wrap at 256: a key repeating within 1 s (far fewer than 256 frames
        # per second per sender here) is the same frame delivered twice.
        key = (src[0], src[1], msg.get_seq(), msg.get_msgId())
        if key in seen and now - seen[key] < 1.0:
            dup += 1
            print(json.dumps({"msg": "DUPLICATE", "type": t, "src": list(src), "seq": msg.get_seq()}), flush=True)
        seen[key] = now
        line = {"msg": t, "src": list(src), "seq": msg.get_seq()}
        if t == "HEARTBEAT":
            k = "%d/%d" % src
            hb_from[k] = hb_from.get(k, 0) + 1
            line["type"] = msg.type
            line["autopilot"] = msg.autopilot
            if src == (1, 1) and msg.autopilot == mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA:
                autopilot_seen = True
        elif t == "LANDING_TARGET":
            landing += 1
            line.update(z=msg.z, time_usec=msg.time_usec, frame=msg.frame)
        elif t == "TIMESYNC":
            if msg.tc1 != 0:
                answers += 1
            continue
        elif t == "COMMAND_LONG":
            line.update(
                command=msg.command,
                param1=msg.param1,
                target=[msg.target_system, msg.target_component],
            )
        print(json.dumps(line), flush=True)
    print(
        "SUMMARY "
        + json.dumps(
            {
                "LANDING_TARGET": landing,
                "HEARTBEAT_FROM": hb_from,
                "timesync_answers": answers,
                "commands_sent": commands,
                "duplicates": dup,
            }
        ),
        flush=True,
    )
    conn.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
