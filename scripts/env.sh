# Sourced by the scripts: puts a project-local Python venv (.venv, or $DIFFMPC_VENV) with numpy,
# pytest, cffi, matplotlib, scikit-build-core and -- when the machine has none -- CMake on PATH,
# creating it on first use. Needs python3 with the venv module, and network access to PyPI the
# first time only.
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${DIFFMPC_VENV:-$ROOT/.venv}"
BUILD="${DIFFMPC_BUILD:-$ROOT/build}"
PREFIX="$BUILD/install"
STARTED=$(date +%s)

# A progress line with the time since the script started, so a log never sits silent.
step() {
  local elapsed=$(( $(date +%s) - STARTED ))
  printf '==> [%02d:%02d] %s\n' $((elapsed / 60)) $((elapsed % 60)) "$*"
}

ensure_tools() {
  command -v cargo >/dev/null || { echo "cargo not found: install Rust first (https://rustup.rs)" >&2; exit 1; }
  command -v cc >/dev/null || { echo "no C compiler (cc) found: install gcc" >&2; exit 1; }
  if [ ! -x "$VENV/bin/python" ]; then
    step "creating $VENV"
    python3 -m venv "$VENV"
  fi
  local missing=()
  "$VENV/bin/python" -c "import numpy, pytest, cffi, matplotlib, scikit_build_core" 2>/dev/null \
    || missing+=(-r "$ROOT/python/requirements-dev.txt")
  # The EPICS example (c_examples/epics): Channel Access (libca, cadef.h) and the soft IOC.
  "$VENV/bin/python" -c "import epicscorelibs.path, softioc" 2>/dev/null \
    || missing+=(-r "$ROOT/c_examples/epics/requirements.txt")
  if ! command -v cmake >/dev/null && [ ! -x "$VENV/bin/cmake" ]; then
    missing+=("cmake==3.31.6")  # this machine has no CMake: use the PyPI wheel
  fi
  if [ ${#missing[@]} -gt 0 ]; then
    step "installing ${missing[*]} into $VENV"
    "$VENV/bin/python" -m pip install --quiet --disable-pip-version-check "${missing[@]}"
  fi
  export PATH="$VENV/bin:$PATH"
}

# Builds the release library with cargo (through CMake) and installs the C package to $PREFIX
# (the library stripped of its debug info).
build_and_install() {
  (cd "$ROOT" && cargo fetch --locked)  # the only step that may touch the network (crates.io)
  cmake -S "$ROOT" -B "$BUILD/diffmpc" -DCMAKE_INSTALL_PREFIX="$PREFIX" >/dev/null
  cmake --build "$BUILD/diffmpc"
  cmake --install "$BUILD/diffmpc" >/dev/null
}

# Configures and builds the C examples against the installed package.
build_examples() {
  cmake -S "$ROOT/c_examples" -B "$BUILD/c_examples" -DCMAKE_PREFIX_PATH="$PREFIX" -DEPICS_PYTHON="$VENV/bin/python" >/dev/null
  cmake --build "$BUILD/c_examples"
}

# Installs the Python package into the venv exactly as `pip install .` does, but with the venv's
# build backend (no isolated build environment to download) and the dependencies already there.
# Cargo finds target/release up to date, so this only copies the library into the wheel.
install_python() {
  python -m pip install --quiet --disable-pip-version-check --no-build-isolation --no-deps \
    --config-settings=cmake.define.DIFFMPC_CARGO_OFFLINE=ON "$ROOT"
}
