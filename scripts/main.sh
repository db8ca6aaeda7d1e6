#!/usr/bin/env bash
# Install everything and run the main job.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
. .venv/bin/activate
clbench run --method finetune --seq pendulum --seed 0 "$@"
