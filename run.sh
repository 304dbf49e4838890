#!/usr/bin/env bash
# The main job on the built-in defaults: the hardware-in-the-loop rig with the shipped model,
# the built-in `smoke` scenario set and the loopback bus. Sets up .venv on first use.
# Extra arguments go to lap-rig (lap-rig --help).
set -euo pipefail
cd "$(dirname "$0")"
bash scripts/bootstrap.sh
exec .venv/bin/lap-rig "$@"
