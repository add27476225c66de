#!/usr/bin/env bash
# The main demo: builds and installs libdiffmpc, builds the C examples against the installed
# package, and runs the linear-plant example (rollout, exact gradient vs central differences,
# and a closed loop of MPC + online parameter estimation).
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"
ensure_tools
build_and_install
build_examples
echo "==> $BUILD/c_examples/linear_example"
"$BUILD/c_examples/linear_example"
