# One machine: Redis (AOF), the check-in API and N workers; Flower on request.
#   export CAPFIT_API_TOKEN=$(openssl rand -hex 24)
#   docker compose -p capfit -f deploy/docker-compose.yml up -d --build --scale worker=3
#   docker compose -p capfit -f deploy/docker-compose.yml --profile flower up -d flower
# Rig files go into ${CAPFIT_HOST_ASSETS} (default deploy/data/assets); results appear in
# ${CAPFIT_HOST_OUT} (default deploy/data/out).
# The project is named on the command line (-p), not by a top-level `name:`, so that the
# Compose v1 of Debian's docker-compose package reads this file too (it then needs
# --compatibility, or --scale, for the workers' replicas).

x-capfit-env: &capfit-env
  CAPFIT_BROKER_URL: redis://redis:6379/0
  CAPFIT_RESULT_BACKEND: redis://redis:6379/0
  CAPFIT_API_TOKEN: ${CAPFIT_API_TOKEN:?set CAPFIT_API_TOKEN (e.g. openssl rand -hex 24)}
  CAPFIT_ASSET_ROOTS: /data/assets
  CAPFIT_OUTPUT_ROOT: /data/out
  CAPFIT_PROFILE_DIRS: /data/profiles
  CAPFIT_QUEUE: capfit
  CAPFIT_JOB_SOFT_LIMIT: "600"
  CAPFIT_JOB_HARD_LIMIT: "660"
  CAPFIT_VISIBILITY_TIMEOUT: "3600"
  CAPFIT_MAX_TASKS_PER_CHILD: "25"

x-capfit-volumes: &capfit-volumes
  - ${CAPFIT_HOST_ASSETS:-./data/assets}:/data/assets:ro
  - ${CAPFIT_HOST_OUT:-./data/out}:/data/out
  - ${CAPFIT_HOST_PROFILES:-./data/profiles}:/data/profiles:ro

services:
  redis:
    image: redis:7
    # AOF: a job the API accepted survives a Redis restart.
    command: ["redis-server", "--appendonly", "yes", "--appendfsync", "everysec", "--save", ""]
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  api:
    build:
      context: ..
      dockerfile: deploy/Dockerfile
    image: capfit:latest
    command: ["serve", "--host", "0.0.0.0", "--port", "8000"]
    environment: *capfit-env
    volumes: *capfit-volumes
    ports:
      - "8000:8000"
    depends_on:
      redis:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c",
             "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=3)"]
      interval: 10s
      timeout: 5s
      retries: 5
    restart: unless-stopped

  worker:
    image: capfit:latest
    command: ["worker", "--concurrency", "2"]
    environment: *capfit-env
    volumes: *capfit-volumes
    depends_on:
      redis:
        condition: service_healthy
    deploy:
      replicas: 2
    # Warm shutdown lets the running job finish (up to the soft time limit); a job cut short
    # anyway is redelivered (acks_late) and resumes idempotently.
    stop_signal: SIGTERM
    stop_grace_period: 11m
    restart: unless-stopped

  flower:
    image: mher/flower:2.0
    profiles: ["flower"]
    command: ["celery", "--broker=redis://redis:6379/0", "flower", "--port=5555"]
    ports:
      - "5555:5555"
    depends_on:
      redis:
        condition: service_healthy

volumes:
  redis-data:
