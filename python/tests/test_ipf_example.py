"""The Python IPF example runs at reduced length and moves the beam the right way."""
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "examples"))
import ipf_mpc  # noqa: E402


def test_paper_loop_reduces_the_oversized_beam_within_four_steps():
    run = ipf_mpc.run_loop("paper", steps=4)
    assert run["y_mm"].shape == (4, 8)
    # Step 0 measures the lattice's own settings: some sizes above the 14 mm limit.
    assert run["y_mm"][0].max() > 14.0
    # By step 3 every size is below it (the paper's result).
    assert run["y_mm"][3].max() < 14.0
    assert len(run["mpc_history"][0]) == 50


def test_diffmpc_loop_identifies_the_beam_after_one_measurement(tmp_path):
    run = ipf_mpc.run_loop("diffmpc", steps=2)
    assert run["theta_error"][0] < 0.01
    ipf_mpc.write_outputs(run, "diffmpc", str(tmp_path))
    assert (tmp_path / "ipf_diffmpc_python.csv").exists()


def test_diffmpc_loop_travels_to_the_target_at_least_as_well_as_the_paper_loop():
    # Issue 11's control quality, on the whole 11-step trajectory (examples/ipf_closed_loop.rs
    # asserts the same on the library directly).
    paper = ipf_mpc.quality(ipf_mpc.run_loop("paper", steps=11))
    run = ipf_mpc.run_loop("diffmpc", steps=11)
    ours = ipf_mpc.quality(run)
    assert ours["integrated_mm"] <= paper["integrated_mm"], (ours, paper)
    assert ours["worst_overshoot_mm"] <= paper["worst_overshoot_mm"], (ours, paper)
    assert 0 <= ours["settle_step"] <= paper["settle_step"], (ours, paper)
    assert ours["max_size_from_step_2_mm"] < ipf_mpc.LIMIT_MM, ours
    # And the final result stays exact.
    assert np.max(np.abs(run["y_mm"][-1, 6:] - ipf_mpc.TARGET_MM)) <= 1e-6
