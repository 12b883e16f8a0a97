# hvwatch service image (API and worker): onnxruntime, never torch. Build the load-test image with
# `--build-arg EXTRAS=sim` (adds SUMO). docker-compose.yml builds both.
# the Debian release pinned with Python 3.11 (a production build pins the digest too: python:3.11-slim-bookworm@sha256:...)
FROM python:3.11-slim-bookworm

ARG EXTRAS=""
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
WORKDIR /app

COPY pyproject.toml ./
COPY api api
COPY services services
COPY models models
COPY loadtest loadtest
# editable: the code keeps its caches beside itself (`/app/.cache`: the load test's SUMO networks and
# runs), which a site-packages install would put where the service user cannot write
RUN pip install -e ".${EXTRAS:+[$EXTRAS]}" && useradd --create-home hvwatch \
    && mkdir -p /app/.cache /home/hvwatch/reports && chown hvwatch /app/.cache /home/hvwatch/reports
USER hvwatch

ENV HVWATCH_REDIS_URL=redis://redis:6379/0
EXPOSE 8000
CMD ["hvwatch", "api", "--host", "0.0.0.0", "--port", "8000"]
