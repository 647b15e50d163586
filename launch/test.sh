#!/usr/bin/env bash
# The test command of the README: sets up (if needed) and runs the whole suite.
# pytest's exit code 5 (no tests collected) is turned into a failure.
set -uo pipefail
cd "$(dirname "$0")/.."
bash launch/setup.sh || exit 1
# One worker per core (at most 4), whole files per worker: most of a test's time is XLA
# compilation, which uses one core.
.venv/bin/python -m pytest -q -n auto --maxprocesses 4 --dist loadfile tests "$@"
rc=$?
if [ "$rc" -eq 5 ]; then
  echo "no tests were collected: failing" >&2
  exit 1
fi
exit "$rc"
