#!/usr/bin/env bash
# The main demo: builds and installs libdiffmpc, builds the C examples against the installed
# package, and runs the paper's accelerator experiment (ipf_mpc: 11 closed-loop steps of MPC on the
# IPF beamline with online estimation of the incoming beam, the paper's solvers beside diffmpc's),
# writing its CSV files and figures into build/results/.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"
ensure_tools
build_and_install
build_examples
mkdir -p "$BUILD/results"
echo "==> $BUILD/c_examples/ipf_mpc --out $BUILD/results"
"$BUILD/c_examples/ipf_mpc" --out "$BUILD/results"
