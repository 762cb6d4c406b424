#!/usr/bin/env bash
# Set up (first run only) and start the demo: backend, 3D view and simulated sensors.
# Extra arguments go to `smartedge demo` (see `.venv/bin/smartedge demo --help`).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
exec .venv/bin/smartedge demo "$@"
