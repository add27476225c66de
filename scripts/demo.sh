#!/usr/bin/env bash
# The main demo: builds and installs libdiffmpc, builds the C examples against the installed
# package, and runs
# - the linear-plant example (rollout, exact gradient vs central differences, and a closed loop
#   of MPC + online parameter estimation), then
# - the paper's accelerator experiment (11 closed-loop steps of MPC with beam estimation on the
#   IPF beamline, the paper's solvers beside diffmpc's), writing CSV and SVG figures to build/demo/.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"
ensure_tools
build_and_install
build_examples
echo "==> $BUILD/c_examples/linear_example"
"$BUILD/c_examples/linear_example"
mkdir -p "$BUILD/demo"
echo "==> $BUILD/c_examples/ipf_mpc --out $BUILD/demo"
"$BUILD/c_examples/ipf_mpc" --out "$BUILD/demo"
