#!/usr/bin/env python3
"""An independent renderer of run directories (docs/run-directory.md, SPEC §5 layout): none of
our crates, none of hw-mocks. A held-out scene as a lab would record it.

    independent_scene.py OUT --kind tof_calibration|flight [options]

- Camera: OpenCV's pinhole + Brown–Conrady lens (cv2.projectPoints is the reference; each pixel's
  ray is cv2.undistortPoints iterated to convergence, checked by reprojecting through
  cv2.projectPoints). Pixel (0, 0) is the top-left pixel's centre. Each pixel is the mean
  of SS × SS rays over its area (anti-aliasing), then Gaussian noise, 8-bit.
- Tag: tag36h11 as the AprilTag C library draws it (`apriltag_to_image` through ctypes on
  Debian's libapriltag.so.3): 10 × 10 cells, the black border square of 8 cells = size_m; tag
  frame x right / y down as the image prints it, z into the deck.
- Rig: run.toml lists the sensors as drawn (±0.097 m at 45°, no dir); the truth moves each
  sensor `--shift-mm` off its place and tilts its beam `--tilt-deg` off the optical axis, in
  seeded directions, and no file says so.
- ToF: the range along the true beam to the deck plane (the tag's, or the floor's), Gaussian
  noise `--sigma-mm`, quantised to `--quantum-mm`, at `--tof-hz` per sensor (phases staggered),
  stamped `--latency-ms` ± `--jitter-ms` after it was measured (byte arrival).
- tof_calibration: a flat grey floor with the four colour pads centred where the true beams
  touch it, the camera rising `--from-m` → `--to-m` in `--steps` rest-to-rest moves.
- flight: a cluttered deck (random grey squares, a white margin round the tag) heaving ± 8 cm at
  0.25 Hz, rolling, pitching and yawing a few degrees, `--height-m` below the camera; with
  `--occlude START,END` a grey board covers the tag over that time (the ranges still see the deck).

Writes run.toml, frames.csv, frames/*.png, ranges.csv and truth.csv (the tag's or the floor's
pose in the camera frame at each frame's time), and prints one JSON line with the true rig.
"""
import argparse
import ctypes
import ctypes.util
import json
import math
import os
import sys

import cv2
import numpy as np

COLOURS = [("blue", (0, 0, 230)), ("green", (0, 200, 0)), ("yellow", (235, 235, 0)), ("red", (230, 0, 0))]
DRAWN = 0.137 / math.sqrt(2.0)  # ±0.0969 m: four sensors at 45° on a 0.137 m radius


class Family(ctypes.Structure):
    _fields_ = [
        ("ncodes", ctypes.c_uint32),
        ("codes", ctypes.POINTER(ctypes.c_uint64)),
        ("width_at_border", ctypes.c_int),
        ("total_width", ctypes.c_int),
        ("reversed_border", ctypes.c_bool),
        ("nbits", ctypes.c_uint32),
        ("bit_x", ctypes.POINTER(ctypes.c_uint32)),
        ("bit_y", ctypes.POINTER(ctypes.c_uint32)),
        ("h", ctypes.c_uint32),
        ("name", ctypes.c_char_p),
        ("impl", ctypes.c_void_p),
    ]


class ImageU8(ctypes.Structure):
    _fields_ = [
        ("width", ctypes.c_int32),
        ("height", ctypes.c_int32),
        ("stride", ctypes.c_int32),
        ("buf", ctypes.POINTER(ctypes.c_uint8)),
    ]


def library_tag(tag_id):
    """The tag's cells as the C library draws them (0 black, 255 white), and the border width."""
    name = ctypes.util.find_library("apriltag") or "libapriltag.so.3"
    lib = ctypes.CDLL(name)
    lib.tag36h11_create.restype = ctypes.POINTER(Family)
    lib.apriltag_to_image.restype = ctypes.POINTER(ImageU8)
    lib.apriltag_to_image.argtypes = [ctypes.POINTER(Family), ctypes.c_int]
    fam = lib.tag36h11_create()
    im = lib.apriltag_to_image(fam, tag_id).contents
    cells = np.array(
        [[im.buf[r * im.stride + c] for c in range(im.width)] for r in range(im.height)], np.uint8
    )
    return cells, fam.contents.width_at_border


