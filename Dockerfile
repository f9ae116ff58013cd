# nerfgrad: the geometry-query service (REST :8000, gRPC :50051) with CPU torch and the shipped scenes.
#
# Why multi-stage: the build stage needs pip, setuptools and (on hosts that intercept TLS) a CA
# bundle; the runtime stage gets only the finished virtualenv and scenes/.
# Needs BuildKit (RUN --mount): Docker >= 23 does it by default, Docker 20.10 with DOCKER_BUILDKIT=1.
# No `# syntax=` line on purpose: it would pull a frontend image from a registry.
#
#   docker build -t nerfgrad .                                   # torch from the PyTorch CPU index
#   docker build --secret id=ca,src=/etc/ssl/certs/ca-certificates.crt ...   # pip trusts this CA bundle
#   docker build --build-arg TORCH_WHEEL=<https URL of a torch CPU wheel> ...  # way 1: a build arg
#   cp torch-2.13.0+cpu-*.whl deploy/wheels/ && docker build ...             # way 2: a local wheel dir
#   docker build --build-arg BASE_IMAGE=nerfgrad-base:bookworm ...   # base from scripts/docker-base-image.sh
#   docker build --target planner -t nerfgrad-planner .          # the planner example (no torch)
# `make docker` does all of this; README "Docker and scaling out" explains it.

# The base must have python3.11 (cp311 wheels), python3 -m venv and CA certificates. Both stages
# use it, so the virtualenv's interpreter path is the same in build and runtime.
ARG BASE_IMAGE=python:3.11-slim

# ---------------------------------------------------------------------------------------------------
FROM ${BASE_IMAGE} AS build

ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1 PIP_DEFAULT_TIMEOUT=180 PYTHONDONTWRITEBYTECODE=1
RUN python3 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH

# Torch first, always the CPU build, from exactly one source (a bare `torch` from PyPI is the CUDA
# build, GBs of nvidia-* wheels). Order: TORCH_WHEEL (a wheel URL, or any pip requirement) if set;
# else a torch-${TORCH_VERSION} wheel file in deploy/wheels/; else ${TORCH_INDEX_URL}. torch's own
# dependencies (sympy, filelock, ...) come from the index (PyPI) or deploy/wheels/.
# The CA bundle arrives as a BuildKit secret (never a layer); without it pip uses its own CA set.
ARG TORCH_VERSION=2.13.0
ARG TORCH_WHEEL=
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
RUN --mount=type=bind,source=deploy/wheels,target=/wheels \
    --mount=type=secret,id=ca \
    set -eu; \
    if [ -s /run/secrets/ca ]; then export PIP_CERT=/run/secrets/ca; fi; \
    if [ -n "$TORCH_WHEEL" ]; then \
        echo "torch from build arg TORCH_WHEEL=$TORCH_WHEEL"; pip install "$TORCH_WHEEL"; \
    elif ls /wheels/torch-"$TORCH_VERSION"[+-]*.whl >/dev/null 2>&1; then \
        whl="$(ls /wheels/torch-"$TORCH_VERSION"[+-]*.whl | head -n 1)"; \
        echo "torch from deploy/wheels/: $whl"; pip install --find-links /wheels "$whl"; \
    else \
        echo "torch from $TORCH_INDEX_URL"; \
        pip install --index-url "$TORCH_INDEX_URL" "torch==$TORCH_VERSION"; \
    fi; \
    python -c "import torch; assert not torch.version.cuda, 'not a CPU build: ' + str(torch.version.cuda); print('torch', torch.__version__)"

# The nerfgrad-client distribution from this repository: the server imports its generated gRPC
# stubs (one contract, one copy). Installed before the server's requirements, so that a
# `nerfgrad-client` requirement is already satisfied and never looked up on PyPI.
COPY clients/python /src/clients/python
RUN --mount=type=secret,id=ca \
    set -eu; \
    if [ -s /run/secrets/ca ]; then export PIP_CERT=/run/secrets/ca; fi; \
    pip install /src/clients/python

