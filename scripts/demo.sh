#!/usr/bin/env bash
# Fresh-machine set-up + the main job on the embedded default: creates .venv, installs capfit,
# fits the built-in synthetic humanoid and prints where the output went. No Redis, no network
# beyond the package registries used by the install.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${CAPFIT_VENV:-.venv}
if [ ! -x "$VENV/bin/python" ]; then
  python3 -m venv "$VENV"
fi
"$VENV/bin/python" -m pip install -q --upgrade pip >/dev/null
"$VENV/bin/python" -m pip install -q -e .
# The QA dashboard's browser library (three.js, for `capfit serve` at /qa), from the npm
# registry -- served from node_modules, never from a CDN. Optional: without npm the dashboard
# works, but without its 3D view.
if command -v npm >/dev/null 2>&1; then
  (cd worker/qa_web && npm ci --no-audit --no-fund --loglevel=error >/dev/null) \
    || echo "warning: npm ci failed in worker/qa_web: the dashboard has no 3D view" >&2
fi
exec "$VENV/bin/capfit" demo -o "${1:-capfit-out}"
