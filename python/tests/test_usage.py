"""The Python module used as documented: results agree with finite differences and with the
closed-loop behaviour the C example checks."""
import numpy as np
import pytest

import diffmpc
from conftest import LINEAR, TRACK


def test_dims_nominal_values_and_state_round_trip(plant):
    assert plant.dims == diffmpc.Dims(nx=2, nu=1, ny=1, ntheta=2)
    np.testing.assert_array_equal(plant.nominal_theta(), [0.3, 0.0])
    np.testing.assert_array_equal(plant.state, [0.1, 0.0])
    x = np.array([0.123456789123, -9.87654321e-7])
    plant.state = x
    np.testing.assert_array_equal(plant.state, x)  # bit-exact
    plant.reset_state()
    np.testing.assert_array_equal(plant.state, [0.1, 0.0])
    assert "x[" in plant.state_layout


def test_step_matches_a_one_step_rollout(plant):
    theta = [0.45, 0.15]
    y_roll, x_final = plant.rollout([0.7], theta)
    y = plant.step([0.7], theta)
    np.testing.assert_array_equal(y, y_roll[0])
    np.testing.assert_array_equal(plant.state, x_final)


def test_gradient_matches_central_differences_at_a_random_point(plant):
    rng = np.random.default_rng(7)
    u = rng.uniform(-1, 1, size=(9, 1))
    theta = rng.uniform(0.1, 0.6, size=2)
    x0 = rng.uniform(-1, 1, size=2)
    w = rng.normal(size=(9, 1))  # L = <w, y>: its VJP with y_bar = w is dL/d(u, theta, x0)

    def loss(u_, theta_, x0_):
        return float(np.sum(w * plant.rollout(u_, theta_, x0_)[0]))

    u_bar, theta_bar, x0_bar = plant.gradient(u, theta, w, x0)
    # L is bilinear in (theta, states): central differences with h = 1e-6 are exact up to
    # round-off ~1e-10 relative.
    h = 1e-6
    for i in range(2):
        e = np.zeros(2)
        e[i] = h
        fd = (loss(u, theta + e, x0) - loss(u, theta - e, x0)) / (2 * h)
        assert theta_bar[i] == pytest.approx(fd, rel=1e-6, abs=1e-9)
        fd = (loss(u, theta, x0 + e) - loss(u, theta, x0 - e)) / (2 * h)
        assert x0_bar[i] == pytest.approx(fd, rel=1e-6, abs=1e-9)
    for k in range(9):
        e = np.zeros_like(u)
        e[k, 0] = h
        fd = (loss(u + e, theta, x0) - loss(u - e, theta, x0)) / (2 * h)
        assert u_bar[k, 0] == pytest.approx(fd, rel=1e-6, abs=1e-9)


def test_closed_loop_learns_theta_and_tracks_the_set_point(plant):
    truth = plant.clone()
    theta_true = np.array([0.5, 0.2])
    mpc = diffmpc.Mpc(plant, TRACK, {"horizon": 8, "solver": "projected_quasi_newton",
                                     "max_iterations": 40})
    mpc.set_bounds([-2.0], [2.0], [0.5])
    estimator = diffmpc.Estimator(plant, {"solver": "levenberg_marquardt", "window": 10})
    theta_hat = plant.nominal_theta()
    u_prev = np.zeros(1)
    for t in range(25):
        x = truth.state
        u, info = mpc.solve(x, theta_hat, u_prev)
        # The solve's own rollout of its plan, to the bit.
        y_plan, _ = plant.rollout(mpc.plan, theta_hat, x0=x)
        assert mpc.predicted_outputs.shape == (8, 1)
        assert mpc.predicted_outputs.tobytes() == y_plan.tobytes()
        assert isinstance(info, diffmpc.SolveInfo)
        assert info.status in (diffmpc.SolveStatus.CONVERGED, diffmpc.SolveStatus.MAX_ITERATIONS,
                               diffmpc.SolveStatus.STALLED)
        y = truth.step(u, theta_true)
        estimator.push(x, u, y)
        if t >= 1:
            theta_hat, _ = estimator.estimate(theta_hat)
        u_prev = u
    # Noise-free, identifiable: exact to round-off; the set point is reachable within bounds.
    np.testing.assert_allclose(theta_hat, theta_true, atol=1e-8)
    assert abs(y[0] - 1.0) < 1e-2
    assert mpc.plan.shape == (8, 1)
    assert len(mpc.loss_history) >= 1
    assert len(estimator) == 10 or len(estimator) == 25


def test_a_python_custom_term_equals_the_builtin_track_term(plant):
    def track(y, u):
        r = y[:, 0] - 1.0
        n = y.shape[0]
        return float(np.sum(r * r) / n), (2 * r / n).reshape(y.shape), np.zeros_like(u)

    options = {"horizon": 6, "solver": "projected_quasi_newton", "max_iterations": 30}
    builtin = diffmpc.Mpc(plant, {"terms": [TRACK["terms"][0]]}, options)
    custom = diffmpc.Mpc(plant, None, options, custom_terms=[(track, 1.0)])
    x, theta, u_prev = [0.2, -0.1], [0.4, 0.1], [0.0]
    a, _ = builtin.solve(x, theta, u_prev)
    b, _ = custom.solve(x, theta, u_prev)
    # Same math, different summation order.
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)


