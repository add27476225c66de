# Sourced by the scripts: puts a project-local Python venv (.venv, or $DIFFMPC_VENV) with numpy,
# pytest, cffi and -- when the machine has none -- CMake on PATH, creating it on first use.
# Needs python3 with the venv module, and network access to PyPI the first time only.
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${DIFFMPC_VENV:-$ROOT/.venv}"
BUILD="${DIFFMPC_BUILD:-$ROOT/build}"
PREFIX="$BUILD/install"

ensure_tools() {
  command -v cargo >/dev/null || { echo "cargo not found: install Rust first (https://rustup.rs)" >&2; exit 1; }
  command -v cc >/dev/null || { echo "no C compiler (cc) found: install gcc" >&2; exit 1; }
  if [ ! -x "$VENV/bin/python" ]; then
    echo "==> creating $VENV"
    python3 -m venv "$VENV"
  fi
  local missing=()
  "$VENV/bin/python" -c "import numpy, pytest, cffi" 2>/dev/null \
    || missing+=(-r "$ROOT/python/requirements-dev.txt")
  if ! command -v cmake >/dev/null && [ ! -x "$VENV/bin/cmake" ]; then
    missing+=("cmake==3.31.6")  # this machine has no CMake: use the PyPI wheel
  fi
  if [ ${#missing[@]} -gt 0 ]; then
    echo "==> installing ${missing[*]} into $VENV"
    "$VENV/bin/python" -m pip install --quiet --disable-pip-version-check "${missing[@]}"
  fi
  export PATH="$VENV/bin:$PATH"
}

# Builds the release library with cargo (through CMake) and installs the C package to $PREFIX.
build_and_install() {
  (cd "$ROOT" && cargo fetch --locked)  # the only step that may touch the network (crates.io)
  cmake -S "$ROOT" -B "$BUILD/diffmpc" -DCMAKE_INSTALL_PREFIX="$PREFIX" >/dev/null
  cmake --build "$BUILD/diffmpc"
  cmake --install "$BUILD/diffmpc" >/dev/null
}

# Configures and builds the C examples against the installed package.
build_examples() {
  cmake -S "$ROOT/c_examples" -B "$BUILD/c_examples" -DCMAKE_PREFIX_PATH="$PREFIX" >/dev/null
  cmake --build "$BUILD/c_examples"
}
