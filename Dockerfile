# dbstereo-service image: the torch-free service, the bundled model store, one uvicorn worker.
#   CPU:  docker build -t dbstereo-service .
#         (no registry? deploy/base-image.sh makes a Debian base: --build-arg BASE_IMAGE=dbstereo-base:bookworm)
#   GPU:  docker build -t dbstereo-service:gpu \
#           --build-arg BASE_IMAGE=nvidia/cuda:12.6.3-cudnn-runtime-ubuntu24.04 \
#           --build-arg ORT_PACKAGE=onnxruntime-gpu .
#         docker run --gpus all -e DBSTEREO_PROVIDERS='["CUDAExecutionProvider","CPUExecutionProvider"]' ...
# Two stages: the first installs into /opt/venv, the second copies only that venv and the models,
# so pip, its caches and the source tree never reach the image that runs.
# Dependencies come from pyproject.toml only (one source of truth).
ARG BASE_IMAGE=python:3.11-slim

FROM ${BASE_IMAGE} AS build
ARG ORT_PACKAGE=onnxruntime
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
# The CUDA base has no Python; the Python bases skip this step.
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
# A non-editable install of the base dependencies (no torch, no extras), then out with what the
# service never imports: the installers, onnxruntime's offline tooling (quantization, transformer
# fusions, converters), the packages' own test suites, type stubs and JavaScript source maps.
RUN pip install . \
    && if [ "$ORT_PACKAGE" != "onnxruntime" ]; then pip uninstall -y onnxruntime && pip install "$ORT_PACKAGE"; fi \
    && pip uninstall -y setuptools wheel pip \
    && site=$(python -c "import sysconfig; print(sysconfig.get_paths()['purelib'])") \
    && rm -rf "$site"/onnxruntime/quantization "$site"/onnxruntime/transformers "$site"/onnxruntime/tools \
              /opt/venv/bin/Activate.ps1 \
    && find /opt/venv -depth -type d -name tests -exec rm -rf {} + \
    && find /opt/venv -type f \( -name '*.pyi' -o -name '*.js.map' -o -name '*.css.map' \) -delete

FROM ${BASE_IMAGE}
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PATH=/opt/venv/bin:$PATH \
    DBSTEREO_MODEL_STORE=/app/model_store \
    DBSTEREO_HOST=0.0.0.0 \
    DBSTEREO_PORT=8000
RUN if ! command -v python3 >/dev/null 2>&1; then \
      apt-get update && apt-get install -y --no-install-recommends python3 && rm -rf /var/lib/apt/lists/*; \
    fi \
    && groupadd --system --gid 10001 dbstereo \
    && useradd --system --uid 10001 --gid 10001 --home-dir /app --shell /usr/sbin/nologin dbstereo \
    && mkdir -p /tmp/dbstereo-trt-cache && chown 10001 /tmp/dbstereo-trt-cache
COPY --from=build /opt/venv /opt/venv
COPY model_store /app/model_store
USER 10001
WORKDIR /app

EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s --retries=3 \
  CMD python -c "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/healthz' % os.environ.get('DBSTEREO_PORT', '8000'), timeout=2)"
STOPSIGNAL SIGTERM
# Exec form: the server is PID 1 and receives SIGTERM itself.
ENTRYPOINT ["dbstereo", "serve"]
