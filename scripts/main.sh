#!/usr/bin/env bash
# Install clbench's core (no extras: the main job needs none) and run the main job.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
. .venv/bin/activate
clbench run --method pgpl --seq peg,door --seed 0 "$@"
