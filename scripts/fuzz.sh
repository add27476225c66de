#!/usr/bin/env bash
# The C ABI's own fuzzer (examples/fuzz_abi.rs, issue 14): structured cases from a seeded stream,
# run in child processes so an abort or a hang is a reported failure. Bounded for CI.
#
#   scripts/fuzz.sh [SECONDS] [SEED]      (defaults: 150 s, a fixed seed; at most 180 s in CI)
#
# A failing case is printed with the command that replays it (fuzz_abi --show SEED CASE).
# FUZZ_JOBS sets the number of parallel children (default 2).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
seconds="${1:-150}"
seed="${2:-24301}"
jobs="${FUZZ_JOBS:-2}"
# The release profile is what scripts/test.sh (`cargo test --release`, which builds the examples
# too) already built: reusing it costs no second optimised build of the library.
cargo build --locked --release --example fuzz_abi
exec target/release/examples/fuzz_abi --seconds "$seconds" --seed "$seed" --jobs "$jobs"
