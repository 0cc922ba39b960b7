#!/usr/bin/env python3
"""OpenCV's calibrateCamera on a camera-calibration run directory (docs/run-directory.md): the independent bar.

Reads RUN/run.toml ([chessboard] cols, rows, square_m) and RUN/frames.csv, finds corners with
findChessboardCorners + cornerSubPix (11x11, the usual tutorial settings), calibrates with the
default 5-coefficient model (k1 k2 p1 p2 k3, skew 0), and prints one JSON object:
{"views": n, "rms": px, "fx":…, "fy":…, "cx":…, "cy":…, "dist": [k1,k2,p1,p2,k3], "used": [frame…]}
OpenCV's pixel convention (top-left pixel centre at (0, 0)) is ours (docs/conventions.md).
"""
import csv
import json
import os
import sys

try:
    import tomllib
except ImportError:  # Python < 3.11
    import tomli as tomllib

import cv2
import numpy as np

WIN = int(os.environ.get("CRHF_SUBPIX_WIN", "5"))


def main():
    run = sys.argv[1]
    with open(os.path.join(run, "run.toml"), "rb") as f:
        meta = tomllib.load(f)
    board = meta["chessboard"]
    cols, rows, s = int(board["cols"]), int(board["rows"]), float(board["square_m"])
    obj = np.zeros((cols * rows, 3), np.float32)
    obj[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * s
    objs, imgs, used = [], [], []
    size = None
    with open(os.path.join(run, "frames.csv")) as f:
        for row in csv.DictReader(f):
            img = cv2.imread(os.path.join(run, row["file"]), cv2.IMREAD_GRAYSCALE)
            size = img.shape[::-1]
            ok, corners = cv2.findChessboardCorners(
                img, (cols, rows), cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
            )
            if not ok:
                continue
            crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-4)
            corners = cv2.cornerSubPix(img, corners, (WIN, WIN), (-1, -1), crit)
            objs.append(obj)
            imgs.append(corners)
            used.append(int(row["frame"]))
    if len(objs) < 3:
        print(json.dumps({"views": len(objs), "error": "too few views"}))
        return 1
    rms, k, dist, _, _ = cv2.calibrateCamera(objs, imgs, size, None, None)
    d = dist.ravel().tolist() + [0.0] * 5
    print(
        json.dumps(
            {
                "views": len(objs),
                "rms": rms,
                "fx": k[0, 0],
                "fy": k[1, 1],
                "cx": k[0, 2],
                "cy": k[1, 2],
                "dist": d[:5],
                "used": used,
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
