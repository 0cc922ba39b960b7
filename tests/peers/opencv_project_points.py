#!/usr/bin/env python3
"""OpenCV's projectPoints as the independent reference for the renderer's lens (hw-mocks render/lens.rs).

Reads from stdin: one line "fx fy cx cy k1 k2 p1 p2 k3", then one camera-frame point "X Y Z"
per line; prints one line "u v" per point, cv2.projectPoints with rvec = tvec = 0.
Pixels: OpenCV's convention, the top-left pixel centre at (0, 0) (docs/conventions.md).
"""
import sys

import cv2
import numpy as np


def main():
    lines = [l.split() for l in sys.stdin.read().splitlines() if l.strip()]
    fx, fy, cx, cy, k1, k2, p1, p2, k3 = map(float, lines[0])
    pts = np.array([[float(v) for v in l] for l in lines[1:]], np.float64).reshape(-1, 1, 3)
    k = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], np.float64)
    dist = np.array([k1, k2, p1, p2, k3], np.float64)
    img, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), k, dist)
    for u, v in img.reshape(-1, 2):
        print("%.12f %.12f" % (u, v))
    return 0


if __name__ == "__main__":
    sys.exit(main())
