# syntax=docker/dockerfile:1
# Two images from one file:
#   service  the online HTTP service: ONNX Runtime, no torch, the shipped bundle inside
#            podman build --target service -t s2dhand-service .
#   worker   the offline adapter (torch CPU) that runs re-adaptation jobs from the shared
#            data folder: podman build --target worker -t s2dhand-worker .
# BASE_IMAGE is any image with python3 (>= 3.11) and its venv module; where no registry is
# reachable, scripts/container-smoke bootstraps localhost/pybase:bookworm for it.
# The pip configuration of the build machine can come in as the build secret `pipconf`
# (mounted at /etc/pip.conf for the install steps only, never stored in a layer).
ARG BASE_IMAGE=python:3.11-slim

# ---- common base: a non-root user and the runtime settings ---------------------------------
FROM ${BASE_IMAGE} AS base
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PATH=/opt/venv/bin:$PATH
# One fixed uid, so a host folder or a shared volume can be given to it.
RUN groupadd --system --gid 10001 s2dhand \
    && useradd --system --uid 10001 --gid s2dhand --home-dir /data --no-create-home \
       --shell /usr/sbin/nologin s2dhand \
    && mkdir -p /data /app \
    && chown s2dhand:s2dhand /data

# ---- requirements, read from pyproject.toml (one source of truth) ----------------------------
FROM base AS requirements
COPY pyproject.toml /src/pyproject.toml
# requirements-<extras>.txt: the project's own dependencies plus those of the named extras.
RUN python3 -c 'import tomllib; \
project = tomllib.load(open("/src/pyproject.toml", "rb"))["project"]; \
extras = project["optional-dependencies"]; \
targets = {"service": ["service"], "worker": ["adapter", "service"]}; \
[open(f"/src/requirements-{name}.txt", "w").write("\n".join(project["dependencies"] + [req for extra in wanted for req in extras[extra]]) + "\n") for name, wanted in targets.items()]'

# ---- service dependencies in a virtual environment --------------------------------------------
FROM requirements AS service-deps
RUN --mount=type=secret,id=pipconf,target=/etc/pip.conf \
    python3 -m venv /opt/venv \
    && pip install -r /src/requirements-service.txt \
    && pip uninstall -y pip setuptools \
    && find /opt/venv -type d -name tests -prune -exec rm -rf {} +

# ---- worker dependencies: torch from the CPU-only index, never the multi-GB CUDA build --------
FROM requirements AS worker-deps
# Empty to leave the choice to the pip configuration (a local CPU wheel, say).
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
RUN --mount=type=secret,id=pipconf,target=/etc/pip.conf \
    python3 -m venv /opt/venv \
    && pip install ${TORCH_INDEX_URL:+--extra-index-url "$TORCH_INDEX_URL"} \
       -r /src/requirements-worker.txt \
    && pip uninstall -y pip setuptools \
    && find /opt/venv -type d -name tests -prune -exec rm -rf {} +

# ---- service image ------------------------------------------------------------------------------
FROM base AS service
LABEL org.opencontainers.image.title="s2dhand-service" \
      org.opencontainers.image.description="S2DHand dual-camera 3D hand pose: HTTP service (ONNX Runtime, no torch)"
COPY --from=service-deps /opt/venv /opt/venv
WORKDIR /app
# The shipped bundle: a fresh data folder is seeded with it (service/config.py).
COPY models/bundles /app/models/bundles
COPY handpose /app/handpose
COPY jobstore /app/jobstore
COPY service /app/service
# Bytecode now: at run time the non-root user cannot write it next to the sources.
RUN python -m compileall -q /app
ENV S2DHAND_HOST=0.0.0.0 \
    S2DHAND_PORT=8000 \
    S2DHAND_DATA_DIR=/data \
    S2DHAND_SHIPPED_BUNDLES_DIR=/app/models/bundles
USER s2dhand
VOLUME ["/data"]
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/healthz' % os.environ.get('S2DHAND_PORT', '8000'), timeout=4)"]
# Exec form: the service is PID 1 and gets SIGTERM itself (graceful shutdown).
CMD ["python", "-m", "service"]

# ---- worker image ---------------------------------------------------------------------------------
FROM base AS worker
LABEL org.opencontainers.image.title="s2dhand-worker" \
      org.opencontainers.image.description="S2DHand re-adaptation worker (torch CPU): claims jobs from the shared data folder"
COPY --from=worker-deps /opt/venv /opt/venv
WORKDIR /app
COPY models /app/models
COPY handpose /app/handpose
COPY adapter /app/adapter
# The job store it shares with the service (jobstore/ imports neither side); no service/.
COPY jobstore /app/jobstore
RUN python -m compileall -q /app
ENV S2DHAND_DATA_DIR=/data \
    S2DHAND_SHIPPED_BUNDLES_DIR=/app/models/bundles
USER s2dhand
VOLUME ["/data"]
CMD ["python", "-m", "adapter", "worker"]
