#!/usr/bin/env bash
# The main demo: builds and installs libdiffmpc (the C package and the Python package), builds the
# C examples against the installed package, and runs
# - the linear-plant example (rollout, exact gradient vs central differences, and a closed loop
#   of MPC + online parameter estimation), then
# - the paper's accelerator experiment (11 closed-loop steps of MPC with beam estimation on the
#   IPF beamline, the paper's solvers beside diffmpc's), writing CSV tables to build/demo/,
# and draws the paper's figures from those tables (PNG and SVG, diffmpc.plots).
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"
ensure_tools
step "CMake build + install to $PREFIX"
build_and_install
build_examples
step "pip install . (into $VENV)"
install_python
step "$BUILD/c_examples/linear_example"
"$BUILD/c_examples/linear_example"
mkdir -p "$BUILD/demo"
step "$BUILD/c_examples/ipf_mpc --out $BUILD/demo"
"$BUILD/c_examples/ipf_mpc" --out "$BUILD/demo"
step "python -m diffmpc.plots $BUILD/demo"
python -m diffmpc.plots "$BUILD/demo"
step "done: tables and figures in $BUILD/demo"
