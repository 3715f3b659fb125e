#!/usr/bin/env bash
# Set up a venv (if needed), start the services the tests need, run lint + type checks + tests.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${CAPFIT_VENV:-.venv}
if [ ! -x "$VENV/bin/python" ]; then
  python3 -m venv "$VENV"
fi
"$VENV/bin/python" -m pip install -q --upgrade pip >/dev/null
"$VENV/bin/python" -m pip install -q -e '.[dev]'
"$VENV/bin/ruff" check worker tests bench
"$VENV/bin/mypy"
"$VENV/bin/python" -m pytest -q "$@"
