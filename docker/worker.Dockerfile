# syntax=docker/dockerfile:1
# A GORDON RL worker: client-py in /opt/venv, running the stub-env worker against the
# reward server at server:50051 (the compose service name).
#   docker build -f docker/worker.Dockerfile -t gordon-worker .
#   docker build -f docker/worker.Dockerfile --build-arg MANISKILL=1 -t gordon-worker:maniskill .
FROM python:3.11-slim-bookworm

# 1: also install the ManiSkill3 variant (Vulkan drivers, mani-skill, torch, SB3).
ARG MANISKILL=0

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    GORDON_VENV=/opt/venv \
    PATH=/opt/venv/bin:$PATH

RUN useradd --uid 10001 --user-group --create-home --shell /usr/sbin/nologin gordon

WORKDIR /opt/gordon
COPY scripts/lib.sh scripts/setup-python.sh scripts/setup-maniskill.sh scripts/
COPY client-py/ client-py/
# The same install CI does, into GORDON_VENV=/opt/venv: lib.sh's setup_python, or with
# MANISKILL=1 scripts/setup-maniskill.sh (Mesa >= 24.3 from bookworm-backports for SAPIEN's
# Vulkan renderer, client-py[maniskill]: mani-skill 3.0.1, torch, SB3, numpy<2; then a
# ManiSkill3 env reset as a check).
RUN if [ "$MANISKILL" = 1 ]; then bash scripts/setup-maniskill.sh && rm -rf /var/lib/apt/lists/*; \
    else bash scripts/setup-python.sh; fi

USER 10001:10001
WORKDIR /home/gordon
# A stub worker loop: scripted episodes of the stub env, rewards from the server. The
# client waits for the server's channel (10 s) and Score waits for readiness; compose
# restarts the worker if the server was not up yet.
# dns:///server:50051 --replicas: every replica the compose service `server` has.
CMD ["python", "-m", "gordon_client.worker", "--target", "dns:///server:50051", "--replicas", \
     "--env", "gordon/StubPlace1-v0", "--task", "stub-place1", \
     "--policy", "scripted", "--episodes", "1000000", "--every", "50"]
