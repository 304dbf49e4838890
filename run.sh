#!/usr/bin/env bash
# The main job on the built-in defaults. Sets up .venv on first use.
set -euo pipefail
cd "$(dirname "$0")"
bash scripts/bootstrap.sh
exec .venv/bin/lap-bus-demo "$@"