def test_an_exception_in_a_custom_term_surfaces_as_the_cause(plant):
    def broken(y, u):
        raise ZeroDivisionError("inside the term")

    mpc = diffmpc.Mpc(plant, None, {"horizon": 3}, custom_terms=[(broken, 1.0)])
    with pytest.raises(diffmpc.DiffmpcError) as caught:
        mpc.solve([0.0, 0.0], [0.3, 0.0], [0.0])
    assert caught.value.status == diffmpc.Status.ERROR_NUMERICAL
    assert "custom term 0: callback returned 1" in caught.value.message
    assert isinstance(caught.value.__cause__, ZeroDivisionError)


def test_estimator_reparameterisation_prior_and_standard_errors(plant):
    truth = plant.clone()
    estimator = diffmpc.Estimator(plant, {"solver": "levenberg_marquardt", "max_iterations": 30})
    estimator.set_reparameterization(["log", ("scale", 0.1)])
    estimator.set_bounds([1e-3, -1.0], [2.0, 1.0])
    estimator.set_output_weights([2.0])
    rng = np.random.default_rng(3)
    for _ in range(8):
        x, u = truth.state, rng.uniform(-1, 1, size=1)
        estimator.push(x, u, truth.step(u, [0.5, 0.2]))
    theta, info = estimator.estimate([0.3, 0.05])
    np.testing.assert_allclose(theta, [0.5, 0.2], atol=1e-8)
    assert info.iterations >= 1
    se = estimator.standard_errors(theta)
    assert se.shape == (2,) and np.all(np.isfinite(se))
    estimator.clear()
    assert len(estimator) == 0


def test_version_and_abi():
    assert diffmpc.version().count(".") == 2
    assert diffmpc.abi_version() == 0


def test_a_python_progress_callback_sees_and_can_cancel_the_swimmer_warm_up():
    swimmer = diffmpc.Plant.default("swimmer-small")
    seen = []
    swimmer.set_progress(lambda fraction: seen.append(fraction) or False)  # stop at once
    with pytest.raises(diffmpc.DiffmpcError) as e:
        swimmer.state
    assert e.value.status == diffmpc.Status.ERROR_CANCELLED
    assert len(seen) == 1 and 0.0 <= seen[0] <= 1.0
    # An exception inside the callback cancels too (it cannot cross the C frames).
    swimmer.set_progress(lambda fraction: 1 / 0)
    with pytest.raises(diffmpc.DiffmpcError, match="cancel"):
        swimmer.state
    swimmer.set_progress(None)
    swimmer.close()


def test_sequences_are_checked_against_the_plant_dimensions(plant):
    # nu = 1: a (10, 2) plan is an error, not 20 steps; (10, 1) and (10,) are 10 steps.
    with pytest.raises(diffmpc.DiffmpcError) as e:
        plant.rollout(np.zeros((10, 2)), plant.nominal_theta())
    assert e.value.status == diffmpc.Status.ERROR_LENGTH_MISMATCH
    assert "u_seq has shape (10, 2), expected (steps, nu = 1)" in e.value.message
    assert plant.rollout(np.zeros((10, 1)), plant.nominal_theta())[0].shape == (10, 1)
    assert plant.rollout(np.zeros(10), plant.nominal_theta())[0].shape == (10, 1)
    with pytest.raises(diffmpc.DiffmpcError, match=r"y_bar has shape \(10, 3\)"):
        plant.gradient(np.zeros(10), plant.nominal_theta(), np.zeros((10, 3)))
    with pytest.raises(diffmpc.DiffmpcError, match=r"theta has shape \(2, 1\), expected a vector"):
        plant.step([0.1], np.zeros((2, 1)))


def test_a_plant_needs_a_config():
    with pytest.raises(TypeError):
        diffmpc.Plant()  # noqa: the config is required
    with pytest.raises(diffmpc.DiffmpcError) as e:
        diffmpc.Plant("")
    assert e.value.status == diffmpc.Status.ERROR_CONFIG


def test_statuses_and_solvers_are_enums(plant):
    assert diffmpc.Status.ERROR_CONFIG == 5 and diffmpc.Status(5).c_name == "DMPC_ERROR_CONFIG"
    mpc = diffmpc.Mpc(plant, TRACK, {"horizon": 4, "solver": diffmpc.MpcSolver.PROJECTED_ADAM})
    _, info = mpc.solve(plant.state, plant.nominal_theta(), [0.0])
    assert isinstance(info.status, diffmpc.SolveStatus)
    assert info.loss_evaluations >= 1 and info.solve_time_s >= 0
    with pytest.raises(AttributeError):
        info.iterations = 0  # frozen
