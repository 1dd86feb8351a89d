#!/usr/bin/env bash
# Set-up for ManiSkill3 workers, one command, idempotent:
#   1. SAPIEN needs a Vulkan device: Mesa >= 24.3 (lavapipe on CPU-only machines). On Debian
#      bookworm that is mesa-vulkan-drivers from bookworm-backports (bookworm's 22.3 fails
#      with "failed to find a rendering device").
#   2. client-py with its dev and maniskill extras (mani-skill 3.0.1, torch, numpy<2 for
#      mplib, stable-baselines3, tensorboard) in ${GORDON_VENV:-.venv}.
#   3. Checks that a ManiSkill3 env resets and that its scene extracts.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/lib.sh"

MESA_MIN=24.3

mesa_version() { dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null || true; }

setup_vulkan() {
  local v
  v="$(mesa_version)"
  if [ -n "$v" ] && dpkg --compare-versions "$v" ge "$MESA_MIN"; then
    echo "mesa-vulkan-drivers $v (>= $MESA_MIN)"
    return
  fi
  local sudo=""
  [ "$(id -u)" -eq 0 ] || sudo="sudo"
  # shellcheck disable=SC1091
  . /etc/os-release
  if [ "${VERSION_CODENAME:-}" != "bookworm" ]; then
    echo "need mesa-vulkan-drivers >= $MESA_MIN (have '${v:-none}'); install it for ${PRETTY_NAME:-this OS} and rerun" >&2
    exit 1
  fi
  local list=/etc/apt/sources.list.d/bookworm-backports.sources
  if ! grep -rqs "bookworm-backports" /etc/apt/sources.list /etc/apt/sources.list.d/; then
    printf 'Types: deb\nURIs: http://deb.debian.org/debian\nSuites: bookworm-backports\nComponents: main\nSigned-By: /usr/share/keyrings/debian-archive-keyring.gpg\n' \
      | $sudo tee "$list" >/dev/null
  fi
  $sudo apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends \
    -t bookworm-backports mesa-vulkan-drivers libvulkan1
  echo "mesa-vulkan-drivers $(mesa_version)"
}

setup_vulkan
setup_python
"$PY" -m pip install --quiet -e "$ROOT/client-py[dev,maniskill]"
"$PY" -m gordon_client.maniskill.check
