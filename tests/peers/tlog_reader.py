#!/usr/bin/env python3
"""Read a MAVLink .tlog with pymavlink (`mavutil.mavlink_connection(PATH)`, i.e. its mavlogfile,
what MAVExplorer and MAVProxy use) and print one JSON line per message:
{"type", "src": [sys, comp], "t": the record's timestamp (s since the Unix epoch), and for
LANDING_TARGET "time_usec", "z"}, then
`SUMMARY {"messages": n, "bad_data": n, "monotone": true|false, "t_first": s, "t_last": s}`.
"""

import json
import os
import sys

os.environ["MAVLINK20"] = "1"

from pymavlink import mavutil  # noqa: E402


def main():
    path = sys.argv[1]
    log = mavutil.mavlink_connection(path, notimestamps=False)
    n = 0
    bad = 0
    last_t = None
    monotone = True
    first_t = None
    while True:
        msg = log.recv_match()
        if msg is None:
            break
        t = msg.get_type()
        if t == "BAD_DATA":
            bad += 1
            continue
        ts = msg._timestamp
        if first_t is None:
            first_t = ts
        if last_t is not None and ts < last_t:
            monotone = False
        last_t = ts
        n += 1
        line = {"type": t, "src": [msg.get_srcSystem(), msg.get_srcComponent()], "t": ts}
        if t == "LANDING_TARGET":
            line.update(time_usec=msg.time_usec, z=msg.z)
        print(json.dumps(line))
    print(
        "SUMMARY "
        + json.dumps({"messages": n, "bad_data": bad, "monotone": monotone, "t_first": first_t, "t_last": last_t})
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
