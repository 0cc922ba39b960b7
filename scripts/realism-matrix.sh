#!/usr/bin/env bash
# The realistic bench with and without each of its later imperfections (docs/fusion.md, "The
# realistic bench"): `crhf sim --offline` (camera calibration, ToF calibration, a synthetic
# flight, replay, accuracy against the simulator's truth) once per row; prints each row's table.
# Usage: scripts/realism-matrix.sh [OUT_DIR] [DURATION_S] (default realism-matrix, 30).
set -euo pipefail
out=${1:-realism-matrix}
dur=${2:-30}
crhf=${CRHF:-target/debug/crhf}
mkdir -p "$out"
row() {
  local name=$1; shift
  "$crhf" sim --offline --force --duration "$dur" --out "$out/$name" "$@" >"$out/$name.log" 2>&1
  echo "== $name: $*"
  cat "$out/$name/report.txt"
}
none=(--footprint-deg 0 --exposure-drift 0 --camera-stamp-lag-ms 0)
row before "${none[@]}"
row footprint --exposure-drift 0 --camera-stamp-lag-ms 0
row exposure --footprint-deg 0 --camera-stamp-lag-ms 0
row stamp-uncorrected --footprint-deg 0 --exposure-drift 0 --camera-timestamp-offset-ms 0
row all
row all-stamp-uncorrected --camera-timestamp-offset-ms 0
