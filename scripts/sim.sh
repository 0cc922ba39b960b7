#!/usr/bin/env bash
# Run the simulated bench end to end (`crhf sim`), installing what is missing first.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec cargo run --release -p crhf-cli --bin crhf -- sim "$@"
