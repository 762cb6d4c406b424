#!/usr/bin/env bash
# Create .venv and install smartedge into it (idempotent; quick when nothing changed).
# Usage: scripts/setup.sh [extra]   — extra "test" also installs the test tools.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if ! "$PY" -c 'import sys; sys.exit(sys.version_info < (3, 11))'; then
  echo "smartedge needs Python ≥ 3.11 (found $("$PY" --version 2>&1)); set PYTHON=…" >&2
  exit 1
fi
[ -x .venv/bin/python ] || "$PY" -m venv .venv
spec="."
[ "${1:-}" = "test" ] && spec=".[test]"
stamp=".venv/.installed-${1:-base}"
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
  .venv/bin/python -m pip install --quiet --upgrade pip
  .venv/bin/python -m pip install --quiet -e "$spec"
  touch "$stamp"
fi
# The backend's numba kernels compile on first import and are cached beside their sources: build
# them here (about 30 s once, 1 s when cached), not in the first server start, which would spend
# that time before it answers its health check.
echo "setup: loading the backend's kernels (compiled on the first run or after a change, about 30 s; 1 s cached) …" >&2
.venv/bin/python -c "import server.fusion.pipeline, server.mapping.raytrace"
