#!/usr/bin/env python3
"""OpenCV on a camera-calibration run directory of real photographs (tests/fixtures/chessboard-real/).

Usage: opencv_chessboard_real.py RUN                 corners of every frame OpenCV finds
       opencv_chessboard_real.py FIXTURE --make-run OUT [--drop F,…]
                                                     a run directory from a fixture of JPEGs
       opencv_chessboard_real.py RUN --calibrate F,… calibrateCamera on those frames' SB corners
       opencv_chessboard_real.py RUN --calibrate-given  calibrateCamera on corners read from stdin

Corners: one line per frame and finder, "classic FRAME x0 y0 x1 y1 …" for findChessboardCorners
(adaptive threshold, normalised image) + cornerSubPix (5x5), and "sb FRAME x0 y0 …" for
findChessboardCornersSB with CALIB_CB_ACCURACY | CALIB_CB_EXHAUSTIVE | CALIB_CB_NORMALIZE_IMAGE,
OpenCV's most accurate corners. Calibration: one line "calib VIEWS RMS FX FY CX CY" from the SB
corners of the frames named, and "calib_classic …" likewise from the classic corners (each only
when that finder finds every frame named, an error when neither finds one); default
5-coefficient model (k1 k2 p1 p2 k3, skew 0). --calibrate-given reads one line per view,
"FRAME x0 y0 x1 y1 …" (board order), and prints "calib_given VIEWS RMS FX FY CX CY": OpenCV's
calibration of someone else's corners (ours), to tell corner differences from calibration ones.
OpenCV's pixel convention (top-left pixel centre at (0, 0)) is ours (docs/conventions.md).
--make-run writes OUT/run.toml and OUT/frames.csv as FIXTURE has them (less the frames --drop
names) and each frame's PNG, decoded to 8-bit gray from FIXTURE/jpg/<stem>.jpg, the original
photograph; a photograph larger than run.toml's [camera] size is cropped to it at the bottom and
right (pixel coordinates unchanged).
"""
import csv
import os
import sys

try:
    import tomllib
except ImportError:  # Python < 3.11
    import tomli as tomllib

import cv2
import numpy as np

SB_FLAGS = cv2.CALIB_CB_ACCURACY | cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_NORMALIZE_IMAGE


def load(run):
    with open(os.path.join(run, "run.toml"), "rb") as f:
        meta = tomllib.load(f)
    board = meta["chessboard"]
    frames = []
    with open(os.path.join(run, "frames.csv")) as f:
        for row in csv.DictReader(f):
            frames.append((int(row["frame"]), os.path.join(run, row["file"])))
    return int(board["cols"]), int(board["rows"]), float(board["square_m"]), frames


def classic_corners(img, cols, rows):
    """findChessboardCorners + cornerSubPix (11x11 window), the tutorial's classic finder."""
    ok, corners = cv2.findChessboardCorners(
        img, (cols, rows), cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    )
    if not ok:
        return False, None
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-4)
    return True, cv2.cornerSubPix(img, corners, (5, 5), (-1, -1), crit)


def fmt(kind, frame, corners):
    return kind + " " + str(frame) + " " + " ".join("%.4f %.4f" % (x, y) for x, y in corners.reshape(-1, 2))


