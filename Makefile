# The README's two commands: `make serve` and `make test`. Both create .venv on first use.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: serve test test-unit venv bench clean proto

venv: $(STAMP)

# torch==2.13.0 first: it is the CPU wheel on this machine's disk. A bare `torch` would pull a
# multi-GB CUDA build. pyproject's range admits 2.13.0, so the second install adds nothing to it.
# clients/python (the nerfgrad-client distribution, with its ompl extra for nerfgrad_client.ompl and
# its viewer extra for nerfgrad-view)
# before the server: the server imports its generated gRPC stubs, and installing it first means pip
# never looks `nerfgrad-client` up on PyPI.
$(STAMP): pyproject.toml clients/python/pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet torch==2.13.0
	$(BIN)/pip install --quiet -e 'clients/python[ompl,viewer]'
	$(BIN)/pip install --quiet -e '.[pipeline,test]'
	touch $(STAMP)

serve: $(STAMP)
	$(BIN)/nerfgrad serve

test: $(STAMP)
	$(BIN)/python -m pytest -q

# Without the tests marked e2e (they start servers) or slow (they train, bake, evaluate or start an
# interpreter): for the edit-test loop.
test-unit: $(STAMP)
	$(BIN)/python -m pytest -q -m "not e2e and not slow"

# The C++ client (clients/cpp) alone: CMake build into clients/cpp/build, then its GoogleTest suite
# and the Python comparisons against a live server (tests/test_cpp_client.py; `make test` runs it too).
# Needs cmake g++ libgrpc++-dev protobuf-compiler-grpc libprotobuf-dev libgtest-dev pkg-config.
.PHONY: test-cpp
test-cpp: $(STAMP)
	$(BIN)/python -m pytest -q tests/test_cpp_client.py

# The quick service benchmarks, at short settings: the engine, REST, gRPC and the motion policy on
# the shipped scene (no data set, no runs/ work dir), each writing its figures as JSON stamped with
# the command, commit and machine under $(BENCH_OUT). A few minutes, and it keeps both cores busy:
# run it on a quiet machine. docs/benchmarks.md has the full-length commands.
BENCH_OUT ?= reports/bench
bench: $(STAMP)
	mkdir -p $(BENCH_OUT)
	$(BIN)/python -m bench.engine --seconds 0.2 --json $(BENCH_OUT)/engine.json
	$(BIN)/python -m bench.rest --seconds 1 --reps 3 --json $(BENCH_OUT)/rest.json
	$(BIN)/python -m bench.grpc_api --unary 300 --steps 500 --concurrency 16 --steps-many 50 --json $(BENCH_OUT)/grpc.json
	$(BIN)/python -m bench.rmp --steps 30 --reps 5 --json $(BENCH_OUT)/rmp.json

clean:
	rm -rf $(VENV)

# Regenerate the gRPC stubs from proto/nerfgrad/v1/geometry.proto into the client package (the one
# copy, which the server imports too). Commit the result: tests/test_client.py fails on stale stubs.
proto: $(STAMP)
	$(BIN)/python proto/generate.py

# --- Docker (README "Docker and scaling out"; needs a Docker daemon with BuildKit) ---------------
# Overridable: DOCKER, IMAGE, PLANNER_IMAGE, BASE_IMAGE, TORCH_WHEEL, TORCH_WHEEL_DIR, CA_BUNDLE.
# - TORCH_WHEEL_DIR: folders searched for a torch CPU cp311 wheel, linked into deploy/wheels/ for
#   the build (default: pip's PIP_FIND_LINKS, which is how this machine's pip finds it). None found
#   and no TORCH_WHEEL: the build takes torch from the PyTorch CPU index.
# - CA_BUNDLE: passed to pip in the build stage as a BuildKit secret, never stored in the image;
#   needed where TLS to PyPI is intercepted, harmless elsewhere.
DOCKER ?= docker
IMAGE ?= nerfgrad:latest
PLANNER_IMAGE ?= nerfgrad-planner:latest
BASE_IMAGE ?= python:3.11-slim
TORCH_VERSION ?= 2.13.0
TORCH_WHEEL ?=
TORCH_WHEEL_DIR ?= $(PIP_FIND_LINKS)
CA_BUNDLE ?= $(wildcard /etc/ssl/certs/ca-certificates.crt)
comma := ,
DOCKER_BUILD_ARGS = --build-arg BASE_IMAGE=$(BASE_IMAGE) --build-arg TORCH_VERSION=$(TORCH_VERSION) \
	--build-arg TORCH_WHEEL=$(TORCH_WHEEL) $(if $(CA_BUNDLE),--secret id=ca$(comma)src=$(CA_BUNDLE))
LOCAL_TORCH_WHEELS = $(firstword $(wildcard $(addsuffix /torch-$(TORCH_VERSION)+cpu-cp311-cp311-*.whl,$(TORCH_WHEEL_DIR))))

.PHONY: docker docker-smoke docker-cpp

# The C++ planner image (Dockerfile target planner-cpp; compose profile "cpp"): no torch, no Python
# packages, only Debian's gRPC C++ runtime and the C++ client's example.
PLANNER_CPP_IMAGE ?= nerfgrad-planner-cpp:latest
docker-cpp:
	DOCKER_BUILDKIT=1 $(DOCKER) build --build-arg BASE_IMAGE=$(BASE_IMAGE) --target planner-cpp -t $(PLANNER_CPP_IMAGE) .

docker:
	$(if $(LOCAL_TORCH_WHEELS),ln -f $(LOCAL_TORCH_WHEELS) deploy/wheels/ 2>/dev/null || cp -f $(LOCAL_TORCH_WHEELS) deploy/wheels/)
	DOCKER_BUILDKIT=1 $(DOCKER) build $(DOCKER_BUILD_ARGS) -t $(IMAGE) .
	DOCKER_BUILDKIT=1 $(DOCKER) build $(DOCKER_BUILD_ARGS) --target planner -t $(PLANNER_IMAGE) .
	$(DOCKER) image ls --format '{{.Repository}}:{{.Tag}}  {{.Size}}' $(IMAGE)
	$(DOCKER) image ls --format '{{.Repository}}:{{.Tag}}  {{.Size}}' $(PLANNER_IMAGE)

docker-smoke: docker
	DOCKER=$(DOCKER) scripts/docker-smoke.sh $(IMAGE) $(PLANNER_IMAGE)
