#!/usr/bin/env bash
# Install everything the tests need (into .venv) and run the suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh test,ray,metaworld,robosuite
# The leaderboard page is checked in headless Chromium (Debian's package).
if ! command -v chromium >/dev/null 2>&1; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    apt-get update -qq >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null
  else
    echo "scripts/test.sh: chromium is missing; install it (apt-get install chromium)" >&2
  fi
fi
. .venv/bin/activate
export XDG_CONFIG_HOME="${XDG_CONFIG_HOME:-$(mktemp -d)}" XDG_DATA_HOME="${XDG_DATA_HOME:-$(mktemp -d)}"
ruff check .  # lint first: the configuration is in pyproject.toml
python -m pytest "$@"
