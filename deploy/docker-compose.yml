# The service next to a planner, as in a robot stack: the nerfgrad geometry service, and a planner
# container (the nerfgrad-client example clients/python/examples/point_robot.py, no torch) that
# streams its state over gRPC and follows the accelerations it gets back.
#
#   make docker                                   # builds nerfgrad:latest and nerfgrad-planner:latest
#   docker compose -f deploy/docker-compose.yml up    (or docker-compose, v1.29+)
#
# The planner starts only once the service's HEALTHCHECK (/readyz) passes. Configuration is by
# NERFGRAD_* environment variables (each `nerfgrad serve` flag has one). Ports are published on
# loopback only; drop the 127.0.0.1: prefix to expose them to the network.
# `build:` is there for hosts that reach Docker Hub and the PyTorch CPU index
# (`docker compose build`); elsewhere use `make docker` (README: "Docker and scaling out").
services:
  nerfgrad:
    image: ${IMAGE:-nerfgrad:latest}
    build:
      context: ..
      dockerfile: Dockerfile
      target: runtime
    environment:
      NERFGRAD_THREADS: "2"           # = the CPU limit below
      NERFGRAD_MAX_WAIT_US: "500"     # batching: how long a batch waits for company (µs)
      # NERFGRAD_MAX_BATCH_POINTS: "65536"
      # NERFGRAD_QUEUE_SIZE: "1024"
      # NERFGRAD_SPIN_US: "0"         # no busy-polling after answers (default 2000 µs: lower latency, a busy core)
    cpus: 2
    ports:
      - "127.0.0.1:8000:8000"     # REST
      - "127.0.0.1:50051:50051"   # gRPC
    # Scenes of your own: mount them over the shipped ones.
    # volumes:
    #   - ./my-scenes:/opt/nerfgrad/scenes:ro
    read_only: true
    tmpfs:
      - /tmp
    cap_drop: [ALL]
    security_opt:
      - no-new-privileges:true
    stop_grace_period: 30s        # SIGTERM, then the server drains requests and streams
    restart: unless-stopped

  planner:
    image: ${PLANNER_IMAGE:-nerfgrad-planner:latest}
    build:
      context: ..
      dockerfile: Dockerfile
      target: planner
    depends_on:
      nerfgrad:
        condition: service_healthy
    command: ["python", "examples/point_robot.py", "--target", "nerfgrad:50051"]
    read_only: true
    cap_drop: [ALL]
    security_opt:
      - no-new-privileges:true
