# svdag API and worker image. Build from the repository root with BuildKit (the default
# builder of Docker 23 and later; DOCKER_BUILDKIT=1 on older engines such as Debian 12's):
#   DOCKER_BUILDKIT=1 docker build -f docker/Dockerfile -t svdag:latest .
# PoCL (the CPU OpenCL driver) comes with the pyopencl[pocl] wheels: no system OpenCL.
#
# Behind an HTTPS proxy that signs with its own CA, and with no image registry in reach
# (README.md, "docker/"): the CA bundle goes to the pip steps alone as the secret `ca`, and
# BASE_IMAGE names a local Debian 12 image with python3 and python3-venv:
#   DOCKER_BUILDKIT=1 docker build -f docker/Dockerfile -t svdag:latest \
#       --secret id=ca,src=/etc/ssl/certs/ca-certificates.crt --build-arg BASE_IMAGE=NAME .
# Neither the bundle nor a proxy setting is in any layer of the image.
ARG BASE_IMAGE=python:3.11-slim-bookworm

# deps: a virtual environment with svdag's dependencies, read from pyproject.toml (all of
# them wheels: no compiler). A layer of its own, so that a change of the code alone
# rebuilds and ships only the small svdag layer.
FROM ${BASE_IMAGE} AS deps
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_ROOT_USER_ACTION=ignore
WORKDIR /src
COPY pyproject.toml ./
RUN --mount=type=secret,id=ca \
    if [ -s /run/secrets/ca ]; then export PIP_CERT=/run/secrets/ca; fi \
    && python3 -m venv /opt/svdag \
    && python3 -c "import tomllib; p = tomllib.load(open('pyproject.toml', 'rb'))['project']; \
print(*p['dependencies'], *p['optional-dependencies']['server'], sep='\n')" > requirements.txt \
    && /opt/svdag/bin/pip install --requirement requirements.txt \
    && /opt/svdag/bin/pip uninstall --yes setuptools

# wheel: the svdag wheel, built from the source by the build backend pyproject.toml
# names, installed in a layer of its own (no download when only the code changed).
FROM ${BASE_IMAGE} AS wheel
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_ROOT_USER_ACTION=ignore
WORKDIR /src
COPY pyproject.toml ./
RUN --mount=type=secret,id=ca \
    if [ -s /run/secrets/ca ]; then export PIP_CERT=/run/secrets/ca; fi \
    && python3 -m venv /opt/tools \
    && python3 -c "import tomllib; \
print(*tomllib.load(open('pyproject.toml', 'rb'))['build-system']['requires'], sep='\n')" \
        > build-requirements.txt \
    && /opt/tools/bin/pip install --requirement build-requirements.txt
COPY README.md LICENSE ./
COPY client ./client
COPY opencl ./opencl
COPY service ./service
RUN /opt/tools/bin/pip wheel --no-deps --no-build-isolation --wheel-dir /wheels .

# The image: the base, the linker PoCL needs, a non-root user, the environment, svdag.
FROM ${BASE_IMAGE}
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PATH=/opt/svdag/bin:$PATH

# PoCL compiles each kernel with the clang inside its wheel, then links it with the
# system's linker against libc and libgcc: binutils, libc6-dev and libgcc-12-dev, and no
# compiler. The VDB export (GET /dag/{id}/export/vdb) and .vdb uploads need OpenVDB's
# Python module: Debian's python3-openvdb, built for Debian's /usr/bin/python3 (which it
# brings) and run there in a helper process, the one svdag.export looks for after its
# own. Headers and manuals are left out.
RUN printf 'path-exclude=%s\n' '/usr/include/*' '/usr/lib/gcc/*/include/*' \
        '/usr/share/doc/*' '/usr/share/man/*' '/usr/share/info/*' \
        > /etc/dpkg/dpkg.cfg.d/svdag-no-headers \
    && apt-get update \
    && apt-get install --yes --no-install-recommends binutils libc6-dev libgcc-12-dev \
        python3-openvdb \
    && /usr/bin/python3 -c "import pyopenvdb" \
    && rm -rf /var/lib/apt/lists/* /var/cache/apt/* /var/log/apt /var/log/dpkg.log

# A non-root user owns the data directory and the caches of compiled kernels (PoCL's
# and pyopencl's, under ~/.cache); named volumes mounted there start with this ownership.
RUN useradd --create-home --uid 10001 --shell /usr/sbin/nologin svdag \
    && mkdir -p /data /home/svdag/.cache && chown svdag:svdag /data /home/svdag/.cache

COPY --from=deps /opt/svdag /opt/svdag
# (the wheel is mounted on /mnt, an empty folder of the base: no mount point is left)
RUN --mount=type=bind,from=wheel,source=/wheels,target=/mnt \
    pip install --no-index --no-deps /mnt/svdag-*.whl && pip check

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
