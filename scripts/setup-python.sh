#!/usr/bin/env bash
# Installs client-py (editable, with its dev extras) into the venv at ${GORDON_VENV:-.venv},
# creating the venv if needed: lib.sh's setup_python, as scripts/test.sh and
# docker/worker.Dockerfile (GORDON_VENV=/opt/venv) run it.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/lib.sh"
setup_python
