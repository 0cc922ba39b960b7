#!/usr/bin/env python3
"""Plays the autopilot for crhf's MAVLink bridge tests, over UDP on loopback, with pymavlink.

It sends HEARTBEAT, TIMESYNC requests, ATTITUDE / ATTITUDE_QUATERNION and
LOCAL_POSITION_NED like a flight controller, answers the bridge's TIMESYNC requests,
and checks everything the bridge sends against geometry computed here, independently
of the Rust code (numpy + scipy rotations, frames re-derived from docs/conventions.md and
docs/mavlink.md):

  * HEARTBEAT: type ONBOARD_CONTROLLER, autopilot INVALID, compid 191, our sysid once
    learned, status ACTIVE while targets flow;
  * TIMESYNC: our requests answered with ts1 mirrored and tc1 > 0; the bridge's own
    requests have tc1 = 0;
  * LANDING_TARGET (ardupilot, px4) / TARGET_RELATIVE (px4-vte): message id, frame,
    position_valid, type, full untruncated payload (extension fields on the wire),
    time_usec = capture time, x y z, q, distance, angles, sizes.

The tag trajectory in the camera frame and the vehicle trajectory are fixed functions of
time shared with tests/tests/bridge_*.rs (see `tag_in_camera` and `vehicle_at`).

Prints `PORT <n>` first when listening, `RESULT <json>` on success (exit 0), and
`FAIL: <why>` on any mismatch (exit 1); exit 2 when the run did not complete in time.
"""

import argparse
import json
import math
import os
import select
import socket
import sys
import tempfile
import time

os.environ["MAVLINK20"] = "1"

import numpy as np  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

# --- the shared scenario -----------------------------------------------------------

PEER_CLOCK_OFFSET_S = 5000.0  # our autopilot's clock runs this far ahead of CLOCK_MONOTONIC


def tag_in_camera(t):
    """Tag pose (rotation tag->camera, translation) at bridge time t [s]; same as the Rust side."""
    p = np.array(
        [
            0.15 + 0.10 * math.sin(1.3 * t),
            -0.10 + 0.08 * math.cos(0.9 * t),
            2.50 + 0.30 * math.sin(0.5 * t),
        ]
    )
    # Euler R = Rz(yaw) Ry(pitch) Rx(roll), docs/conventions.md.
    yaw, pitch, roll = 0.4 + 0.2 * t, 0.1 * math.sin(t), -0.05
    rot = Rotation.from_euler("ZYX", [yaw, pitch, roll])
    return rot, p


def vehicle_at(tau):
    """Vehicle attitude (body->NED) and NED position at autopilot time tau [s since its start]."""
    roll = 0.05 * math.sin(2.0 * tau)
    pitch = -0.04 * math.cos(1.5 * tau)
    yaw = math.pi / 2 + 0.3 * tau
    att = Rotation.from_euler("ZYX", [yaw, pitch, roll])
    pos = np.array([10.0 + 1.5 * tau, 5.0 - 0.5 * tau, -3.0 + 0.1 * math.sin(tau)])
    return att, pos, (roll, pitch, yaw)


# --- frames, derived here from the written conventions -----------------------------

