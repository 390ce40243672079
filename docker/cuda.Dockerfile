# CUDA image for GPU nodes of a pgsim Ray cluster: ManiSkill3 cells with sim_backend physx_cuda (or auto) and
# SAPIEN rendering through the NVIDIA Vulkan driver that the NVIDIA container toolkit mounts from the host.
# torch 2.14.1's default wheels are built against CUDA 13.0 (needs an NVIDIA driver >= 580 on the host).
# Build from the repository root:  docker build -f docker/cuda.Dockerfile -t pgsim/cuda:0.1.0 .
# Not built here: these machines have no Docker engine (see docker/README.md). tests/test_docker.py parses it.
# BASE: scripts/image.py build --cuda, where this base cannot be pulled, builds every later step on the
# debootstrapped Debian 12 base instead (its python3.11, libvulkan1, libegl1 have the same names) and tags the
# result as a stand-in (docker/README.md): torch's wheels carry their own CUDA libraries, so what that image lacks
# is the CUDA base's runtime libraries and a driver, which no build here can check.
ARG BASE=nvidia/cuda:13.0.1-runtime-ubuntu22.04
FROM ${BASE}

# graphics: the toolkit mounts the driver's Vulkan/EGL libraries (libGLX_nvidia, libEGL_nvidia) only when asked.
ENV NVIDIA_VISIBLE_DEVICES=all \
    NVIDIA_DRIVER_CAPABILITIES=compute,utility,graphics \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    RAY_USAGE_STATS_ENABLED=0 \
    PATH=/opt/venv/bin:$PATH

# Python 3.11 from Ubuntu 22.04's own archive, in a venv so pip never touches the system's Python.
# libvulkan1 is the Vulkan loader; the ICD file points it at the driver library the toolkit mounts (the toolkit
# mounts the library but, on many hosts, not this JSON), which is how SAPIEN finds the GPU.
RUN set -eux; \
    apt-get update; \
    DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
        python3.11 python3.11-venv libvulkan1 libegl1 libx11-6 ca-certificates procps wget; \
    rm -rf /var/lib/apt/lists/*; \
    python3.11 -m venv /opt/venv; \
    mkdir -p /usr/share/vulkan/icd.d /usr/share/glvnd/egl_vendor.d; \
    printf '{"file_format_version": "1.0.0", "ICD": {"library_path": "libGLX_nvidia.so.0", "api_version": "1.3.0"}}\n' \
        > /usr/share/vulkan/icd.d/nvidia_icd.json; \
    printf '{"file_format_version": "1.0.0", "ICD": {"library_path": "libEGL_nvidia.so.0"}}\n' \
        > /usr/share/glvnd/egl_vendor.d/10_nvidia.json

WORKDIR /opt/pgsim

# torch first, with the pins of pyproject.toml (the default index serves its CUDA 13.0 build). PIP_OPTIONS: extra
# pip options, e.g. a local package index (scripts/image.py passes the host's); nothing of them stays in the image.
ARG PIP_OPTIONS=
RUN pip install $PIP_OPTIONS torch==2.14.1 torchvision==0.29.1

# The dependency pins of pyproject.toml in a layer of their own, then the package (as in cpu.Dockerfile).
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
    && python docker/verify_image.py

CMD ["pgsim", "validate", "dags/paper-131k.yaml"]
