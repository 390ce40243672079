# CPU image for every node of a pgsim Ray cluster (head and workers alike): pgsim, its pinned dependencies, and the
# Vulkan driver SAPIEN (ManiSkill3's simulator) needs even for state observations.
# Build from the repository root:  docker build -f docker/cpu.Dockerfile -t pgsim/cpu:0.1.0 .
# or, where no registry is reachable, `make image` (scripts/image.py: podman, on a base debootstrapped from Debian's
# archive that stands in for BASE; see docker/README.md).
#
# Debian's own Python (3.11 on bookworm) in a venv, so the base is plain Debian and a root file system made by
# `debootstrap --variant=minbase bookworm` (plus the slim image's dpkg excludes) is a faithful stand-in for it.
ARG BASE=debian:12.11-slim
FROM ${BASE}

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    RAY_USAGE_STATS_ENABLED=0 \
    VIRTUAL_ENV=/opt/venv \
    PATH=/opt/venv/bin:$PATH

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
        python3 python3-venv libx11-6 libegl1 ca-certificates procps wget; \
    mesa="$(dpkg-query -W -f='${Version}' mesa-vulkan-drivers)"; \
    dpkg --compare-versions "$mesa" ge 24.3 || { echo "mesa-vulkan-drivers $mesa is older than 24.3" >&2; exit 1; }; \
    rm -rf /var/lib/apt/lists/*; \
    python3 -m venv /opt/venv

WORKDIR /opt/pgsim

# torch first, with the pins of pyproject.toml: pip then resolves the package against an installed torch instead of
# picking one itself. TORCH_INDEX_URL may name PyTorch's CPU-only wheel index (about 3 GB smaller than the default
# CUDA wheels, same version numbers up to a +cpu label); left empty, the default index serves the CUDA build.
# PIP_OPTIONS: extra pip options for every install, e.g. the host's own package indexes (scripts/image.py passes
# them, with their folders mounted read-only into the build); nothing of them stays in the image.
ARG TORCH_INDEX_URL=
ARG PIP_OPTIONS=
RUN pip install $PIP_OPTIONS ${TORCH_INDEX_URL:+--index-url "$TORCH_INDEX_URL"} torch==2.14.1 torchvision==0.29.1

# The dependency pins of pyproject.toml next, in a layer of their own: a change to pgsim's sources then rebuilds
# the image in seconds instead of reinstalling Ray, ManiSkill and the rest.
COPY pyproject.toml README.md ./
RUN python3 -c "import tomllib; print(*tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies'], sep='\n')" \
        > /tmp/pins.txt \
    && pip install $PIP_OPTIONS -r /tmp/pins.txt \
    && rm /tmp/pins.txt

# The sources go to /usr/src/pgsim, not the working directory: run from a folder holding `pgsim/`, Python (and every
# Ray worker, which gets the driver's working directory on its path) would import that folder instead of the
# installed package and find no pgsim.orchestrator in it (the package maps orchestrator/ etc. into pgsim.*).
COPY pgsim /usr/src/pgsim/pgsim
COPY schema /usr/src/pgsim/schema
COPY store /usr/src/pgsim/store
COPY workers /usr/src/pgsim/workers
COPY orchestrator /usr/src/pgsim/orchestrator
COPY analysis /usr/src/pgsim/analysis
COPY dags /usr/src/pgsim/dags
COPY claims /usr/src/pgsim/claims
COPY dags dags
COPY docker/verify_image.py docker/verify_image.py
RUN cp pyproject.toml README.md /usr/src/pgsim/ \
    && pip install $PIP_OPTIONS --no-deps /usr/src/pgsim \
    && rm -rf /usr/src/pgsim \
    && pip check \
    && python docker/verify_image.py --vulkan

# A cheap smoke run of the image: check the paper grid's spec. The Ray cluster launcher and KubeRay replace it.
CMD ["pgsim", "validate", "dags/paper-131k.yaml"]
