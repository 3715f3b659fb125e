# capfit image: the queue worker and the check-in API (one image, two commands).
# Build from the repository root (BuildKit):  docker build -f deploy/Dockerfile -t capfit:latest .
# BASE: any Debian-based image with Python 3.11+ and python3-venv. Where Docker Hub is out of
# reach, a base made with debootstrap works (tests/test_docker_stack.py does that):
#   --build-arg BASE=local/debian-python:bookworm
# Behind a TLS-inspecting proxy, hand pip and npm the CA bundle as a build secret (it does not
# stay in the image):  --secret id=ca,src=/etc/ssl/certs/ca-certificates.crt
ARG BASE=python:3.11-slim

# ---- the wheel, built from the source tree (the profiles and schemas go inside it) ----
FROM ${BASE} AS wheel
# The build backend first (its own layer: a change to the code does not fetch it again).
RUN --mount=type=secret,id=ca \
    if [ -s /run/secrets/ca ]; then export PIP_CERT=/run/secrets/ca; fi \
    && python3 -m venv /opt/build && /opt/build/bin/pip install -q "setuptools>=69"
WORKDIR /src
COPY pyproject.toml README.md ./
COPY profiles/ profiles/
COPY schemas/ schemas/
COPY worker/ worker/
RUN /opt/build/bin/pip wheel -q --no-deps --no-build-isolation -w /dist .

# ---- the dashboard's browser libraries (three.js for the 3D view, Swagger UI) ----
FROM ${BASE} AS web
RUN apt-get update -qq \
    && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends nodejs npm \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /web
COPY worker/qa_web/package.json worker/qa_web/package-lock.json ./
RUN --mount=type=secret,id=ca \
    if [ -s /run/secrets/ca ]; then export npm_config_cafile=/run/secrets/ca; fi \
    && npm ci --omit=dev --no-audit --no-fund --loglevel=error

# ---- the runtime: the installed wheel, no source tree ----
FROM ${BASE}

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PATH=/opt/capfit/bin:$PATH

RUN useradd --create-home --uid 10001 --user-group capfit \
    && mkdir -p /data/assets /data/out /data/profiles \
    && chown -R capfit:capfit /data

# The dependencies first, from pyproject.toml alone: a change to the code reuses this layer.
COPY pyproject.toml /tmp/pyproject.toml
RUN --mount=type=secret,id=ca \
    if [ -s /run/secrets/ca ]; then export PIP_CERT=/run/secrets/ca; fi \
    && python3 -m venv /opt/capfit \
    && python3 -c "import tomllib; print('\n'.join(tomllib.load(open('/tmp/pyproject.toml', 'rb'))['project']['dependencies']))" > /tmp/requirements.txt \
    && pip install -q -r /tmp/requirements.txt \
    && rm /tmp/pyproject.toml /tmp/requirements.txt
COPY --from=wheel /dist/ /tmp/dist/
RUN pip install -q --no-deps /tmp/dist/*.whl && rm -rf /tmp/dist \
    && pip check \
    && python -c "import pxr, ufbx, celery, fastapi, uvicorn, worker.api" && capfit --help >/dev/null
COPY --from=web /web/node_modules/ /opt/capfit-web/node_modules/

USER capfit
ENV CAPFIT_ASSET_ROOTS=/data/assets \
    CAPFIT_OUTPUT_ROOT=/data/out \
    CAPFIT_PROFILE_DIRS=/data/profiles \
    CAPFIT_QA_NODE_MODULES=/opt/capfit-web/node_modules
VOLUME ["/data/out"]
EXPOSE 8000

ENTRYPOINT ["capfit"]
CMD ["worker"]