def camera_to_body(rpy_deg):
    """Camera->body FRD. Default: camera looking down, image top toward the nose."""
    # Columns are the camera axes written in body FRD:
    #   camera x (image right)  = body right    (0, 1, 0)
    #   camera y (image down)   = body backward (-1, 0, 0)
    #   camera z (optical axis) = body down     (0, 0, 1)
    down = np.column_stack([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    roll, pitch, yaw = rpy_deg
    tilt = Rotation.from_euler("ZYX", [yaw, pitch, roll], degrees=True).as_matrix()
    return tilt @ down


def quat_wxyz(rot):
    x, y, z, w = rot.as_quat()
    return np.array([w, x, y, z])


def same_rotation(q_wire, rot, tol):
    """q on the wire (w, x, y, z) equals rot, up to the quaternion sign."""
    q = quat_wxyz(rot)
    return min(np.abs(np.asarray(q_wire) - q).max(), np.abs(np.asarray(q_wire) + q).max()) < tol


def angular_size(rot_tc, t_cam, size):
    h = size / 2.0
    m = rot_tc.as_matrix()
    ax, ay = [], []
    for sx, sy in [(-h, -h), (h, -h), (h, h), (-h, h)]:
        c = m @ np.array([sx, sy, 0.0]) + t_cam
        ax.append(math.atan2(c[0], c[2]))
        ay.append(math.atan2(c[1], c[2]))
    return max(ax) - min(ax), max(ay) - min(ay)


# --- the peer ------------------------------------------------------------------------

class Fail(Exception):
    pass


def check(cond, what):
    if not cond:
        raise Fail(what)


def near(a, b, tol, what):
    check(abs(a - b) <= tol, f"{what}: got {a!r}, expected {b!r} (tol {tol})")


def vte_dialect():
    """pymavlink's bundled dialects lack TARGET_RELATIVE (511): generate one that has it,
    from pymavlink's own common.xml plus the message as the MAVLink development.xml
    defines it (field names, types and order; the CRC extra follows from them)."""
    import importlib.util
    import shutil

    import pymavlink
    from pymavlink.generator import mavgen

    src = os.path.join(os.path.dirname(pymavlink.__file__), "dialects", "v20")
    d = tempfile.mkdtemp(prefix="crhf-vte-")
    for f in ("common.xml", "standard.xml", "minimal.xml"):
        shutil.copy(os.path.join(src, f), d)
    xml = os.path.join(d, "crhf_vte.xml")
    with open(xml, "w") as fh:
        fh.write(
            """<?xml version="1.0"?>
<mavlink>
  <include>common.xml</include>
  <messages>
    <message id="511" name="TARGET_RELATIVE">
      <description>Target measured by onboard sensors.</description>
      <field type="uint64_t" name="timestamp" units="us">Timestamp</field>
      <field type="uint8_t" name="id" instance="true">Target id</field>
      <field type="uint8_t" name="frame">TARGET_OBS_FRAME</field>
      <field type="float" name="x" units="m">x</field>
      <field type="float" name="y" units="m">y</field>
      <field type="float" name="z" units="m">z</field>
      <field type="float[3]" name="pos_std" units="m">position std</field>
      <field type="float" name="yaw_std" units="rad">yaw std</field>
      <field type="float[4]" name="q_target">target orientation in frame</field>
      <field type="float[4]" name="q_sensor">frame to vehicle-carried NED</field>
      <field type="uint8_t" name="type">LANDING_TARGET_TYPE</field>
    </message>
  </messages>
</mavlink>
"""
        )
    out = os.path.join(d, "crhf_vte.py")
    opts = mavgen.Opts(out, wire_protocol="2.0", language="Python3", validate=False)
    import contextlib
    import io

    with contextlib.redirect_stdout(io.StringIO()):
        ok = mavgen.mavgen(opts, [xml])
    check(ok, "mavgen failed to generate the TARGET_RELATIVE dialect")
    spec = importlib.util.spec_from_file_location("crhf_vte", out)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


class Peer:
    def __init__(self, a):
        self.a = a
        if a.profile == "px4-vte":
            self.dialect = vte_dialect()
        else:
            from pymavlink.dialects.v20 import common

            self.dialect = common
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        if a.connect:
            self.peer = ("127.0.0.1", a.connect)
            self.sock.bind(("127.0.0.1", 0))
        else:
            self.peer = None
            self.sock.bind(("127.0.0.1", 0))
            print(f"PORT {self.sock.getsockname()[1]}", flush=True)
        peer = self

        class Out:
            def write(self, b):
                if peer.peer is not None:
                    peer.sock.sendto(b, peer.peer)

        self.mav = self.dialect.MAVLink(Out(), srcSystem=a.sysid, srcComponent=1)
        self.mav.robust_parsing = True
        self.r_cb = camera_to_body(a.mount_rpy_deg)
        self.offset = np.array(a.mount_offset_m)
        self.t0 = time.monotonic()
        self.pending = {}  # ts1 of our TIMESYNC requests -> send time (ns, our clock)
        self.offsets = []  # (rtt_s, peer - bridge offset_s)
        self.first_state_at = None
        self.targets = 0
        self.heartbeats = []
        self.answered = 0  # our requests the bridge answered
        self.their_requests = 0  # bridge requests we answered
        self.max_err = {"xyz": 0.0, "q": 0.0}

    # our clock, as the autopilot's
    def now_ns(self):
        return int((time.monotonic() + PEER_CLOCK_OFFSET_S) * 1e9)

    def tau(self):
        """Seconds since we started, the vehicle trajectory's time."""
        return time.monotonic() - self.t0

    def boot_ms(self):
        return int((time.monotonic() + PEER_CLOCK_OFFSET_S) * 1000) & 0xFFFFFFFF

    def offset_estimate(self):
        """peer clock - bridge clock [s], from the fastest round trips (our own estimate)."""
        if not self.offsets:
            return None
        best = min(r for r, _ in self.offsets)
        good = sorted(o for r, o in self.offsets if r <= 1.5 * best + 2e-4)
        return good[len(good) // 2]

    def send_state(self):
        ms = self.boot_ms()
        # Values at the stamped millisecond, so the stamps are exact.
        tau = (ms / 1000.0 - PEER_CLOCK_OFFSET_S) - self.t0
        att, pos, (roll, pitch, yaw) = vehicle_at(tau)
        self.mav.attitude_send(ms, roll, pitch, yaw, 0.0, 0.0, 0.3)
        if self.a.quaternion:
            w, x, y, z = quat_wxyz(att)
            self.mav.attitude_quaternion_send(ms, w, x, y, z, 0.0, 0.0, 0.3)
        self.mav.local_position_ned_send(ms, pos[0], pos[1], pos[2], 1.5, -0.5, 0.0)
        if self.first_state_at is None:
            self.first_state_at = time.monotonic()

    def on_heartbeat(self, m, h):
        check(m.type == 18, f"HEARTBEAT type {m.type}, expected 18 (ONBOARD_CONTROLLER)")
        check(m.autopilot == 8, f"HEARTBEAT autopilot {m.autopilot}, expected 8 (INVALID)")
        check(h.srcComponent == 191, f"HEARTBEAT compid {h.srcComponent}, expected 191")
        self.heartbeats.append((time.monotonic(), h.srcSystem, m.system_status, self.targets))

    def on_timesync(self, m, h):
        if m.tc1 == 0:
            # The bridge's own request: answer with our clock, mirroring ts1.
            check(m.ts1 > 0, "bridge TIMESYNC request without ts1")
            self.their_requests += 1
            self.mav.timesync_send(self.now_ns(), m.ts1)
            return
        # A reply to one of ours: ts1 must be mirrored exactly.
        check(m.ts1 in self.pending, f"TIMESYNC reply ts1={m.ts1} mirrors none of our requests")
        sent = self.pending.pop(m.ts1)
        recv = self.now_ns()
        rtt = (recv - sent) * 1e-9
        check(0 <= rtt < 1.0, f"TIMESYNC round trip {rtt} s")
        # Our clock at the reply's midpoint minus the bridge's clock in tc1.
        self.offsets.append((rtt, ((sent + recv) / 2 - m.tc1) * 1e-9))
        self.answered += 1

    def expected_body(self, t):
        """Camera->tag in body axes (line of sight), tag from the vehicle origin, orientation."""
        rot_tc, t_cam = tag_in_camera(t)
        los = self.r_cb @ t_cam
        p_body = los + self.offset
        rot_body = Rotation.from_matrix(self.r_cb) * rot_tc
        return rot_tc, t_cam, los, p_body, rot_body

    def vehicle_at_bridge_time(self, t):
        off = self.offset_estimate()
        check(off is not None, "a vehicle-frame target arrived before any TIMESYNC exchange")
        peer_s = t + off
        return vehicle_at(peer_s - PEER_CLOCK_OFFSET_S - self.t0)

    def on_target(self, m, h, msgbuf):
        a = self.a
        check(self.first_state_at is not None or a.profile == "ardupilot",
              f"{m.get_type()} sent before any vehicle state existed")
        check(h.srcComponent == 191, f"target compid {h.srcComponent}, expected 191")
        check(h.srcSystem == a.sysid, f"target sysid {h.srcSystem}, expected the vehicle's {a.sysid}")
        check(msgbuf[0] == 0xFD, "target not sent as MAVLink 2")
        payload_len = msgbuf[1]
        is_lt = m.get_msgId() == 149
        t = (m.time_usec if is_lt else m.timestamp) * 1e-6
        rot_tc, t_cam, los, p_body, rot_body = self.expected_body(t)
        if a.profile in ("ardupilot", "px4"):
            check(is_lt, f"got message {m.get_msgId()}, expected LANDING_TARGET (149)")
            # x y z q type position_valid are extensions: without them the payload is 30 bytes.
            check(payload_len == 60, f"LANDING_TARGET payload {payload_len} bytes, expected 60 (extensions missing?)")
            check(m.position_valid == 1, f"position_valid {m.position_valid}")
            check(m.type == 2, f"type {m.type}, expected 2 (VISION_FIDUCIAL)")
            check(m.target_num == a.target_num, f"target_num {m.target_num}")
            # Angles and distance describe the camera's line of sight in body axes.
            dist = float(np.linalg.norm(los))
            check(m.distance > 0, "distance must be > 0")
            near(m.distance, dist, 1e-4, "distance = |line of sight|")
            near(m.angle_x, math.atan2(los[1], los[2]), 1e-5, "angle_x = atan2(y, z)")
            near(m.angle_y, math.atan2(-los[0], los[2]), 1e-5, "angle_y = atan2(-x, z)")
            sx, sy = angular_size(rot_tc, t_cam, a.tag_size)
            near(m.size_x, sx, 1e-5, "size_x")
            near(m.size_y, sy, 1e-5, "size_y")
            if a.profile == "ardupilot":
                check(m.frame == 12, f"frame {m.frame}, expected 12 (MAV_FRAME_BODY_FRD)")
                # ArduPilot adds PLND_CAM_POS itself: x y z start at the camera, and it
                # normalises them by `distance`, so the two must agree.
                want, rot_want, tol, qtol = los, rot_body, 1e-4, 1e-5
                near(float(np.linalg.norm([m.x, m.y, m.z])), m.distance, 1e-5, "|xyz| = distance")
            else:
                check(m.frame == 1, f"frame {m.frame}, expected 1 (MAV_FRAME_LOCAL_NED)")
                att, pos, _ = self.vehicle_at_bridge_time(t)
                want = pos + att.as_matrix() @ p_body
                rot_want = att * rot_body
                # Both ends' clock estimates err by up to half a round trip; the vehicle moves at
                # ~1.6 m/s, so on a loaded host (slow early round trips) allow for that motion.
                # The bridge's estimate rests on ITS round trips, which we cannot see: bound them
                # by the slowest of ours (same host, same load), not the fastest.
                rtt = max((r for r, _ in self.offsets), default=0.01)
                tol, qtol = 0.005 + 1.6 * rtt, 2e-3
            got = np.array([m.x, m.y, m.z])
            q_wire = m.q
        else:
            check(m.get_msgId() == 511, f"got message {m.get_msgId()}, expected TARGET_RELATIVE (511)")
            check(payload_len == 71, f"TARGET_RELATIVE payload {payload_len} bytes, expected 71")
            check(m.frame == 1, f"frame {m.frame}, expected 1 (TARGET_OBS_FRAME_BODY_FRD)")
            check(m.type == 2, f"type {m.type}, expected 2 (VISION_FIDUCIAL)")
            check(m.id == a.target_num, f"id {m.id}")
            att, _, _ = self.vehicle_at_bridge_time(t)
            check(same_rotation(m.q_sensor, att, 5e-3), f"q_sensor {m.q_sensor} is not the attitude {quat_wxyz(att)}")
            std_cam = np.array(a.pos_std_cam)
            std_body = np.sqrt(np.diag(self.r_cb @ np.diag(std_cam ** 2) @ self.r_cb.T))
            for i in range(3):
                near(m.pos_std[i], std_body[i], 1e-6, f"pos_std[{i}]")
            near(m.yaw_std, a.yaw_std, 1e-6, "yaw_std")
            want, rot_want, tol, qtol = p_body, rot_body, 1e-4, 1e-5
            got = np.array([m.x, m.y, m.z])
            q_wire = m.q_target
        err = float(np.abs(got - want).max())
        check(err <= tol, f"x y z {got.tolist()} != expected {want.tolist()} at t={t:.6f} (err {err:.5f} m)")
        check(same_rotation(q_wire, rot_want, qtol), f"q {list(q_wire)} != expected {quat_wxyz(rot_want).tolist()}")
        self.max_err["xyz"] = max(self.max_err["xyz"], err)
        self.targets += 1

    def handle(self, m):
        h = m.get_header()
        t = m.get_type()
        if t == "HEARTBEAT":
            self.on_heartbeat(m, h)
        elif t == "TIMESYNC":
            self.on_timesync(m, h)
        elif t in ("LANDING_TARGET", "TARGET_RELATIVE"):
            self.on_target(m, h, bytearray(m.get_msgbuf()))
        elif t == "BAD_DATA":
            raise Fail(f"undecodable bytes from the bridge: {m}")

    def done(self):
        a = self.a
        active_after_targets = [
            hb for hb in self.heartbeats if hb[3] > 0 and hb[1] == a.sysid and hb[2] == 4
        ]
        return (
            self.targets >= a.targets
            and len(self.heartbeats) >= 2
            and active_after_targets
            and self.answered >= 3
            and self.their_requests >= 1
        )

    def run(self):
        a = self.a
        deadline = time.monotonic() + a.timeout
        next_hb = next_ts = next_state = time.monotonic()
        state_from = time.monotonic() + a.state_delay
        while time.monotonic() < deadline:
            now = time.monotonic()
            if self.peer is not None:
                if now >= next_hb:
                    next_hb += 1.0
                    autopilot = 3 if a.profile == "ardupilot" else 12
                    self.mav.heartbeat_send(2, autopilot, 0, 0, 4)
                if now >= next_ts:
                    next_ts += 0.2
                    ns = self.now_ns()
                    self.pending[ns] = ns
                    self.mav.timesync_send(0, ns)
                if now >= next_state and now >= state_from:
                    next_state = max(next_state + 0.02, now - 0.02)
                    self.send_state()
            r, _, _ = select.select([self.sock], [], [], 0.002)
            if not r:
                continue
            data, addr = self.sock.recvfrom(65536)
            if self.peer is None:
                self.peer = addr  # the bridge is udpout: answer where it speaks from
            msgs = self.mav.parse_buffer(data) or []
            for m in msgs:
                self.handle(m)
            if self.done():
                return 0
        return 2


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--profile", choices=["ardupilot", "px4", "px4-vte"], required=True)
    p.add_argument("--connect", type=int, help="bridge listens (udpin) on this port; default: we listen")
    p.add_argument("--sysid", type=int, default=42)
    p.add_argument("--targets", type=int, default=20, help="targets to check before passing")
    p.add_argument("--target-num", type=int, default=0)
    p.add_argument("--mount-rpy-deg", type=float, nargs=3, default=[0.0, 0.0, 0.0])
    p.add_argument("--mount-offset-m", type=float, nargs=3, default=[0.0, 0.0, 0.0])
    p.add_argument("--tag-size", type=float, default=0.3)
    p.add_argument("--pos-std-cam", type=float, nargs=3, default=[0.01, 0.02, 0.03])
    p.add_argument("--yaw-std", type=float, default=0.05)
    p.add_argument("--state-delay", type=float, default=0.0, help="send no vehicle state for this long")
    p.add_argument("--quaternion", action="store_true", help="also send ATTITUDE_QUATERNION")
    p.add_argument("--timeout", type=float, default=20.0)
    a = p.parse_args()
    peer = Peer(a)
    try:
        rc = peer.run()
    except Fail as e:
        print(f"FAIL: {e}", flush=True)
        return 1
    summary = {
        "targets": peer.targets,
        "heartbeats": len(peer.heartbeats),
        "statuses": sorted({hb[2] for hb in peer.heartbeats}),
        "timesync_answered_by_bridge": peer.answered,
        "bridge_requests_answered": peer.their_requests,
        "peer_minus_bridge_offset_s": peer.offset_estimate(),
        "max_xyz_err_m": peer.max_err["xyz"],
    }
    if rc != 0:
        print(f"INCOMPLETE {json.dumps(summary)}", flush=True)
        return rc
    print(f"RESULT {json.dumps(summary)}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
