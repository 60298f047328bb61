#!/usr/bin/env bash
# Make a Debian bookworm base image with Python from Debian's own packages, for machines where no
# registry serves python:3.11-slim (docker pull fails) but a Debian mirror answers.
#   deploy/base-image.sh [NAME]     (default dbstereo-base:bookworm; kept if it already exists)
# Then: docker build --network host --build-arg BASE_IMAGE=dbstereo-base:bookworm -t dbstereo-service .
# The host's CA bundle is copied in, so pip inside the build trusts what the host trusts (a
# TLS-inspecting proxy in front of PyPI, for instance). Needs root (debootstrap) and a Docker engine.
set -euo pipefail
NAME=${1:-dbstereo-base:bookworm}
MIRROR=${DEBIAN_MIRROR:-http://deb.debian.org/debian}
SUITE=${DEBIAN_SUITE:-bookworm}

if docker image inspect "$NAME" >/dev/null 2>&1; then
  echo "base image $NAME exists"
  exit 0
fi
root=$(mktemp -d /var/tmp/dbstereo-base.XXXXXX)
trap 'rm -rf "$root"' EXIT
debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates "$SUITE" "$root" "$MIRROR"
# What a runtime image never reads: package lists and caches, docs, man pages, translations.
rm -rf "$root"/var/lib/apt/lists/* "$root"/var/cache/apt/* "$root"/var/cache/debconf/*-old \
       "$root"/usr/share/doc/* "$root"/usr/share/man/* "$root"/usr/share/info/* "$root"/usr/share/locale/* \
       "$root"/var/log/*.log
if [ -f /etc/ssl/certs/ca-certificates.crt ]; then
  cp /etc/ssl/certs/ca-certificates.crt "$root"/etc/ssl/certs/ca-certificates.crt
fi
tar -C "$root" -c . | docker import \
  -c 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin LANG=C.UTF-8' \
  -c 'CMD ["python3"]' - "$NAME"
docker image ls "$NAME"
