#!/usr/bin/env bash
# Creates .venv and installs lap-vehicle (editable) with its test extras, once; re-runs the
# install only when pyproject.toml changed. Needs python3 >= 3.11, pip and gcc (the base image).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if ! "$PY" -c 'import sys; sys.exit(sys.version_info < (3, 11))'; then
  echo "lap-vehicle needs Python 3.11 or later; $PY is $("$PY" --version 2>&1)" >&2
  exit 1
fi
if [ ! -x .venv/bin/python ]; then
  echo "bootstrap: creating .venv"
  "$PY" -m venv .venv
fi
stamp=.venv/.lap-installed
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
  # The install needs about 8 GiB: the venv is 5.7 GiB (torch from the index is the CUDA build)
  # and pip unpacks the wheels in TMPDIR first. Say so up front, not as pip's "No space left".
  need_kib=$((8 * 1024 * 1024))
  for dir in . "${TMPDIR:-/tmp}"; do
    free_kib=$(df -Pk "$dir" | awk 'NR == 2 {print $4}')
    if [ "${free_kib:-0}" -lt "$need_kib" ]; then
      echo "bootstrap: only $((free_kib / 1024 / 1024)) GiB free on the file system of $(cd "$dir" && pwd);" \
           "installing lap-vehicle needs about 8 GiB (torch). Free some space (an old clone's .venv is" \
           "about 5.7 GiB) and run this again." >&2
      exit 1
    fi
  done
  echo "bootstrap: installing lap-vehicle and its dependencies into .venv (torch is large: a few minutes on a cold cache)"
  .venv/bin/python -m pip install --quiet --upgrade pip
  .venv/bin/python -m pip install --quiet -e '.[test]'
  touch "$stamp"
fi
