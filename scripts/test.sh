#!/usr/bin/env bash
# Every test: Rust (cargo test), the C examples via CTest against the installed package, a
# pkg-config build, and the installed Python package (pytest, which also runs the README's
# Python and C snippets).
#
# One build of the crate and its dependencies serves all of them: the tests run under
# `cargo test --release`, whose profile (bench, inheriting release) compiles exactly what
# `cargo build --release --lib` does, so the CMake build and `pip install .` that follow find
# target/release up to date instead of compiling everything a second time.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"
ensure_tools
cd "$ROOT"

step "cargo fetch"
cargo fetch --locked
step "cargo test --release (builds the library once for every step below)"
cargo test --release --locked --offline

step "CMake build + install to $PREFIX (cargo: up to date)"
build_and_install
build_examples
step "ctest"
(cd "$BUILD/c_examples" && ctest --output-on-failure)

if command -v pkg-config >/dev/null; then
  step "pkg-config consumer"
  export PKG_CONFIG_PATH="$PREFIX/lib/pkgconfig"
  # shellcheck disable=SC2046 # word splitting of the flags is intended
  cc -std=c11 -Wall -Wextra -Werror -o "$BUILD/linear_example_pkgconfig" c_examples/linear_example.c \
    $(pkg-config --cflags --libs diffmpc) -lm -Wl,-rpath,"$(pkg-config --variable=libdir diffmpc)"
  "$BUILD/linear_example_pkgconfig" >/dev/null
  unset PKG_CONFIG_PATH
else
  step "pkg-config not installed: skipping the pkg-config consumer check"
fi

step "pip install . (into $VENV)"
install_python
step "pytest (the installed package, the README's snippets)"
# From the repository root nothing puts python/ on sys.path: `import diffmpc` is the installed one.
DIFFMPC_PREFIX="$PREFIX" python -m pytest -q python/tests
step "all tests passed"
