# Test override (tests/test_docker_stack.py): every container on the host network, listening
# on loopback ports the test picked, so no traffic leaves 127.0.0.1; Redis from Debian's
# package (deploy/Dockerfile.redis); two workers with distinct Celery node names (on the host
# network they share the host's name).
#   docker-compose -p capfit-test -f deploy/docker-compose.yml -f deploy/docker-compose.hostnet.yml config
# then without the api's `ports:` (meaningless, and refused, on the host network; an override
# cannot remove a list entry), which the test drops from that rendered file before `up`.
# Needs CAPFIT_TEST_REDIS_PORT, CAPFIT_TEST_API_PORT, CAPFIT_API_TOKEN and the CAPFIT_HOST_*
# folders; CAPFIT_IMAGE and CAPFIT_REDIS_IMAGE name images built beforehand.

x-hostnet-env: &hostnet-env
  CAPFIT_BROKER_URL: redis://127.0.0.1:${CAPFIT_TEST_REDIS_PORT:?}/0
  CAPFIT_RESULT_BACKEND: redis://127.0.0.1:${CAPFIT_TEST_REDIS_PORT:?}/0
  CAPFIT_API_TOKEN: ${CAPFIT_API_TOKEN:?}
  CAPFIT_ASSET_ROOTS: /data/assets
  CAPFIT_OUTPUT_ROOT: /data/out
  CAPFIT_PROFILE_DIRS: /data/profiles
  CAPFIT_QUEUE: capfit

services:
  redis:
    image: ${CAPFIT_REDIS_IMAGE:-capfit-redis:test}
    network_mode: host
    command: ["redis-server", "--appendonly", "yes", "--appendfsync", "everysec", "--save", "",
              "--bind", "127.0.0.1", "--port", "${CAPFIT_TEST_REDIS_PORT:?}", "--dir", "/data"]
    healthcheck:
      test: ["CMD", "redis-cli", "-p", "${CAPFIT_TEST_REDIS_PORT:?}", "ping"]
      interval: 1s
    restart: "no"

  api:
    image: ${CAPFIT_IMAGE:-capfit:test}
    network_mode: host
    command: ["serve", "--host", "127.0.0.1", "--port", "${CAPFIT_TEST_API_PORT:?}"]
    environment: *hostnet-env
    healthcheck:
      test: ["CMD", "python", "-c",
             "import urllib.request; urllib.request.urlopen('http://127.0.0.1:${CAPFIT_TEST_API_PORT:?}/healthz', timeout=3)"]
      interval: 2s
    restart: "no"

  worker:
    image: ${CAPFIT_IMAGE:-capfit:test}
    network_mode: host
    command: ["worker", "--concurrency", "1", "--hostname", "capfit-1@%h"]
    environment: *hostnet-env
    deploy:
      replicas: 1
    stop_grace_period: 10s
    restart: "no"

  worker-2:
    image: ${CAPFIT_IMAGE:-capfit:test}
    network_mode: host
    command: ["worker", "--concurrency", "1", "--hostname", "capfit-2@%h"]
    environment: *hostnet-env
    volumes:
      - ${CAPFIT_HOST_ASSETS:?}:/data/assets:ro
      - ${CAPFIT_HOST_OUT:?}:/data/out
      - ${CAPFIT_HOST_PROFILES:?}:/data/profiles:ro
    depends_on:
      redis:
        condition: service_healthy
    stop_grace_period: 10s
    restart: "no"
