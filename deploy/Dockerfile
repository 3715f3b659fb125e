# capfit image: the queue worker and the check-in API (one image, two commands).
# Build from the repository root:  docker build -f deploy/Dockerfile -t capfit:latest .
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

RUN useradd --create-home --uid 10001 --user-group capfit \
    && mkdir -p /data/assets /data/out /data/profiles \
    && chown -R capfit:capfit /data

WORKDIR /app
COPY pyproject.toml README.md ./
COPY worker/ worker/
# The shipped profiles and schemas are read from the source tree (worker/../profiles), so the
# package is installed in place (editable) rather than copied into site-packages.
COPY profiles/ profiles/
COPY schemas/ schemas/
RUN pip install -e . \
    && python -c "import pxr, ufbx, celery, fastapi, uvicorn; import worker.queue.lifecycle, worker.api"

USER capfit
ENV CAPFIT_ASSET_ROOTS=/data/assets \
    CAPFIT_OUTPUT_ROOT=/data/out \
    CAPFIT_PROFILE_DIRS=/data/profiles
VOLUME ["/data/out"]
EXPOSE 8000

ENTRYPOINT ["capfit"]
CMD ["worker"]
