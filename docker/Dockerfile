# svdag API and worker image. Build from the repository root:
#   docker build -f docker/Dockerfile -t svdag:latest .
# PoCL (the CPU OpenCL driver) comes with the pyopencl[pocl] wheels: no system OpenCL.
FROM python:3.11-slim-bookworm

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /src
COPY pyproject.toml README.md ./
COPY client ./client
COPY service ./service
COPY opencl ./opencl
RUN pip install ".[server]" && rm -rf /src

# A non-root user owns the data directory; a named volume mounted there starts with
# this ownership. PoCL keeps its kernel cache under the user's home.
RUN useradd --create-home --uid 10001 --shell /usr/sbin/nologin svdag \
    && mkdir -p /data && chown svdag:svdag /data
USER svdag
WORKDIR /home/svdag

ENV SVDAG_DATA=/data \
    SVDAG_HOST=0.0.0.0 \
    SVDAG_PORT=8000
VOLUME ["/data"]
EXPOSE 8000

# Ready: the job state and queue answer, the store is writable, a worker has an OpenCL
# device. Workers serve no HTTP: compose.yaml disables this check for them.
HEALTHCHECK --interval=15s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/readyz' % os.environ.get('SVDAG_PORT', '8000'), timeout=4)"]

CMD ["svdag", "serve", "--workers", "0"]
