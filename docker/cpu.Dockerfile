# CPU worker image for a Ray cluster running pgsim cells (head and workers use the same image).
# Build from the repository root:  docker build -f docker/cpu-worker.Dockerfile -t pgsim-cpu .
# Not built in CI: the machines here have no Docker engine.
FROM python:3.11-slim-bookworm
WORKDIR /opt/pgsim
COPY pyproject.toml README.md ./
COPY pgsim pgsim
COPY schema schema
COPY store store
COPY workers workers
COPY orchestrator orchestrator
COPY analysis analysis
COPY dags dags
RUN pip install --no-cache-dir torch==2.14.1 torchvision==0.29.1 && pip install --no-cache-dir .
CMD ["ray", "start", "--head", "--block", "--dashboard-host=127.0.0.1"]