def rot(roll, pitch, yaw):
    """R = Rz(yaw) Ry(pitch) Rx(roll) (docs/conventions.md)."""
    cr, sr, cp, sp, cy, sy = map(float, (math.cos(roll), math.sin(roll), math.cos(pitch),
                                        math.sin(pitch), math.cos(yaw), math.sin(yaw)))
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1.0]])
    ry = np.array([[cp, 0, sp], [0, 1.0, 0], [-sp, 0, cp]])
    rx = np.array([[1.0, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return rz @ ry @ rx


def quat_wxyz(r):
    """Hamilton (w, x, y, z) of a rotation matrix, w ≥ 0."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(r).as_quat()
    q = np.array([w, x, y, z])
    return q if q[0] >= 0 else -q


def pixel_rays(w, h, k, d, ss):
    """Unit-z rays (x, y, 1) of SS × SS sub-pixel samples of every pixel (H·W·SS² × 3), and the
    worst reprojection error (px) of the rays through cv2.projectPoints."""
    offs = (np.arange(ss) + 0.5) / ss - 0.5
    u = np.arange(w)[None, :, None, None] + offs[None, None, None, :]
    v = np.arange(h)[:, None, None, None] + offs[None, None, :, None]
    uu = np.broadcast_to(u, (h, w, ss, ss)).reshape(-1)
    vv = np.broadcast_to(v, (h, w, ss, ss)).reshape(-1)
    pix = np.stack([uu, vv], axis=1).astype(np.float64)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-15)
    xy = cv2.undistortPoints(pix.reshape(-1, 1, 2), k, d, None, None, None, crit).reshape(-1, 2)
    rays = np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1)
    step = max(1, rays.shape[0] // 20000)
    back, _ = cv2.projectPoints(rays[::step].reshape(-1, 1, 3), np.zeros(3), np.zeros(3), k, d)
    err = np.abs(back.reshape(-1, 2) - pix[::step]).max()
    # float32 from here: 1e-7 of 1.5 m is 0.15 µm on the deck, far below a pixel's footprint.
    return rays.astype(np.float32), float(err)


def true_rig(seed, shift_mm, tilt_deg):
    """Drawn (x, y), true origins (3) and unit beams of the four sensors."""
    rng = np.random.default_rng(seed + 7919)
    drawn = [(DRAWN, -DRAWN), (DRAWN, DRAWN), (-DRAWN, DRAWN), (-DRAWN, -DRAWN)]
    origins, beams = [], []
    for x, y in drawn:
        a = rng.uniform(0, 2 * math.pi)
        origins.append(np.array([x + shift_mm * 1e-3 * math.cos(a), y + shift_mm * 1e-3 * math.sin(a), 0.0]))
        b = rng.uniform(0, 2 * math.pi)
        t = math.radians(tilt_deg)
        beams.append(np.array([math.sin(t) * math.cos(b), math.sin(t) * math.sin(b), math.cos(t)]))
    return drawn, origins, beams


def along_beam(o, b, r, t):
    """Distance along beam b from o to the plane through t with normal r[:, 2]."""
    n = r[:, 2]
    return float(n @ (t - o)) / float(n @ b)


def smoothstep(x):
    x = min(max(x, 0.0), 1.0)
    return x * x * (3 - 2 * x)


def calibration_pose(t, a):
    """Floor → camera: level, `h` below the camera, rising in rest-to-rest steps."""
    share = min(max(t / a.duration_s, 0.0), 1.0) * a.steps
    i = min(int(share), a.steps - 1)
    frac = smoothstep((share - i) / 0.6)
    h = a.from_m + (a.to_m - a.from_m) * (i + frac) / a.steps
    return np.eye(3), np.array([0.0, 0.0, h])


def flight_pose(t, a):
    """Tag → camera on a heaving, tilting, yawing deck."""
    r = rot(
        math.radians(3.0) * math.sin(1.1 * t),
        math.radians(2.5) * math.sin(0.8 * t + 0.5),
        math.radians(10.0 + 5.0 * math.sin(0.3 * t)),
    )
    p = np.array([
        a.deck_x_m + 0.03 * math.sin(0.7 * t),
        a.deck_y_m + 0.02 * math.sin(0.9 * t + 1.0),
        a.height_m + 0.08 * math.sin(2 * math.pi * 0.25 * t),
    ])
    return r, p


def hash01(i, j, salt):
    """A deterministic value in [0, 1) per integer cell."""
    h = (i.astype(np.int64) * 73856093) ^ (j.astype(np.int64) * 19349663) ^ salt
    h = (h ^ (h >> 13)) * 1274126177
    return ((h ^ (h >> 16)) & 0xFFFF) / 65536.0


def shade_flight(q, a, cells, border, covered=False):
    """Grey level of deck points q (N × 2, tag frame metres); `covered`: a grey board lies on
    the tag and its margin."""
    cell = a.size_m / border
    half = cells.shape[0] / 2.0
    ci = np.floor(q[:, 0] / cell + half).astype(np.int64)
    cj = np.floor(q[:, 1] / cell + half).astype(np.int64)
    inside = (ci >= 0) & (ci < cells.shape[1]) & (cj >= 0) & (cj < cells.shape[0])
    out = np.full(q.shape[0], 225.0)
    tag = cells[np.clip(cj, 0, cells.shape[0] - 1), np.clip(ci, 0, cells.shape[1] - 1)]
    out[inside] = np.where(tag[inside] > 127, 225.0, 25.0)
    quiet = half * cell + a.margin_m
    far = np.maximum(np.abs(q[:, 0]), np.abs(q[:, 1])) > quiet
    if a.clutter:
        s = 0.035
        i, j = np.floor(q[:, 0] / s), np.floor(q[:, 1] / s)
        v = hash01(i, j, 0x5EED)
        # squares of random grey, some of them with a darker inner square
        inner = (np.abs(q[:, 0] / s - i - 0.5) < 0.25) & (np.abs(q[:, 1] / s - j - 0.5) < 0.25)
        g = 40 + 180 * v
        g = np.where(inner & (hash01(i, j, 0xA11) > 0.6), g * 0.4, g)
        out[far] = g[far]
    else:
        out[far] = 140.0
    if covered:
        out[~far] = 90.0
    return out


def deck_points(rays, r, t):
    """Where each ray meets the plane through t with normal r[:, 2], in the plane's frame
    (x, y metres; N × 2): q = Rᵀ (s·ray − t)."""
    r32, t32 = r.astype(np.float32), t.astype(np.float32)
    s = np.float32(r32[:, 2] @ t32) / (rays @ r32[:, 2])
    q = (rays * s[:, None]) @ r32[:, :2] - (t32 @ r32[:, :2])
    return q.astype(np.float64)


def render(rays, r, t, shade, w, h, ss, rng, noise):
    """The image of the plane (pose r, t) seen along `rays`, shaded by `shade(q)`."""
    g = shade(deck_points(rays, r, t))
    g = g.reshape(h, w, ss * ss, *g.shape[1:]).mean(axis=2)
    g = g + rng.normal(0.0, noise, g.shape)
    return np.clip(np.rint(g), 0, 255).astype(np.uint8)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("out")
    ap.add_argument("--kind", choices=["tof_calibration", "flight"], required=True)
    ap.add_argument("--size", default="800x600")
    ap.add_argument("--fx", type=float, default=0.0, help="0: 0.78 × width")
    ap.add_argument("--distortion", default="-0.12,0.05,0.0006,-0.0004,-0.01")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--rate", type=float, default=20.0)
    ap.add_argument("--duration-s", type=float, default=10.0)
    ap.add_argument("--tof-hz", type=float, default=100.0)
    ap.add_argument("--latency-ms", type=float, default=0.0)
    ap.add_argument("--jitter-ms", type=float, default=0.0)
    ap.add_argument("--sigma-mm", type=float, default=0.0)
    ap.add_argument("--quantum-mm", type=float, default=1.0)
    ap.add_argument("--shift-mm", type=float, default=0.0)
    ap.add_argument("--tilt-deg", type=float, default=0.0)
    ap.add_argument("--from-m", type=float, default=0.3)
    ap.add_argument("--to-m", type=float, default=2.0)
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--height-m", type=float, default=1.5)
    ap.add_argument("--deck-x-m", type=float, default=0.02)
    ap.add_argument("--deck-y-m", type=float, default=-0.015)
    ap.add_argument("--size-m", type=float, default=0.2)
    ap.add_argument("--tag-id", type=int, default=3)
    ap.add_argument("--margin-m", type=float, default=0.01)
    ap.add_argument("--pad-radius-m", type=float, default=0.03)
    ap.add_argument("--clutter", action="store_true")
    ap.add_argument("--occlude", default="", help="START,END s: a cover over the tag then")
    ap.add_argument("--ss", type=int, default=2, help="sub-pixel samples per axis")
    ap.add_argument("--noise", type=float, default=2.0, help="grey-level noise σ")
    a = ap.parse_args()

    w, h = (int(v) for v in a.size.lower().split("x"))
    fx = a.fx if a.fx > 0 else 0.78 * w
    k = np.array([[fx, 0, w / 2 - 0.5 + 1.7], [0, fx * 0.9987, h / 2 - 0.5 - 2.3], [0, 0, 1.0]])
    d = np.array([float(v) for v in a.distortion.split(",")])
    rays, reproj = pixel_rays(w, h, k, d, a.ss)
    if reproj > 1e-3:
        sys.exit(f"rays do not reproject through cv2.projectPoints: {reproj} px")
    drawn, origins, beams = true_rig(a.seed, a.shift_mm, a.tilt_deg)
    cells, border = library_tag(a.tag_id)
    rng = np.random.default_rng(a.seed)
    occlude = [float(v) for v in a.occlude.split(",")] if a.occlude else []
    pose = calibration_pose if a.kind == "tof_calibration" else flight_pose

    os.makedirs(os.path.join(a.out, "frames"), exist_ok=True)
    frames, truth = [], []
    nframes = int(math.floor(a.duration_s * a.rate + 1e-9)) + 1
    for f in range(nframes):
        t = f / a.rate
        r, p = pose(t, a)
        if a.kind == "flight":
            cov = bool(occlude) and occlude[0] <= t < occlude[1]
            img = render(rays, r, p, lambda q: shade_flight(q, a, cells, border, cov), w, h, a.ss, rng, a.noise)
        else:
            centres = [o + along_beam(o, b, r, p) * b for o, b in zip(origins, beams)]

            def shade(q, centres=centres):
                out = np.full((q.shape[0], 3), 128.0)
                out += (hash01(np.floor(q[:, 0] / 0.05), np.floor(q[:, 1] / 0.05), 0xF100) * 16 - 8)[:, None]
                for (name, rgb), c in zip(COLOURS, centres):
                    # the floor is level (R = I): floor-frame (x, y) = camera (x, y) − p
                    on = (q[:, 0] - (c[0] - p[0])) ** 2 + (q[:, 1] - (c[1] - p[1])) ** 2 <= a.pad_radius_m ** 2
                    out[on] = rgb
                return out

            img = render(rays, r, p, shade, w, h, a.ss, rng, a.noise)[:, :, ::-1]  # BGR for cv2
        name = f"frames/{f:06d}.png"
        cv2.imwrite(os.path.join(a.out, name), img)
        frames.append(f"{f},{t:.6f},{name}")
        qw, qx, qy, qz = quat_wxyz(r)
        truth.append(f"{t:.6f},{p[0]:.9f},{p[1]:.9f},{p[2]:.9f},{qw:.12f},{qx:.12f},{qy:.12f},{qz:.12f}")

    readings = []
    period = 1.0 / a.tof_hz
    for i, (o, b) in enumerate(zip(origins, beams)):
        m = 0
        while True:
            tm = m * period + (i + 0.5) * period / 4
            if tm > a.duration_s:
                break
            r, p = pose(tm, a)
            dist = along_beam(o, b, r, p) + rng.normal(0.0, a.sigma_mm * 1e-3)
            if a.quantum_mm > 0:
                dist = round(dist / (a.quantum_mm * 1e-3)) * a.quantum_mm * 1e-3
            late = a.latency_ms + (rng.uniform(-a.jitter_ms, a.jitter_ms) if a.jitter_ms > 0 else 0.0)
            readings.append((tm + late * 1e-3, i + 1, dist))
            m += 1
    readings.sort()

    cam = "\n".join([
        "[camera]", f"width = {w}", f"height = {h}", f"fx = {float(k[0, 0])!r}", f"fy = {float(k[1, 1])!r}",
        f"cx = {float(k[0, 2])!r}", f"cy = {float(k[1, 2])!r}", "distortion = [" + ", ".join(repr(float(v)) for v in d) + "]",
    ])
    sensors = ",\n".join(
        f'  {{ x = {x!r}, y = {y!r}, color = "{c[0]}" }}' for (x, y), c in zip(drawn, COLOURS)
    )
    with open(os.path.join(a.out, "run.toml"), "w") as fh:
        fh.write(cam + "\n\n[tag]\nfamily = \"tag36h11\"\n" + f"id = {a.tag_id}\nsize_m = {a.size_m!r}\n\n")
        fh.write("[rig]\nsensors = [\n" + sensors + ",\n]\n\n" + f"[run]\nkind = \"{a.kind}\"\n")
    with open(os.path.join(a.out, "frames.csv"), "w") as fh:
        fh.write("frame,t_s,file\n" + "\n".join(frames) + "\n")
    with open(os.path.join(a.out, "truth.csv"), "w") as fh:
        fh.write("t_s,x_m,y_m,z_m,qw,qx,qy,qz\n" + "\n".join(truth) + "\n")
    with open(os.path.join(a.out, "ranges.csv"), "w") as fh:
        fh.write("t_s,sensor,d_m,strength\n")
        for t, s, dist in readings:
            fh.write(f"{t:.6f},{s},{dist:.6f},1000\n")
    print(json.dumps({
        "frames": nframes, "readings": len(readings), "reprojection_px": reproj,
        "origins": [o.tolist() for o in origins], "beams": [b.tolist() for b in beams],
    }))
    return 0


if __name__ == "__main__":
    sys.exit(main())
