"""Constraint callbacks from Python (``Mpc.add_constraint``): the JSON twin gives the same plan,
and a failing, non-finite or misshapen callback is an error with its message and cause."""
import numpy as np
import pytest

import diffmpc

LINEAR = {
    "kind": "linear",
    "A": [[0.9, 0.1], [0.0, 0.8]], "B": [[0.0], [0.5]], "C": [[1.0, 0.0], [0.0, 1.0]],
    "x0": [0.1, 0.0],
}
HORIZON = 5
A_Y, A_U, UPPER = np.array([0.5, 1.0]), np.array([0.2]), 0.25
TERMS = [{"type": "track", "outputs": [0], "reference": [1.0]},
         {"type": "smooth", "weight": 1e-3}]
OPTIONS = {"horizon": HORIZON, "solver": "projected_quasi_newton", "max_iterations": 200,
           "learning_rate": 0.1, "tolerance": 1e-12, "constraint_tolerance": 1e-10,
           "max_outer_iterations": 40, "warm_start": False}


def value(y, u):
    # Summed as the library sums a_y . y_k + a_u . u_k, so the twins agree bit for bit.
    return (y[:, 0] * A_Y[0] + y[:, 1] * A_Y[1]) + u[:, 0] * A_U[0] - UPPER


def vjp(y, u, lam):
    return np.outer(lam, A_Y), np.outer(lam, A_U)


def solve(mpc):
    u, info = mpc.solve([0.1, 0.0], [], [0.0])
    return mpc.plan, info


def test_a_python_constraint_equals_its_json_twin_and_binds():
    with diffmpc.Plant(LINEAR) as plant:
        free = diffmpc.Mpc(plant, {"terms": TERMS}, OPTIONS)
        twin = diffmpc.Mpc(plant, {"terms": TERMS, "constraints": [
            {"a_y": list(A_Y), "a_u": list(A_U), "upper": UPPER}]}, OPTIONS)
        callback = diffmpc.Mpc(plant, {"terms": TERMS}, OPTIONS)
        callback.add_constraint(value, vjp, HORIZON)
        free_plan, free_info = solve(free)
        twin_plan, twin_info = solve(twin)
        cb_plan, cb_info = solve(callback)
        y_free, _ = plant.rollout(free_plan, [], x0=[0.1, 0.0])
    assert free_info.max_constraint_violation == 0.0
    assert np.max(value(y_free, free_plan)) > 1e-2, "the limit must bind"
    for info in (twin_info, cb_info):
        assert info.status == diffmpc.SolveStatus.CONVERGED
        assert 0.0 <= info.max_constraint_violation <= 1e-9
    np.testing.assert_array_equal(twin_plan, cb_plan)


@pytest.mark.parametrize("bad, status, needle", [
    (lambda y, u: 1 / 0, diffmpc.Status.ERROR_CALLBACK, "ZeroDivisionError"),
    (lambda y, u: np.full(HORIZON, np.nan), diffmpc.Status.ERROR_NON_FINITE, "g[0] is NaN"),
    (lambda y, u: np.zeros(HORIZON + 1), diffmpc.Status.ERROR_CALLBACK, "expected m = 5"),
])
def test_a_bad_constraint_callback_fails_the_solve_with_its_message(bad, status, needle):
    with diffmpc.Plant(LINEAR) as plant:
        mpc = diffmpc.Mpc(plant, {"terms": TERMS}, OPTIONS)
        mpc.add_constraint(bad, vjp, HORIZON)
        with pytest.raises(diffmpc.DiffmpcError) as info:
            mpc.solve([0.1, 0.0], [], [0.0])
    assert info.value.status == status
    assert needle in info.value.message


def test_add_constraint_refuses_zero_values():
    with diffmpc.Plant(LINEAR) as plant:
        mpc = diffmpc.Mpc(plant, {"terms": TERMS}, OPTIONS)
        with pytest.raises(diffmpc.DiffmpcError) as info:
            mpc.add_constraint(value, vjp, 0)
    assert info.value.status == diffmpc.Status.ERROR_INVALID_ARGUMENT
    assert "1 ≤ m" in info.value.message


def test_linear_constraint_bounds_move_at_run_time_and_are_saved():
    # An input-only limit u_k <= upper: under projected_quasi_newton a row of the SQP's
    # polytope, so it holds exactly; moved at run time it equals the JSON with the new bound.
    def controller(upper):
        return diffmpc.Mpc(plant, {"terms": TERMS, "constraints": [
            {"a_u": [1.0], "upper": upper}]}, OPTIONS)

    with diffmpc.Plant(LINEAR) as plant:
        moved, built = controller(5.0), controller(0.3)
        moved.set_linear_constraint_bounds(0, -np.inf, 0.3)
        moved_plan, moved_info = solve(moved)
        built_plan, _ = solve(built)
        np.testing.assert_array_equal(moved_plan, built_plan)
        assert np.max(moved_plan) == pytest.approx(0.3, abs=1e-12), "the limit must bind"
        assert moved_info.max_constraint_violation <= 1e-12
        for lower, upper, status, needle in [
                (np.nan, 1.0, diffmpc.Status.ERROR_NON_FINITE, "NaN"),
                (1.0, 0.0, diffmpc.Status.ERROR_INVALID_ARGUMENT, "above upper")]:
            with pytest.raises(diffmpc.DiffmpcError) as info:
                moved.set_linear_constraint_bounds(0, lower, upper)
            assert info.value.status == status
            assert needle in info.value.message
        restored = controller(5.0)
        restored.restore(moved.save())
        np.testing.assert_array_equal(solve(restored)[0], solve(moved)[0])