# The other runtime dependencies and the pipeline extra (the image runs every command, `build`
# included), listed by deploy/image_requirements.py from pyproject.toml so that the list lives in
# one place; a layer of its own, rebuilt only when they change. torch is already satisfied.
COPY pyproject.toml README.md /src/
COPY deploy/image_requirements.py /src/deploy/
RUN --mount=type=secret,id=ca \
    set -eu; \
    if [ -s /run/secrets/ca ]; then export PIP_CERT=/run/secrets/ca; fi; \
    python /src/deploy/image_requirements.py /src/pyproject.toml > /tmp/requirements.txt; \
    pip install -r /tmp/requirements.txt

# The package itself, non-editable. Then strip what a server never loads (~330 MB): torch's C++
# headers, C++ test binaries and bundled protoc, every package's own tests/ folder, pip/setuptools.
# Bytecode (__pycache__) stays: it saves compiling torch on every start, and the root may be read-only.
COPY service /src/service
RUN --mount=type=secret,id=ca \
    set -eu; \
    if [ -s /run/secrets/ca ]; then export PIP_CERT=/run/secrets/ca; fi; \
    pip install --no-deps /src; \
    site="$(python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"; \
    rm -rf "$site/torch/include" "$site/torch/test" "$site/torch/share/cmake" \
           "$site"/torch/bin/*Test "$site"/torch/bin/test_* "$site"/torch/bin/protoc*; \
    find "$site" -depth -type d -name tests -exec rm -rf {} +; \
    pip uninstall -y pip setuptools wheel >/dev/null 2>&1 || true; \
    python -c "import subprocess; from nerfgrad.cli import COMMANDS; \
[subprocess.run(['nerfgrad', *c.split(), '--help'], check=True, stdout=subprocess.DEVNULL) for c in COMMANDS]; \
print('every command answers --help:', ', '.join(sorted(COMMANDS)))"

# Scenes last (they change most often). Made world-readable here: the scene writers leave files
# 0600 (scene.py writes through tempfile.mkstemp), and the runtime user is not their owner.
COPY scenes/ /opt/nerfgrad/scenes/
RUN chmod -R u=rwX,go=rX /opt/nerfgrad/scenes

# ---------------------------------------------------------------------------------------------------
# The planner example of deploy/docker-compose.yml: the nerfgrad-client distribution (no torch) and
# its examples. Built only with --target planner.
FROM ${BASE_IMAGE} AS planner
RUN python3 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH PYTHONUNBUFFERED=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1
COPY clients/python /src/clients/python
RUN --mount=type=secret,id=ca \
    set -eu; \
    if [ -s /run/secrets/ca ]; then export PIP_CERT=/run/secrets/ca; fi; \
    pip install /src/clients/python; \
    mkdir -p /opt/planner && cp -r /src/clients/python/examples /opt/planner/examples; \
    rm -rf /src; \
    useradd --uid 10001 --user-group --no-log-init --create-home --home-dir /home/planner --shell /usr/sbin/nologin planner
USER 10001:10001
WORKDIR /opt/planner
CMD ["python", "examples/point_robot.py"]

# ---------------------------------------------------------------------------------------------------
# The service image: the default target (last stage).
FROM ${BASE_IMAGE} AS runtime

LABEL org.opencontainers.image.title="nerfgrad" \
      org.opencontainers.image.description="Sampling-free obstacle distance, gradient and motion-policy queries on NeRF scenes (REST :8000, gRPC :50051)" \
      org.opencontainers.image.licenses="MIT"

# A fixed numeric uid, so that Kubernetes runAsNonRoot can verify it without a passwd lookup.
RUN useradd --uid 10001 --user-group --no-log-init --create-home --home-dir /home/nerfgrad --shell /usr/sbin/nologin nerfgrad

COPY --from=build /opt/venv /opt/venv
# Owned by root and read-only for the server, which only reads scenes (safetensors + JSON). Mount
# a volume over /opt/nerfgrad/scenes (or set NERFGRAD_SCENES) to serve other scenes.
COPY --from=build /opt/nerfgrad/scenes /opt/nerfgrad/scenes

# Configuration, all by environment: `nerfgrad serve` reads NERFGRAD_<FLAG> for each of its flags
# (cli.py), e.g. NERFGRAD_SCENES, NERFGRAD_HOST, NERFGRAD_HTTP_PORT, NERFGRAD_GRPC_PORT,
# NERFGRAD_THREADS, NERFGRAD_MAX_BATCH_POINTS, NERFGRAD_MAX_WAIT_US, NERFGRAD_QUEUE_SIZE,
# NERFGRAD_SPIN_US (busy-polling after answers, 2000 us; 0 off).
# Set NERFGRAD_THREADS to the container's CPU limit: torch otherwise sizes its pool to the
# host's cores, which oversubscribes a limited container.
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    HOME=/home/nerfgrad \
    MPLCONFIGDIR=/tmp/matplotlib \
    NERFGRAD_SCENES=/opt/nerfgrad/scenes \
    NERFGRAD_HOST=0.0.0.0 \
    NERFGRAD_HTTP_PORT=8000 \
    NERFGRAD_GRPC_PORT=50051

USER 10001:10001
WORKDIR /home/nerfgrad
EXPOSE 8000 50051

# Ready = scenes loaded and warmed up. Python's urllib, because the image has no curl; a non-2xx
# answer or no answer raises, so the exit status is non-zero.
HEALTHCHECK --interval=15s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/readyz' % os.environ.get('NERFGRAD_HTTP_PORT', '8000'), timeout=4)"]

# Exec form, no shell in between: the server is PID 1 and receives SIGTERM itself, which it
# answers by draining HTTP requests and gRPC streams and exiting 0 (server.py).
# `docker run IMAGE serve --threads 4` passes flags; `docker run IMAGE --help` lists the other
# nerfgrad commands, which run the same way.
STOPSIGNAL SIGTERM
ENTRYPOINT ["nerfgrad"]
CMD ["serve"]

# ---------------------------------------------------------------------------------------------------
# The C++ planner example (clients/cpp/examples/point_robot.cpp) of deploy/docker-compose.yml's
# planner-cpp service: the C++ client built with CMake from Debian's gRPC C++ packages and the one
# .proto (proto/), then a runtime stage with only the shared libraries it links. The base must be
# Debian bookworm (as python:3.11-slim is) for those package names. Built only with
# --target planner-cpp:   docker build --target planner-cpp -t nerfgrad-planner-cpp .
FROM ${BASE_IMAGE} AS planner-cpp-build
RUN set -eu; \
    apt-get update -qq; \
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
        cmake make g++ pkg-config libgrpc++-dev protobuf-compiler-grpc libprotobuf-dev; \
    rm -rf /var/lib/apt/lists/*
COPY proto /src/proto
COPY clients/cpp /src/clients/cpp
RUN cmake -S /src/clients/cpp -B /tmp/build -DCMAKE_BUILD_TYPE=Release -DNERFGRAD_CLIENT_BUILD_TESTS=OFF \
          -DCMAKE_INSTALL_PREFIX=/opt/nerfgrad-client \
 && cmake --build /tmp/build -j2 \
 && cmake --install /tmp/build \
 && rm -rf /tmp/build

FROM ${BASE_IMAGE} AS planner-cpp
RUN set -eu; \
    apt-get update -qq; \
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends libgrpc++1.51 libprotobuf32; \
    rm -rf /var/lib/apt/lists/*; \
    useradd --uid 10001 --user-group --no-log-init --create-home --home-dir /home/planner --shell /usr/sbin/nologin planner
COPY --from=planner-cpp-build /opt/nerfgrad-client /opt/nerfgrad-client
RUN /opt/nerfgrad-client/bin/nerfgrad-point-robot --help >/dev/null
USER 10001:10001
WORKDIR /home/planner
CMD ["/opt/nerfgrad-client/bin/nerfgrad-point-robot"]

# ---------------------------------------------------------------------------------------------------
# The service image stays the default target: a plain `docker build .` builds the last stage, so
# the stages above end with the runtime image again, unchanged.
FROM runtime AS service
