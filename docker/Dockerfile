# zflock node image: every zflock program (router, world, agent, record, run, analyze) in one image.
# Build from the repository root:  docker build -f docker/Dockerfile -t zflock .
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /opt/zflock
COPY . /opt/zflock
RUN pip install /opt/zflock && useradd --create-home --uid 1000 zflock && mkdir -p /runs && chown zflock /runs
USER zflock
WORKDIR /runs
ENTRYPOINT ["zflock"]
CMD ["--help"]
