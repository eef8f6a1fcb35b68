# zflock node image: every zflock program (router, world, agent, record, run, analyze) in one image.
# Build from the repository root:  docker build -f docker/Dockerfile -t zflock:latest .
# BASE: any Debian-like image with Python >= 3.11 and pip (default the official slim image; the
# tests use one made from Debian packages by mmdebstrap, where no registry is reachable).
ARG BASE=python:3.11-slim
FROM ${BASE}

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_BREAK_SYSTEM_PACKAGES=1 PIP_ROOT_USER_ACTION=ignore
WORKDIR /opt/zflock
COPY . /opt/zflock
RUN python3 -m pip install /opt/zflock && useradd --create-home --uid 1000 zflock && mkdir -p /runs && chown zflock /runs
USER zflock
WORKDIR /runs
ENTRYPOINT ["zflock"]
CMD ["--help"]
