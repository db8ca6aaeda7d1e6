#!/usr/bin/env bash
# Install everything the tests need (into .venv) and run the suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
. .venv/bin/activate
export XDG_CONFIG_HOME="${XDG_CONFIG_HOME:-$(mktemp -d)}" XDG_DATA_HOME="${XDG_DATA_HOME:-$(mktemp -d)}"
python -m pytest "$@"
