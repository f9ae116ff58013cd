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

  # --- profile "cpp": the C++ planner ------------------------------------------------------------
  #   make docker-cpp && docker compose -f deploy/docker-compose.yml --profile cpp up planner-cpp
  # the C++ client's example (clients/cpp/examples/point_robot.cpp, Dockerfile target planner-cpp):
  # the same 100 Hz point robot across Lego as the planner above, on the same service.
  planner-cpp:
    profiles: ["cpp"]
    image: ${PLANNER_CPP_IMAGE:-nerfgrad-planner-cpp:latest}
    build:
      context: ..
      dockerfile: Dockerfile
      target: planner-cpp
    depends_on:
      nerfgrad:
        condition: service_healthy
    command: ["/opt/nerfgrad-client/bin/nerfgrad-point-robot", "--target", "nerfgrad:50051"]
    read_only: true
    cap_drop: [ALL]
    security_opt:
      - no-new-privileges:true

  # --- profile "scale": replicas behind nginx ----------------------------------------------------
  #   docker compose -f deploy/docker-compose.yml --profile scale up balancer
  # starts REPLICAS (default 3) nerfgrad replicas and nginx in front of them (deploy/nginx's
  # template, rendered by the official image's envsubst at start): REST on 127.0.0.1:8080, gRPC
  # on 127.0.0.1:50052. nginx re-resolves the replicas' name every 5 s (the "resolve" parameter,
  # nginx 1.27.3 or newer), so `docker compose --profile scale up --scale nerfgrad-replica=5`
  # reaches the new ones. `docker compose stop` drains each replica (SIGTERM) within the grace.
  nerfgrad-replica:
    profiles: ["scale"]
    image: ${IMAGE:-nerfgrad:latest}
    environment:
      NERFGRAD_THREADS: "2"
      NERFGRAD_SPIN_US: "0"           # replicas share hosts: no busy-polling
      # NERFGRAD_SCENES_POLL_S: "5"   # scenes mounted below are swapped when they change (0: never)
    cpus: 2
    deploy:
      replicas: ${REPLICAS:-3}
    # volumes:
    #   - ./my-scenes:/opt/nerfgrad/scenes:ro
    read_only: true
    tmpfs:
      - /tmp
    cap_drop: [ALL]
    security_opt:
      - no-new-privileges:true
    stop_grace_period: 30s
    restart: unless-stopped

  balancer:
    profiles: ["scale"]
    image: ${NGINX_IMAGE:-nginx:1.27-alpine}
    depends_on:
      nerfgrad-replica:
        condition: service_healthy
    environment:
      LB_REST_SERVERS: "resolver 127.0.0.11 valid=5s ipv6=off; server nerfgrad-replica:8000 resolve max_fails=1 fail_timeout=2s;"
      LB_GRPC_SERVERS: "resolver 127.0.0.11 valid=5s ipv6=off; server nerfgrad-replica:50051 resolve max_fails=1 fail_timeout=2s;"
      LB_REST_PORT: "8080"
      LB_GRPC_PORT: "50052"
    volumes:
      - ./nginx/nerfgrad.conf.template:/etc/nginx/templates/nerfgrad.conf.template:ro
    ports:
      - "127.0.0.1:8080:8080"       # REST through the balancer
      - "127.0.0.1:50052:50052"     # gRPC through the balancer
    restart: unless-stopped
