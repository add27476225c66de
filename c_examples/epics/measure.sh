#!/usr/bin/env bash
# The measurement of docs/results/epics_loop.md: the EPICS loop with the paper's solvers and with
# diffmpc's, at the IOC's default true beam (0.75, 1.3, 1.25, 0.8 x nominal), first with the
# default noise seed (full per-step tables), then the final estimate over several seeds.
# usage: measure.sh CONTROLLER PYTHON LIBDIFFMPC [SEEDS...]   (default seeds: 17 1 2 3 4)
set -u
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
controller="$1" python="$2" lib="$3"; shift 3
seeds=("$@"); [ ${#seeds[@]} -gt 0 ] || seeds=(17 1 2 3 4)
run() {  # run SEED VARIANT
  "$here/run_loop.sh" --mode loop --port 15104 --seed "$1" --controller "$controller" --python "$python" \
    --lib "$lib" -- --variant "$2" --check-beam 0.75,1.3,1.25,0.8 | grep -v '^ioc: reading'
}
for variant in paper diffmpc; do run 17 "$variant"; done
echo
echo "### final estimate over noise seeds"
echo
for seed in "${seeds[@]}"; do
  for variant in paper diffmpc; do
    out="$(run "$seed" "$variant")"
    err="$(printf '%s\n' "$out" | grep '^| 10 |' | awk -F'|' '{print $12}')"
    z="$(printf '%s\n' "$out" | sed -n 's/.*in standard errors: //p')"
    sd="$(printf '%s\n' "$out" | grep '^| 10 |' | awk -F'|' '{print $9 "/" $10}')"
    first="$(printf '%s\n' "$out" | sed -n 's/all 8 sizes below 14 mm from step \(.*\) on/\1/p')"
    echo "seed $seed, $variant: theta err after 11 steps$err; (theta_hat - true)/SE: $z; sigma_d x/y [mm]:$sd; all < 14 mm from step $first"
  done
done
