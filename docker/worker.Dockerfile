# syntax=docker/dockerfile:1
# A GORDON RL worker: client-py in /opt/venv, running the stub-env worker against the
# reward server at server:50051 (the compose service name).
#   docker build -f docker/worker.Dockerfile -t gordon-worker .
#   docker build -f docker/worker.Dockerfile --build-arg MANISKILL=1 -t gordon-worker:maniskill .
FROM python:3.11-slim-bookworm

# 1: also install the ManiSkill3 variant (Vulkan drivers, mani-skill, CPU torch, SB3).
ARG MANISKILL=0

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    GORDON_VENV=/opt/venv \
    PATH=/opt/venv/bin:$PATH

RUN useradd --uid 10001 --user-group --create-home --shell /usr/sbin/nologin gordon

# ManiSkill3 layer first: it is the heavy, slow-changing one, so client-py edits do not
# rebuild it. Its Python packages go into the same venv client-py is installed into
# (setup_python keeps an existing venv). mesa-vulkan-drivers (lavapipe, for SAPIEN's
# Vulkan renderer) comes from bookworm-backports for its newer Mesa; it is not
# version-pinned (DL3008) because backports drops superseded versions, so a pin would
# break the build within weeks. torch is the CPU wheel, from PyTorch's own index.
# hadolint ignore=DL3008
RUN if [ "$MANISKILL" = 1 ]; then \
      echo "deb http://deb.debian.org/debian bookworm-backports main" > /etc/apt/sources.list.d/backports.list \
   && apt-get update \
   && apt-get install -y --no-install-recommends -t bookworm-backports mesa-vulkan-drivers \
   && rm -rf /var/lib/apt/lists/* \
   && python -m venv "$GORDON_VENV" \
   && "$GORDON_VENV/bin/python" -m pip install --no-cache-dir \
        --index-url https://download.pytorch.org/whl/cpu torch==2.8.0 \
   && "$GORDON_VENV/bin/python" -m pip install --no-cache-dir \
        mani-skill==3.0.1 stable-baselines3==2.9.2 "numpy<2" ; \
    fi

WORKDIR /opt/gordon
COPY scripts/lib.sh scripts/setup-python.sh scripts/
COPY client-py/ client-py/
# The same install CI does (lib.sh's setup_python), into GORDON_VENV=/opt/venv.
RUN bash scripts/setup-python.sh

USER 10001:10001
WORKDIR /home/gordon
# A stub worker loop: scripted episodes of the stub env, rewards from the server. The
# client waits for the server's channel (10 s) and Score waits for readiness; compose
# restarts the worker if the server was not up yet.
CMD ["python", "-m", "gordon_client.worker", "--target", "server:50051", \
     "--env", "gordon/StubPlace1-v0", "--task", "stub-place1", \
     "--policy", "scripted", "--episodes", "1000000", "--every", "50"]
