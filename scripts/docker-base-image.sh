#!/usr/bin/env bash
# Build a local Debian bookworm + Python 3.11 base image for the nerfgrad Dockerfile, from Debian's
# own packages, for machines that reach a Debian mirror but no container registry.
#
# Why: the Dockerfile's default BASE_IMAGE is python:3.11-slim from Docker Hub. Where no registry is
# reachable, `debootstrap` + `docker import` give an equivalent base (python3.11 at /usr/bin/python3,
# venv and pip, CA certificates), which the build takes with --build-arg BASE_IMAGE=<this tag>.
#
# Usage: scripts/docker-base-image.sh [TAG]        (default TAG: nerfgrad-base:bookworm)
# Env:   MIRROR (default http://deb.debian.org/debian), SUITE (default bookworm), DOCKER (default docker)
# Needs: root, debootstrap, a running Docker daemon. Heavy I/O: run it under nice/ionice on shared hosts.
set -euo pipefail

TAG="${1:-nerfgrad-base:bookworm}"
SUITE="${SUITE:-bookworm}"
MIRROR="${MIRROR:-http://deb.debian.org/debian}"
DOCKER="${DOCKER:-docker}"

if [ "$(id -u)" -ne 0 ]; then echo "error: debootstrap needs root" >&2; exit 1; fi
command -v debootstrap >/dev/null || { echo "error: apt-get install debootstrap" >&2; exit 1; }

ROOTFS="$(mktemp -d /tmp/nerfgrad-rootfs.XXXXXX)"
trap 'rm -rf "$ROOTFS"' EXIT

# minbase: dpkg, apt and the Essential set only; python3-venv/pip are what the build stage needs.
debootstrap --variant=minbase \
  --include=python3,python3-venv,python3-pip,ca-certificates \
  "$SUITE" "$ROOTFS" "$MIRROR"

# Slim it the way the official slim images do: no apt lists, caches, docs, man pages or locales.
rm -rf "$ROOTFS"/var/lib/apt/lists/* "$ROOTFS"/var/cache/apt/*.bin "$ROOTFS"/var/cache/apt/archives/*.deb \
       "$ROOTFS"/usr/share/doc/* "$ROOTFS"/usr/share/man/* "$ROOTFS"/usr/share/info/* \
       "$ROOTFS"/var/log/*.log "$ROOTFS"/tmp/*
find "$ROOTFS"/usr/share/locale -mindepth 1 -maxdepth 1 ! -name 'locale.alias' -exec rm -rf {} + 2>/dev/null || true

tar --numeric-owner -C "$ROOTFS" -c . | "$DOCKER" import \
  --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
  --change 'ENV LANG=C.UTF-8' \
  --change 'CMD ["python3"]' \
  - "$TAG"

"$DOCKER" run --rm "$TAG" python3 -c 'import sys, ssl, venv; print("base ok:", sys.version.split()[0], ssl.OPENSSL_VERSION)'
"$DOCKER" image ls "$TAG"
