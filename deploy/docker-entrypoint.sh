#!/bin/sh
# Container entrypoint: configuration by environment, then `exec nerfgrad serve`.
#
# Why a script: the image is configured with NERFGRAD_* variables (docker run -e, compose,
# Kubernetes env). Each variable that is set and non-empty becomes the `nerfgrad serve` flag of the
# same name; unset ones leave the CLI's own default, so defaults live in one place (cli.py).
# Arguments that start with '-' are appended, so `docker run IMAGE --threads 4` overrides the
# environment (argparse keeps the last value). Any other first argument is run as a command
# instead, e.g. `docker run IMAGE nerfgrad nerf eval /opt/nerfgrad/scenes/lego/nerf`.
# `exec` matters: the server becomes PID 1 and receives SIGTERM itself, and drains on it.
set -eu

if [ "$#" -gt 0 ] && [ "${1#-}" = "$1" ]; then
    exec "$@"
fi

# Prepended in reverse, so the final order is scenes, host, ports, threads, batching, then "$@".
for pair in \
    "queue-size=${NERFGRAD_QUEUE_SIZE:-}" \
    "max-wait-us=${NERFGRAD_MAX_WAIT_US:-}" \
    "max-batch-points=${NERFGRAD_MAX_BATCH_POINTS:-}" \
    "threads=${NERFGRAD_THREADS:-}" \
    "grpc-port=${NERFGRAD_GRPC_PORT:-}" \
    "http-port=${NERFGRAD_HTTP_PORT:-}" \
    "host=${NERFGRAD_HOST:-}" \
    "scenes=${NERFGRAD_SCENES:-}"
do
    value="${pair#*=}"
    if [ -n "$value" ]; then
        set -- "--${pair%%=*}" "$value" "$@"
    fi
done

echo "nerfgrad-entrypoint: nerfgrad serve $*" >&2
exec nerfgrad serve "$@"
