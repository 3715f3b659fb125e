#!/usr/bin/env bash
# Set up a venv (if needed), start the services the tests need, run lint + type checks + tests.
#
# Redis: the queue and API tests use $CAPFIT_TEST_REDIS_URL. When it is not given, this script
# starts its own redis-server (AOF on) on a free local port -- installing it with apt-get if it
# is missing -- exports the URL, and stops the server on exit. The exit code is pytest's.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${CAPFIT_VENV:-.venv}
if [ ! -x "$VENV/bin/python" ]; then
  python3 -m venv "$VENV"
fi
"$VENV/bin/python" -m pip install -q --upgrade pip >/dev/null
"$VENV/bin/python" -m pip install -q -e '.[dev]'
# The dashboard's browser libraries and the Khronos glTF-Validator (worker/qa_web/package.json)
# from the npm registry, and Debian's Chromium for the browser tests (driven by Playwright;
# no browser download): installed when missing, as redis-server is below.
if command -v npm >/dev/null 2>&1; then
  (cd worker/qa_web && npm ci --no-audit --no-fund --loglevel=error >/dev/null) \
    || echo "warning: npm ci failed in worker/qa_web: 3D view and validator tests skip" >&2
fi
if ! command -v chromium >/dev/null 2>&1 && command -v apt-get >/dev/null 2>&1; then
  SUDO=""
  if [ "$(id -u)" -ne 0 ] && command -v sudo >/dev/null 2>&1; then SUDO="sudo -n"; fi
  echo "chromium is missing: installing it with apt-get" >&2
  { $SUDO apt-get update -qq && \
    $SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium chromium-driver; } \
    >/dev/null 2>&1 || echo "warning: could not install chromium: the dashboard tests skip" >&2
fi
# tests/test_docker_stack.py builds deploy/Dockerfile and runs the compose stack: it needs a
# Docker engine (Debian's docker.io; the test starts dockerd when none answers and stops it),
# Compose (the plugin, or Debian's v1 docker-compose) and debootstrap (the base image, as Docker
# Hub is out of reach). In CI (CI=true) that test must run, so they are installed when missing;
# elsewhere it skips and says what is missing.
if [ "${CI:-}" = "true" ] && command -v apt-get >/dev/null 2>&1; then
  # /usr/sbin is not on every user's PATH: look there too before reinstalling.
  if ! { command -v dockerd >/dev/null 2>&1 || [ -x /usr/sbin/dockerd ]; } \
     || ! { command -v debootstrap >/dev/null 2>&1 || [ -x /usr/sbin/debootstrap ]; } \
     || ! { command -v docker-compose >/dev/null 2>&1 || docker compose version >/dev/null 2>&1; }; then
    SUDO=""
    if [ "$(id -u)" -ne 0 ] && command -v sudo >/dev/null 2>&1; then SUDO="sudo -n"; fi
    echo "docker.io / docker-compose / debootstrap missing: installing them with apt-get" >&2
    { $SUDO apt-get update -qq && \
      $SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq docker.io docker-compose debootstrap; } \
      >/dev/null 2>&1 || echo "warning: could not install docker.io: the Docker stack test fails" >&2
  fi
fi
# Blender 5.0.1 as a Python module (PyPI bpy, CPython 3.11, about 375 MB) in its own venv, the
# independent reader of tests/test_blender_peer.py: created (or completed) when bpy is missing
# from .venv-blender; a no-op when it is there. In CI (CI=true) those tests must not skip, so a
# failed set-up stops here; elsewhere they skip and say how to set it up.
if ! "$VENV/bin/python" bench/blender_peer.py --setup; then
  if [ "${CI:-}" = "true" ]; then
    echo "error: could not set up .venv-blender (bpy 5.0.1): the Blender peer tests cannot run" >&2
    exit 1
  fi
  echo "warning: could not set up .venv-blender: the Blender peer tests skip" >&2
fi
"$VENV/bin/ruff" check worker tests bench
"$VENV/bin/mypy"

REDIS_PID=""
REDIS_DIR=""
stop_redis() {
  if [ -n "$REDIS_PID" ]; then
    kill "$REDIS_PID" 2>/dev/null || true
    wait "$REDIS_PID" 2>/dev/null || true
  fi
  if [ -n "$REDIS_DIR" ]; then
    rm -rf "$REDIS_DIR"
  fi
}
trap stop_redis EXIT
trap 'exit 130' INT
trap 'exit 143' TERM

if [ -z "${CAPFIT_TEST_REDIS_URL:-}" ]; then
  if ! command -v redis-server >/dev/null 2>&1 && command -v apt-get >/dev/null 2>&1; then
    SUDO=""
    if [ "$(id -u)" -ne 0 ] && command -v sudo >/dev/null 2>&1; then SUDO="sudo -n"; fi
    echo "redis-server is missing: installing it with apt-get" >&2
    { $SUDO apt-get update -qq && \
      $SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq redis-server; } \
      >/dev/null 2>&1 || echo "warning: could not install redis-server" >&2
  fi
  if command -v redis-server >/dev/null 2>&1; then
    PORT=$("$VENV/bin/python" -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
    REDIS_DIR=$(mktemp -d "${TMPDIR:-/tmp}/capfit-redis.XXXXXX")
    redis-server --port "$PORT" --bind 127.0.0.1 --save '' --appendonly yes \
      --dir "$REDIS_DIR" >"$REDIS_DIR/redis.log" 2>&1 &
    REDIS_PID=$!
    export CAPFIT_TEST_REDIS_URL="redis://127.0.0.1:$PORT/0"
    "$VENV/bin/python" - <<'EOF'
import os, sys, time
import redis
client = redis.Redis.from_url(os.environ["CAPFIT_TEST_REDIS_URL"], socket_connect_timeout=0.5)
for _ in range(100):
    try:
        client.ping()
        sys.exit(0)
    except redis.RedisError:
        time.sleep(0.1)
sys.exit("redis-server did not come up")
EOF
  else
    echo "warning: no redis-server: the tests that need one skip (or start their own)" >&2
  fi
fi

set +e
# -m "" overrides the -m "not slow" of pyproject.toml's addopts (a later -m wins): CI runs the
# slow tests too. Arguments given to this script come after it and can narrow it again.
"$VENV/bin/python" -m pytest -q -m "" "$@"
status=$?
set -e
exit "$status"
