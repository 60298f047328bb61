# dbstereo-service image: the torch-free service, the bundled model store, one uvicorn worker.
#   CPU:  docker build -t dbstereo-service .
#   GPU:  docker build -t dbstereo-service:gpu \
#           --build-arg BASE_IMAGE=nvidia/cuda:12.6.3-cudnn-runtime-ubuntu24.04 \
#           --build-arg ORT_PACKAGE=onnxruntime-gpu .
#         docker run --gpus all -e DBSTEREO_PROVIDERS='["CUDAExecutionProvider","CPUExecutionProvider"]' ...
# Dependencies come from pyproject.toml only (one source of truth).
ARG BASE_IMAGE=python:3.11-slim
FROM ${BASE_IMAGE}

ARG ORT_PACKAGE=onnxruntime
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    DBSTEREO_MODEL_STORE=/app/model_store \
    DBSTEREO_HOST=0.0.0.0 \
    DBSTEREO_PORT=8000

# The CUDA base has no Python; the slim Python base skips this step.
RUN if ! command -v python3 >/dev/null 2>&1; then \
      apt-get update && apt-get install -y --no-install-recommends python3 python3-venv \
      && rm -rf /var/lib/apt/lists/*; \
    fi \
    && python3 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH

WORKDIR /src
COPY pyproject.toml README.md ./
COPY dbstereo ./dbstereo
COPY service ./service
# A non-editable install of the base dependencies: no torch, no training extras.
RUN pip install --upgrade pip \
    && pip install . \
    && if [ "$ORT_PACKAGE" != "onnxruntime" ]; then pip uninstall -y onnxruntime && pip install "$ORT_PACKAGE"; fi \
    && rm -rf /src

COPY model_store /app/model_store
RUN useradd --system --uid 10001 --home-dir /app --shell /usr/sbin/nologin dbstereo \
    && mkdir -p /tmp/dbstereo-trt-cache && chown 10001 /tmp/dbstereo-trt-cache
USER 10001
WORKDIR /app

EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s --retries=3 \
  CMD python -c "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/healthz' % os.environ.get('DBSTEREO_PORT', '8000'), timeout=2)"
STOPSIGNAL SIGTERM
# Exec form: uvicorn is PID 1's child-free process and receives SIGTERM itself.
ENTRYPOINT ["dbstereo", "serve"]
