"""The moving-horizon estimator and the run-time objective setters through the Python package."""
import numpy as np
import pytest

import diffmpc

A = [[0.9, 0.2], [-0.1, 0.8]]
LINEAR = {"kind": "linear", "A": A, "B": [[0.0], [0.5]], "C": [[1.0, 0.0]],
          "x0": [0.3, -0.2], "parameters": ["B.1.0"]}


def test_mhe_tracks_an_unmeasured_state_from_one_output_with_a_missing_reading():
    truth = diffmpc.Plant(LINEAR)
    model = diffmpc.Plant(LINEAR)
    mhe = diffmpc.Mhe(model, {"window": 5, "solver": "levenberg_marquardt"})
    mhe.set_arrival_prior([0.0, 0.0], [1e-2])
    mhe.set_output_weights([1e4])
    theta = truth.nominal_theta()
    rng = np.random.default_rng(3)
    x_hat = None
    for t in range(12):
        u = [np.sin(0.7 * t)]
        y = truth.step(u, theta) + 1e-3 * rng.standard_normal(1)
        valid = [t != 6]                       # one reading is missing
        mhe.push(u, np.where(valid, y, np.nan), valid)
        x_hat, theta_out, info = mhe.estimate(theta)
        assert info.status in (diffmpc.SolveStatus.CONVERGED, diffmpc.SolveStatus.MAX_ITERATIONS)
        np.testing.assert_array_equal(theta_out, theta)
    assert len(mhe) == 5
    np.testing.assert_allclose(x_hat, truth.state, atol=5e-3)
    assert mhe.loss_history.size >= 1


def test_mhe_errors_carry_the_library_message():
    mhe = diffmpc.Mhe(diffmpc.Plant(LINEAR))
    with pytest.raises(diffmpc.DiffmpcError) as info:
        mhe.estimate([0.5])
    assert info.value.status == diffmpc.Status.ERROR_INVALID_ARGUMENT
    assert "no records" in str(info.value)
    with pytest.raises(diffmpc.DiffmpcError) as info:
        mhe.push([0.0], [np.nan])
    assert info.value.status == diffmpc.Status.ERROR_NON_FINITE


def test_set_reference_moves_the_set_point_the_controller_tracks():
    plant = diffmpc.Plant(LINEAR)
    mpc = diffmpc.Mpc(plant, {"terms": [{"type": "track", "outputs": [0], "reference": [0.0]}]},
                      {"horizon": 4, "solver": "projected_quasi_newton", "max_iterations": 50})
    theta = plant.nominal_theta()
    mpc.set_reference(0, [0.5])
    for _ in range(40):
        u, _ = mpc.solve(plant.state, theta, [0.0])
        y = plant.step(u, theta)
    assert abs(y[0] - 0.5) < 1e-3
    with pytest.raises(diffmpc.DiffmpcError) as info:
        mpc.set_reference(3, [0.5])
    assert "does not exist" in str(info.value)
    mpc.set_term_weight(0, 2.0)
    mpc.set_reference(0, np.full((4, 1), 0.4))


def test_output_layout_names_the_outputs():
    assert "1 outputs" in diffmpc.Plant(LINEAR).output_layout()
