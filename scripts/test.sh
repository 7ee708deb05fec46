#!/usr/bin/env bash
# The whole test suite, from a fresh clone: installs the system packages the
# tests need (when run as root on Debian), then runs cargo test.
set -euo pipefail
cd "$(dirname "$0")/.."

# System packages: python3 for the contract checker; Vulkan (lavapipe) and
# Chromium arrive with the render and report stages.
need=()
command -v python3 >/dev/null 2>&1 || need+=(python3)
if [ ${#need[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}"
  else
    echo "scripts/test.sh: please install: ${need[*]}" >&2
    exit 2
  fi
fi

cargo test --locked "$@"
