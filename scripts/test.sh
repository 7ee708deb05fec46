#!/usr/bin/env bash
# The whole test suite, from a fresh clone: installs the system packages the
# tests need (when run as root on Debian), then runs cargo test.
#
#   python3             the DESIGN.md contract checker (tests/tools/check-results)
#   mesa-vulkan-drivers lavapipe, the software Vulkan adapter the render tests use
#   chromium            headless browser test of the HTML report
#   tmux                end-to-end test of the operator TUI
#   python3-numpy       the peer baseline of `bench` (tests/bench.rs checks it agrees)
#
# When the packages are present, the tests that need them are required to run
# (ABTF_REQUIRE_GPU_ADAPTER, ABTF_REQUIRE_BROWSER, ABTF_REQUIRE_TMUX,
# ABTF_REQUIRE_NUMPY); without them those tests
# print a notice and pass, so a developer machine without root still works.
set -euo pipefail
cd "$(dirname "$0")/.."

have_lavapipe() { compgen -G "/usr/share/vulkan/icd.d/lvp_icd*.json" >/dev/null; }
have_chromium() { command -v chromium >/dev/null 2>&1; }
have_tmux() { command -v tmux >/dev/null 2>&1; }

need=()
command -v python3 >/dev/null 2>&1 || need+=(python3)
have_lavapipe || need+=(mesa-vulkan-drivers)
have_chromium || need+=(chromium)
have_tmux || need+=(tmux)
# The system interpreter too: a pyenv or venv python3 ahead on PATH lacks
# the Debian package (bench looks for numpy in both, src/bench/numpy.rs).
have_numpy() {
  python3 -c 'import numpy' >/dev/null 2>&1 || { [ -x /usr/bin/python3 ] && /usr/bin/python3 -c 'import numpy' >/dev/null 2>&1; }
}
have_numpy || need+=(python3-numpy)
if [ ${#need[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}"
  else
    echo "scripts/test.sh: not root: please install ${need[*]} (tests needing them will be skipped)" >&2
  fi
fi
command -v python3 >/dev/null 2>&1 || { echo "scripts/test.sh: python3 is required" >&2; exit 2; }
if have_lavapipe; then export ABTF_REQUIRE_GPU_ADAPTER=1; fi
if have_chromium; then export ABTF_REQUIRE_BROWSER=1; fi
if have_tmux; then export ABTF_REQUIRE_TMUX=1; fi
if have_numpy; then export ABTF_REQUIRE_NUMPY=1; fi

cargo test --locked "$@"