def make_run(fixture, out, drop):
    """The run directory of a fixture that keeps its photographs as the published JPEGs."""
    with open(os.path.join(fixture, "run.toml"), "rb") as f:
        cam = tomllib.load(f)["camera"]
    w, h = int(cam["width"]), int(cam["height"])
    os.makedirs(os.path.join(out, "frames"), exist_ok=True)
    with open(os.path.join(fixture, "run.toml"), "rb") as f, open(os.path.join(out, "run.toml"), "wb") as g:
        g.write(f.read())
    with open(os.path.join(fixture, "frames.csv")) as f:
        rows = list(csv.DictReader(f))
    with open(os.path.join(out, "frames.csv"), "w", newline="") as g:
        wr = csv.writer(g, lineterminator="\n")
        wr.writerow(["frame", "t_s", "file"])
        for row in rows:
            if int(row["frame"]) in drop:
                continue
            stem = os.path.splitext(os.path.basename(row["file"]))[0]
            src = os.path.join(fixture, "jpg", stem + ".jpg")
            img = cv2.imread(src, cv2.IMREAD_GRAYSCALE)
            if img is None:
                print("error: cannot read %s" % src)
                return 1
            if img.shape[0] < h or img.shape[1] < w:
                print("error: %s is %dx%d, smaller than %dx%d" % (src, img.shape[1], img.shape[0], w, h))
                return 1
            cv2.imwrite(os.path.join(out, row["file"]), img[:h, :w])
            wr.writerow([row["frame"], row["t_s"], row["file"]])
    return 0


def main():
    run = sys.argv[1]
    if len(sys.argv) > 3 and sys.argv[2] == "--make-run":
        drop = set()
        if len(sys.argv) > 5 and sys.argv[4] == "--drop":
            drop = {int(v) for v in sys.argv[5].split(",") if v}
        return make_run(run, sys.argv[3], drop)
    cols, rows, s, frames = load(run)
    obj = np.zeros((cols * rows, 3), np.float32)
    obj[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * s
    if len(sys.argv) > 2 and sys.argv[2] == "--calibrate-given":
        views = []
        for n, line in enumerate(sys.stdin, 1):
            v = line.split()
            if not v:
                continue
            pts = np.array([float(x) for x in v[1:]], np.float32).reshape(-1, 1, 2)
            if pts.shape[0] != cols * rows:
                print("error: stdin line %d: %d corners, the board has %d" % (n, pts.shape[0], cols * rows))
                return 1
            views.append(pts)
        if len(views) < 3:
            print("error: %d views" % len(views))
            return 1
        size = cv2.imread(frames[0][1], cv2.IMREAD_GRAYSCALE).shape[::-1]
        rms, k, _, _, _ = cv2.calibrateCamera([obj] * len(views), views, size, None, None)
        print("calib_given %d %.6f %.6f %.6f %.6f %.6f" % (len(views), rms, k[0, 0], k[1, 1], k[0, 2], k[1, 2]))
        return 0
    if len(sys.argv) > 3 and sys.argv[2] == "--calibrate":
        want = {int(v) for v in sys.argv[3].split(",") if v}
        objs, sb, classic, size = [], [], [], None
        for frame, path in frames:
            if frame not in want:
                continue
            img = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
            size = img.shape[::-1]
            ok, corners = cv2.findChessboardCornersSB(img, (cols, rows), SB_FLAGS)
            ok2, corners2 = classic_corners(img, cols, rows)
            if not (ok or ok2):
                print("error: OpenCV finds no board in frame %d" % frame)
                return 1
            objs.append(obj)
            sb.append(corners.astype(np.float32) if ok else None)
            classic.append(corners2 if ok2 else None)
        if len(objs) < 3:
            print("error: %d views" % len(objs))
            return 1
        for kind, imgs in (("calib", sb), ("calib_classic", classic)):
            if any(c is None for c in imgs):
                continue  # that finder misses one of the frames named
            rms, k, _, _, _ = cv2.calibrateCamera(objs, imgs, size, None, None)
            print("%s %d %.6f %.6f %.6f %.6f %.6f" % (kind, len(objs), rms, k[0, 0], k[1, 1], k[0, 2], k[1, 2]))
        return 0
    for frame, path in frames:
        img = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
        ok, corners = classic_corners(img, cols, rows)
        if ok:
            print(fmt("classic", frame, corners))
        ok, corners = cv2.findChessboardCornersSB(img, (cols, rows), SB_FLAGS)
        if ok:
            print(fmt("sb", frame, corners))
    return 0


if __name__ == "__main__":
    sys.exit(main())
