#!/usr/bin/env bash
# Make sure Debian's podman, runc and debootstrap are installed: `make image` (scripts/image.py) makes a Debian base
# with debootstrap and builds pgsim's image with podman, and tests/test_image.py runs a study and a Ray cluster in
# its containers. podman's settings for this machine are docker/containers.conf (runc, cgroupfs, no default
# ulimits), which the scripts name through CONTAINERS_CONF. Idempotent.
set -euo pipefail
. "$(dirname "$0")/apt_ensure.sh"
apt_ensure "the container image and its tests" \
  "command -v podman && command -v runc && command -v debootstrap && command -v tar" podman runc debootstrap tar
