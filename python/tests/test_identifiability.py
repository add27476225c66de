"""Identifiability diagnostics and the excitation term through the Python package."""
import numpy as np

import diffmpc

# y_1 = theta_0 x_0 + theta_1 x_1; x+ = 0.5 x + u.
PLANT = {"kind": "linear", "A": [[0.5, 0.0], [0.0, 0.5]], "B": [[1.0, 0.0], [0.0, 1.0]],
         "C": [[1.0, 1.0], [1.0, 1.0]], "x0": [1.0, 1.0], "parameters": ["C.1.0", "C.1.1"]}


def _estimator(distinct: bool) -> diffmpc.Estimator:
    est = diffmpc.Estimator(diffmpc.Plant(PLANT))
    for k in range(6):
        a = 0.3 + 0.1 * k
        b = np.sin(k) if distinct else a
        est.push([a, b], [0.2, -0.1], [a + b, 1.5 * a + 0.5 * b])
    return est


def test_information_is_the_weighted_jacobian_product_and_diagnostics_agree():
    est = _estimator(True)
    theta = [1.2, 0.7]
    xs = np.array([[0.3 + 0.1 * k, np.sin(k)] for k in range(6)])
    # dy_1/dtheta = x; y_0 does not depend on theta.
    np.testing.assert_allclose(est.information(theta), xs.T @ xs, rtol=1e-12, atol=1e-14)
    d = est.diagnostics(theta)
    assert isinstance(d, diffmpc.Diagnostics)
    assert d.identified and d.rank == 2 and d.residual_count == 12
    np.testing.assert_allclose(d.eigenvalues, np.linalg.eigvalsh(xs.T @ xs), rtol=1e-10)
    np.testing.assert_allclose(d.standard_errors, est.standard_errors(theta), rtol=1e-9)
    assert np.isclose(d.condition_number, d.max_eigenvalue / d.min_eigenvalue, rtol=1e-12)
    np.testing.assert_allclose(np.diag(d.correlation), 1.0)


def test_a_rank_one_window_reports_infinite_condition_not_nan():
    d = _estimator(False).diagnostics([1.0, 1.0])
    assert not d.identified and d.rank == 1
    assert d.condition_number == np.inf and d.reciprocal_condition == 0.0
    assert np.all(np.isinf(d.standard_errors))
    assert np.all(np.isnan(d.correlation))


def test_the_excitation_term_moves_the_plan_off_a_rank_one_set_point():
    def first_input(terms):
        mpc = diffmpc.Mpc(diffmpc.Plant(PLANT), {"terms": terms}, {"horizon": 5})
        return mpc.solve([1.0, 1.0], [1.0, 1.0], [0.5, 0.5])[0]
    track = {"type": "track", "outputs": [0], "reference": 2.0, "weight": 10.0}
    plain = first_input([track])
    excited = first_input([track, {"type": "excitation", "weight": 0.05, "epsilon": 1e-3,
                                   "output_weights": [0.0, 1.0]}])
    np.testing.assert_array_equal(plain, [0.5, 0.5])
    assert abs(excited[0] - excited[1]) > 1e-3


def test_plan_information_is_the_sum_over_the_plan_of_the_output_sensitivities():
    # dy_1/dtheta = x_k along the rolled-out plan (A, B do not depend on theta), y_0 none:
    # F = eps I + sum_k r_1 x_k x_k^T.
    eps, r1 = 1e-3, 0.8
    excitation = {"type": "excitation", "weight": 0.05, "epsilon": eps,
                  "output_weights": [0.3, r1]}
    mpc = diffmpc.Mpc(diffmpc.Plant(PLANT), {"terms": [excitation]}, {"horizon": 4})
    plan = np.array([[0.2, -0.4], [0.7, 0.1], [-0.3, 0.5], [0.0, 0.9]])
    x = np.array([1.0, -0.5])
    expected = eps * np.eye(2)
    for u in plan:
        expected += r1 * np.outer(x, x)
        x = 0.5 * x + u
    f = mpc.plan_information([1.0, -0.5], [1.2, 0.8], plan)
    np.testing.assert_allclose(f, expected, rtol=1e-12, atol=1e-15)
    plain = diffmpc.Mpc(diffmpc.Plant(PLANT), {"terms": [{"type": "smooth", "weight": 1.0}]},
                        {"horizon": 4})
    try:
        plain.plan_information([1.0, -0.5], [1.2, 0.8], plan)
    except diffmpc.DiffmpcError as error:
        assert "excitation" in str(error)
    else:
        raise AssertionError("an objective without an excitation term has no plan information")


def test_a_prior_that_knows_theta_0_steers_the_plan_to_excite_theta_1():
    # The window already determines theta_0 (F0 = diag(c, 0)): the term's log det(F0 + eps I +
    # sum x_k x_k^T) then rewards sum x_1^2, so the plan drives x_1 (tests/suite/excitation_prior.rs).
    track = {"type": "track", "outputs": [0], "reference": 2.0, "weight": 10.0}
    excitation = {"type": "excitation", "weight": 0.05, "epsilon": 1e-3,
                  "output_weights": [0.0, 1.0]}
    mpc = diffmpc.Mpc(diffmpc.Plant(PLANT), {"terms": [track, excitation]},
                      {"horizon": 5, "solver": "projected_quasi_newton", "learning_rate": 0.05,
                       "max_iterations": 100})
    mpc.set_bounds([0.0, 0.0], [1.0, 1.0], [np.inf, np.inf])
    # What a window of six records with x_1 = 0, x_0 = 0.4 ... 0.9 holds: sum x_0^2 = 2.71.
    mpc.set_excitation_prior(1, np.diag([2.71, 0.0]))
    u = mpc.solve([1.0, 1.0], [1.0, 1.0], [0.5, 0.5])[0]
    assert u[1] > u[0] + 0.5, u
    mpc.set_excitation_prior(1, None)
    try:
        mpc.set_excitation_prior(1, [[1.0, 2.0], [2.0, 1.0]])
    except diffmpc.DiffmpcError as error:
        assert "semidefinite" in str(error)
    else:
        raise AssertionError("an indefinite prior must be refused")
