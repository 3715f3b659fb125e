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
exec "$VENV/bin/capfit" demo -o "${1:-capfit-out}"
