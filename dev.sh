#!/usr/bin/env bash
# Fresh-machine entry points; only Python >= 3.11 is needed.
#   bash dev.sh run   [ewrehab reproduce options]  install into .venv, run the main job (report/)
#   bash dev.sh test  [pytest options]          install with the test extras, run the suite
#   bash dev.sh bench                           install with the dev extras, run the benchmarks
set -euo pipefail
cd "$(dirname "$0")"
PY=${PYTHON:-python3}
VENV=.venv
if [ ! -x "$VENV/bin/python" ]; then
  "$PY" -m venv "$VENV"
  "$VENV/bin/python" -m pip install -q --upgrade pip
fi
cmd=${1:-run}
shift || true
case "$cmd" in
  run)
    "$VENV/bin/python" -m pip install -q -e .
    exec "$VENV/bin/ewrehab" reproduce --out report "$@"
    ;;
  test)
    "$VENV/bin/python" -m pip install -q -e ".[test,dev]"
    exec "$VENV/bin/python" -m pytest -n 2 "$@"
    ;;
  bench)
    "$VENV/bin/python" -m pip install -q -e ".[test,dev]"
    "$VENV/bin/python" bench/sensing.py "$@"
    "$VENV/bin/python" bench/storage.py
    exec "$VENV/bin/python" bench/control.py "$@"
    ;;
  *)
    echo "usage: bash dev.sh run|test|bench [args]" >&2
    exit 2
    ;;
esac
