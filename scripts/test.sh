#!/usr/bin/env bash
# Every test: Rust (cargo test), the C examples via CTest against the installed package, a
# pkg-config build, and the Python module (pytest).
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"
ensure_tools
cd "$ROOT"

echo "==> cargo test"
cargo test --locked

echo "==> CMake build + install to $PREFIX"
build_and_install
build_examples
echo "==> ctest"
(cd "$BUILD/c_examples" && ctest --output-on-failure)

if command -v pkg-config >/dev/null; then
  echo "==> pkg-config consumer"
  export PKG_CONFIG_PATH="$PREFIX/lib/pkgconfig"
  # shellcheck disable=SC2046 # word splitting of the flags is intended
  cc -std=c11 -Wall -Wextra -Werror $(pkg-config --cflags diffmpc) c_examples/linear_example.c \
    -o "$BUILD/linear_example_pkgconfig" $(pkg-config --libs diffmpc) -lm -Wl,-rpath,"$PREFIX/lib"
  "$BUILD/linear_example_pkgconfig" >/dev/null
else
  echo "==> pkg-config not installed: skipping the pkg-config consumer check"
fi

echo "==> pytest"
DIFFMPC_LIB="$PREFIX/lib/libdiffmpc.so.0" python -m pytest -q python/tests
echo "==> all tests passed"
