# piv3etl image, installed as the README does. Not built in CI (no image registry there).
#   docker build -f infra/docker/Dockerfile --build-arg PIP_EXTRA_INDEX_URL=<your CPU-only torch index> -t piv3etl .
# torch must be the CPU build of exactly 2.13.0: point PIP_EXTRA_INDEX_URL at an index that serves it (or a local
# wheel directory via PIP_FIND_LINKS), otherwise pip may resolve a multi-GB CUDA build.
FROM python:3.11-slim

ARG PIP_EXTRA_INDEX_URL=""
ARG PIP_FIND_LINKS=""
ENV PIP_NO_CACHE_DIR=1 \
    PREFECT_SERVER_ANALYTICS_ENABLED=false \
    PREFECT_HOME=/var/lib/piv3etl/prefect \
    DASK_CONFIG=/app/infra/dask

RUN apt-get update && apt-get install -y --no-install-recommends gcc libgomp1 && rm -rf /var/lib/apt/lists/*
WORKDIR /app
COPY pyproject.toml README.md ./
COPY piv3etl ./piv3etl
COPY flows ./flows
COPY schemas ./schemas
COPY infra ./infra
RUN pip install torch==2.13.0 && pip install ".[detect]" && mkdir -p "$PREFECT_HOME"

# Non-root by default; services bind 127.0.0.1 unless told otherwise.
RUN useradd --create-home piv3etl && chown -R piv3etl /var/lib/piv3etl
USER piv3etl
ENTRYPOINT ["piv3etl"]
CMD ["--help"]
