#!/usr/bin/env bash
# Set up (first run only) and run every gate: ruff, then the test suite (warnings are errors).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh test
tests/e2e/setup.sh  # chromium + playwright-core for the browser tests
.venv/bin/ruff check .
set +e
.venv/bin/python -m pytest "$@"
rc=$?
set -e
# pytest exits 5 when it collected nothing: that is a broken suite, not a pass.
[ $rc -eq 5 ] && echo "no tests were collected" >&2
exit $rc
