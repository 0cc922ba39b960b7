#!/usr/bin/env bash
# Install what a fresh Debian machine with Rust lacks: libapriltag-dev, pkg-config, and
# libclang-dev + linux-libc-dev (bindgen generates the V4L2 bindings of v4l2-sys-mit from
# <linux/videodev2.h> through libclang at build time) (apt), and the Python peers the tests use
# (pymavlink, SciPy, OpenCV headless, mcap readers, websockets). Idempotent.
set -euo pipefail
need_apt=()
dpkg -s libapriltag-dev >/dev/null 2>&1 || need_apt+=(libapriltag-dev)
command -v pkg-config >/dev/null 2>&1 || need_apt+=(pkg-config)
dpkg -s libclang-dev >/dev/null 2>&1 || need_apt+=(libclang-dev)
[ -e /usr/include/linux/videodev2.h ] || need_apt+=(linux-libc-dev)
if [ ${#need_apt[@]} -gt 0 ]; then
  SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  echo "setup: apt-get install ${need_apt[*]}"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need_apt[@]}"
fi
if [ "${1:-}" = "--python" ]; then
  py=python3
  missing=()
  $py -c 'import pymavlink' 2>/dev/null || missing+=(pymavlink)
  $py -c 'import scipy' 2>/dev/null || missing+=(scipy)
  $py -c 'import numpy' 2>/dev/null || missing+=(numpy)
  $py -c 'import cv2' 2>/dev/null || missing+=(opencv-python-headless)
  # The MCAP export and live-view tests' independent readers.
  $py -c 'import mcap' 2>/dev/null || missing+=(mcap)
  $py -c 'import mcap_protobuf' 2>/dev/null || missing+=(mcap-protobuf-support)
  $py -c 'import websockets' 2>/dev/null || missing+=(websockets)
  $py -c 'import yaml' 2>/dev/null || missing+=(pyyaml)
  if [ ${#missing[@]} -gt 0 ]; then
    echo "setup: pip install ${missing[*]}"
    $py -m pip install -q --disable-pip-version-check "${missing[@]}"
  fi
fi
