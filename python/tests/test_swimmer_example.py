"""The Python swimmer example at reduced length (3 cycles on the 64² grid with dt = 4 ms, one
gradient step on the gait per cycle, the estimator after every cycle) identifies the viscosity
and writes its outputs."""
import csv
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "examples"))
import swimmer_mpc  # noqa: E402


def test_swimmer_loop_identifies_the_viscosity(tmp_path):
    run = swimmer_mpc.run_loop("swimmer-small", cycles=3, variant="diffmpc", estimate_every=1,
                               window=5, gait_steps=1, dt=4e-3, progress=False)
    rows = run["rows"]
    assert len(rows) == 3
    for r in rows:
        assert np.isfinite(r["E"]) and r["P_osc"] > 0
    # The model started at 2 eta_true; one Gauss-Newton step per update brings eta-hat within 1%
    # (the Rust test checks the same with 10 cycles; here two updates are enough).
    assert abs(rows[0]["eta_used"] / (2 * swimmer_mpc.ETA_TRUE) - 1) < 1e-12
    assert abs(rows[-1]["eta_hat"] / swimmer_mpc.ETA_TRUE - 1) < 0.01
    # The last cycle was planned with the converged estimate: its prediction matches the
    # measurement to below 1e-3 of P_osc, and better than the first cycle's (planned at 2 eta).
    last = max(rows[-1]["residual_thrust"], rows[-1]["residual_osc"])
    first = max(rows[0]["residual_thrust"], rows[0]["residual_osc"])
    assert last < 1e-3 and last < first
    swimmer_mpc.write_outputs(run, str(tmp_path))
    with open(tmp_path / "swimmer_diffmpc_python.csv") as f:
        assert len(list(csv.DictReader(f))) == 3
