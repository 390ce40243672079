# CPU image for every node of a pgsim Ray cluster (head and workers alike): pgsim, its pinned dependencies, and the
# Vulkan driver SAPIEN (ManiSkill3's simulator) needs even for state observations.
# Build from the repository root:  docker build -f docker/cpu.Dockerfile -t pgsim/cpu:0.1.0 .
# Not built here: these machines have no Docker engine (see docker/README.md). tests/test_docker.py parses it.
FROM python:3.11.13-slim-bookworm

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    RAY_USAGE_STATS_ENABLED=0

# Debian 12's Mesa 22.3 lavapipe is refused by SAPIEN; Mesa >= 24.3 works and bookworm-backports has it. As in
# scripts/ensure_vulkan.sh, the backports suite reuses the mirror of the base image's own apt sources. The version
# check fails the build rather than shipping an image whose every ManiSkill cell would fail.
# wget and procps: KubeRay's health probes and `ray stop` use them.
RUN set -eux; \
    mirror="$(awk '/^URIs:/ {print $2; exit}' /etc/apt/sources.list.d/debian.sources)"; \
    printf 'Types: deb\nURIs: %s\nSuites: bookworm-backports\nComponents: main\nSigned-By: /usr/share/keyrings/debian-archive-keyring.gpg\n' \
        "$mirror" > /etc/apt/sources.list.d/bookworm-backports.sources; \
    apt-get update; \
    DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
        -t bookworm-backports mesa-vulkan-drivers libvulkan1; \
    DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
        libx11-6 libegl1 ca-certificates procps wget; \
    mesa="$(dpkg-query -W -f='${Version}' mesa-vulkan-drivers)"; \
    dpkg --compare-versions "$mesa" ge 24.3 || { echo "mesa-vulkan-drivers $mesa is older than 24.3" >&2; exit 1; }; \
    rm -rf /var/lib/apt/lists/*

WORKDIR /opt/pgsim

# torch first, with the pins of pyproject.toml: pip then resolves the package against an installed torch instead of
# picking one itself. TORCH_INDEX_URL may name PyTorch's CPU-only wheel index (about 3 GB smaller than the default
# CUDA wheels, same version numbers up to a +cpu label); left empty, the default index serves the CUDA build.
ARG TORCH_INDEX_URL=
RUN pip install ${TORCH_INDEX_URL:+--index-url "$TORCH_INDEX_URL"} torch==2.14.1 torchvision==0.29.1

COPY pyproject.toml README.md ./
COPY pgsim pgsim
COPY schema schema
COPY store store
COPY workers workers
COPY orchestrator orchestrator
COPY analysis analysis
COPY dags dags
COPY docker/verify_image.py docker/verify_image.py
# The package with the dependency pins of pyproject.toml; then fail the build unless every pin is what got
# installed and SAPIEN finds the lavapipe Vulkan device.
RUN pip install . \
    && pip check \
    && python docker/verify_image.py --vulkan

# A cheap smoke run of the image: check the paper grid's spec. The Ray cluster launcher and KubeRay replace it.
CMD ["pgsim", "validate", "dags/paper-131k.yaml"]
