"""CallbackPlant: a plant from numpy functions behaves like a built-in one, Python exceptions
become DMPC_ERROR_CALLBACK with their message, and the callables live exactly as long as the
plant and its copies."""
import gc
import os
import sys

import numpy as np
import pytest

import diffmpc
from diffmpc import CallbackPlant, check_gradient
from diffmpc import callback_plant

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "examples"))

A = np.array([[0.9, 0.1], [-0.2, 0.8]])
B = np.array([[0.0], [0.5]])
C = np.array([[1.0, 0.3]])
LINEAR = {"kind": "linear", "A": A.tolist(), "B": B.tolist(), "C": C.tolist(),
          "x0": [0.2, -0.1], "parameters": ["B.1.0"]}


def linear_step(x, u, theta):
    b = B.copy()
    b[1, 0] = theta[0]
    return A @ x + b @ u, C @ x


def linear_vjp(x, u, theta, x_next_bar, y_bar):
    b = B.copy()
    b[1, 0] = theta[0]
    return A.T @ x_next_bar + C.T @ y_bar, b.T @ x_next_bar, [x_next_bar[1] * u[0]]


def linear_plant(vjp=linear_vjp, step=linear_step, **kwargs):
    return CallbackPlant(2, 1, 1, 1, step, vjp, nominal_theta=[0.5], initial_state=[0.2, -0.1],
                         output_names=["position"], **kwargs)


def test_rollout_and_gradient_equal_the_builtin_linear_plant():
    builtin = diffmpc.Plant(LINEAR)
    plant = linear_plant()
    u = np.linspace(-1.0, 1.0, 12)
    theta = [0.45]
    y_ref, x_ref = builtin.rollout(u, theta)
    y, x = plant.rollout(u, theta)
    # numpy's matrix products may round differently from the library's loops: 1e-14, not bits.
    np.testing.assert_allclose(y, y_ref, rtol=0, atol=1e-14)
    np.testing.assert_allclose(x, x_ref, rtol=0, atol=1e-14)
    y_bar = np.cos(np.arange(12.0)).reshape(12, 1)
    for got, want in zip(plant.gradient(u, theta, y_bar), builtin.gradient(u, theta, y_bar)):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-13)
    assert plant.dims == builtin.dims
    np.testing.assert_array_equal(plant.nominal_theta(), [0.5])


def test_gradient_checker_passes_a_correct_vjp_and_flags_a_transposed_block():
    good = check_gradient(linear_plant(), steps=10)
    assert good["max"] <= 1e-7, good
    assert not good["has_jvp"] and good["u_jvp"] is None

    def transposed(x, u, theta, x_next_bar, y_bar):
        x_bar, u_bar, theta_bar = linear_vjp(x, u, theta, x_next_bar, y_bar)
        return A @ x_next_bar + C.T @ y_bar, u_bar, theta_bar

    bad = check_gradient(linear_plant(vjp=transposed), steps=10)
    assert bad["x0"] >= 1e-2, bad


def test_gradient_checker_uses_the_jvp_for_the_dot_product_identity():
    def jvp(x, u, theta, x_dot, u_dot, theta_dot):
        b = B.copy()
        b[1, 0] = theta[0]
        x_next_dot = A @ x_dot + b @ u_dot + np.array([0.0, theta_dot[0] * u[0]])
        return x_next_dot, C @ x_dot

    result = check_gradient(linear_plant(step_jvp=jvp), steps=6)
    assert result["has_jvp"]
    assert result["u_jvp"] < 1e-12 and result["x0_jvp"] < 1e-12, result


def test_a_python_exception_becomes_dmpc_error_callback_with_its_message():
    calls = []

    def failing(x, u, theta):
        calls.append(1)
        if len(calls) == 4:
            raise ValueError("sensor model undefined below 0 K")
        return linear_step(x, u, theta)

    plant = linear_plant(step=failing)
    with pytest.raises(diffmpc.DiffmpcError) as info:
        plant.rollout(np.zeros(10), [0.5])
    assert info.value.status == diffmpc.Status.ERROR_CALLBACK
    assert "rollout step 3: step callback returned 1: ValueError: sensor model undefined" \
        in info.value.message
    assert isinstance(plant.callback_errors[-1], ValueError)


def test_a_wrong_shape_or_nan_from_python_is_reported_naming_the_output():
    plant = linear_plant(step=lambda x, u, theta: (A @ x, [1.0, 2.0]))
    with pytest.raises(diffmpc.DiffmpcError) as info:
        plant.rollout(np.zeros(3), [0.5])
    assert info.value.status == diffmpc.Status.ERROR_CALLBACK
    assert "step: y has 2 values, expected 1" in info.value.message

    plant = linear_plant(step=lambda x, u, theta: (A @ x, [np.nan]))
    with pytest.raises(diffmpc.DiffmpcError) as info:
        plant.rollout(np.zeros(3), [0.5])
    assert info.value.status == diffmpc.Status.ERROR_NON_FINITE
    assert "rollout step 0: step callback: y[0] (position) is NaN" in info.value.message


def test_callables_live_as_long_as_any_copy_and_are_released_after_the_last():
    before = len(callback_plant._LIVE)
    plant = linear_plant()
    copy = plant.clone()
    mpc = diffmpc.Mpc(plant, {"terms": [{"type": "track", "outputs": [0], "reference": [0.5]}]},
                      {"horizon": 4, "solver": "projected_quasi_newton", "max_iterations": 10})
    del plant
    gc.collect()
    u, _ = mpc.solve([0.2, -0.1], [0.5], [0.0])
    assert np.isfinite(u).all()
    y, _ = copy.rollout(np.zeros(3), [0.5])
    assert np.isfinite(y).all()
    assert len(callback_plant._LIVE) == before + 1
    mpc.close()
    copy.close()
    gc.collect()
    assert len(callback_plant._LIVE) == before


def test_bad_dimensions_are_refused_and_release_the_callables():
    before = len(callback_plant._LIVE)
    with pytest.raises(diffmpc.DiffmpcError) as info:
        CallbackPlant(2, 0, 1, 1, linear_step, linear_vjp)
    assert info.value.status == diffmpc.Status.ERROR_INVALID_ARGUMENT
    assert "nu is 0" in info.value.message
    assert len(callback_plant._LIVE) == before


def test_the_cstr_example_runs_briefly_and_learns_the_heat_transfer_coefficient():
    import cstr_mpc

    result = cstr_mpc.run(steps=12, quiet=True)
    assert result["check"]["max"] <= 1e-7
    # After a dozen noisy records UA-hat is within 2 % (the full 60-step run: within 1 %).
    assert abs(result["theta_hat"] - cstr_mpc.UA_TRUE) / cstr_mpc.UA_TRUE < 0.02
    # The controller has started moving C_A from 941 towards the 900 mol/m^3 set point.
    assert result["state"][0] < 935.0
    # Every plan meets the jacket's T - T_c limit (the JSON constraint) to the AL tolerance.
    assert result["worst_violation"] <= 1e-6
