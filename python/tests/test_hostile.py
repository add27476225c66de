"""The hostile caller, from Python: raw ctypes calls with NULL pointers and wrong struct sizes,
and wrapper calls with wrong lengths, NaN/Inf and bad configs. Each raises or returns the right
status with a message naming the problem."""
import ctypes
from ctypes import byref, c_size_t, c_void_p

import numpy as np
import pytest

import diffmpc
from conftest import LINEAR, TRACK
from diffmpc import lib

D = ctypes.POINTER(ctypes.c_double)


def raw(status, expected, needle):
    message = diffmpc.last_error_message()
    assert diffmpc.Status(status) == expected, message
    assert needle in message, message


def arr(*values):
    a = (ctypes.c_double * len(values))(*values)
    return ctypes.cast(a, D), len(values), a


def test_null_handles_and_out_pointers():
    out = c_void_p()
    raw(lib.dmpc_plant_create(None, byref(out)), diffmpc.Status.ERROR_NULL_POINTER, "config_json is NULL")
    raw(lib.dmpc_plant_create(b"{}", None), diffmpc.Status.ERROR_NULL_POINTER, "out is NULL")
    raw(lib.dmpc_plant_dims(None, None), diffmpc.Status.ERROR_NULL_POINTER, "plant handle is NULL")
    u, nu, _keep = arr(0.1)
    raw(lib.dmpc_rollout(None, None, 0, u, nu, None, 0, None, 0, None, 0),
        diffmpc.Status.ERROR_NULL_POINTER, "plant handle is NULL")
    raw(lib.dmpc_mpc_solve(None, None, 0, None, 0, None, 0, None, 0, None),
        diffmpc.Status.ERROR_NULL_POINTER, "mpc handle is NULL")
    raw(lib.dmpc_estimate_theta(None, None, 0, None),
        diffmpc.Status.ERROR_NULL_POINTER, "estimator handle is NULL")
    raw(lib.dmpc_mpc_options_default(None), diffmpc.Status.ERROR_NULL_POINTER, "options is NULL")
    lib.dmpc_plant_free(None)
    lib.dmpc_mpc_free(None)
    lib.dmpc_estimator_free(None)


def test_null_array_with_a_length_is_a_null_pointer_error(plant):
    theta, nt, _keep = arr(0.3, 0.0)
    y, ny, _keep2 = arr(0.0, 0.0)
    raw(lib.dmpc_rollout(plant._handle, None, 0, None, 2, theta, nt, y, ny, None, 0),
        diffmpc.Status.ERROR_NULL_POINTER, "u_seq is NULL but its length is 2")
    raw(lib.dmpc_plant_get_state(plant._handle, None, 2), diffmpc.Status.ERROR_NULL_POINTER, "x is NULL")


def test_wrong_lengths_name_the_array(plant):
    with pytest.raises(diffmpc.DiffmpcError) as e:
        plant.rollout([0.1, 0.2], [0.3, 0.0, 1.0])
    assert e.value.status == diffmpc.Status.ERROR_LENGTH_MISMATCH
    assert "theta has 3 values, expected 2" in e.value.message
    with pytest.raises(diffmpc.DiffmpcError, match="x has 3 values, expected 2"):
        plant.state = [1.0, 2.0, 3.0]
    with pytest.raises(diffmpc.DiffmpcError, match="y_bar has 1 values, expected 2"):
        plant.gradient([0.1, 0.2], [0.3, 0.0], [1.0])
    with pytest.raises(diffmpc.DiffmpcError, match="x0 has 1 values, expected 2"):
        plant.rollout([0.1], [0.3, 0.0], x0=[0.0])


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_inputs_are_rejected(plant, bad):
    with pytest.raises(diffmpc.DiffmpcError) as e:
        plant.rollout([0.1, bad], [0.3, 0.0])
    assert e.value.status == diffmpc.Status.ERROR_NON_FINITE
    assert "u[1] is" in e.value.message
    with pytest.raises(diffmpc.DiffmpcError, match="theta_hat"):
        diffmpc.Mpc(plant, TRACK).solve([0.0, 0.0], [bad, 0.0], [0.0])


def test_wrong_struct_size_is_rejected(plant):
    options = diffmpc.DmpcMpcOptions()
    lib.dmpc_mpc_options_default(byref(options))
    options.struct_size = 16
    out = c_void_p()
    raw(lib.dmpc_mpc_create(plant._handle, byref(options), b'{"terms": [{"type": "smooth"}]}', byref(out)),
        diffmpc.Status.ERROR_INVALID_ARGUMENT, "options.struct_size is 16")
    assert not out.value
    est = diffmpc.DmpcEstimatorOptions()
    lib.dmpc_estimator_options_default(byref(est))
    est.struct_size += 8
    raw(lib.dmpc_estimator_create(plant._handle, byref(est), byref(out)),
        diffmpc.Status.ERROR_INVALID_ARGUMENT, "struct_size")
    mpc = diffmpc.Mpc(plant, TRACK)
    info = diffmpc.DmpcSolveInfo()  # struct_size left at 0
    x, nx, _k1 = arr(0.0, 0.0)
    th, nth, _k2 = arr(0.3, 0.0)
    u, nu, _k3 = arr(0.0)
    raw(lib.dmpc_mpc_solve(mpc._handle, x, nx, th, nth, u, nu, u, nu, byref(info)),
        diffmpc.Status.ERROR_INVALID_ARGUMENT, "info.struct_size is 0")


@pytest.mark.parametrize("config, needle", [
    ('{"kind": "linear", "A": [[1.0]', "malformed JSON"),
    ({"kind": "linear", "A": [[1.0]], "B": [[1.0]], "C": [[1.0]], "gain": 2}, "gain"),
    ({"kind": "warp_drive"}, "warp_drive"),
    ({"kind": "linear", "A": [[1.0]], "B": [[1.0]], "C": [[1.0]], "parameters": ["C.4.0"]}, "C.4.0"),
])
def test_bad_plant_configs_are_config_errors(config, needle):
    with pytest.raises(diffmpc.DiffmpcError) as e:
        diffmpc.Plant(config)
    assert e.value.status == diffmpc.Status.ERROR_CONFIG
    assert needle in e.value.message


@pytest.mark.parametrize("objective, needle", [
    ('{"terms": [', "malformed JSON"),
    ({"terms": [{"type": "track", "outputs": [0], "reference": [1.0], "wieght": 1}]}, "wieght"),
    ({"terms": [{"type": "track", "outputs": [2], "reference": [1.0]}]}, "2"),
    ({"terms": [{"type": "smooth"}], "output_scale": [1.0, 2.0, 3.0]}, "output_scale"),
])
def test_bad_objectives_and_out_of_range_outputs_are_config_errors(plant, objective, needle):
    with pytest.raises(diffmpc.DiffmpcError) as e:
        diffmpc.Mpc(plant, objective)
    assert e.value.status == diffmpc.Status.ERROR_CONFIG
    assert needle in e.value.message


def test_unknown_python_option_keys_and_solver_names_are_rejected(plant):
    with pytest.raises(KeyError, match="horizn"):
        diffmpc.Mpc(plant, TRACK, {"horizn": 3})
    with pytest.raises(ValueError, match="newton"):
        diffmpc.Mpc(plant, TRACK, {"solver": "newton"})
    with pytest.raises(diffmpc.DiffmpcError, match="horizon must be"):
        diffmpc.Mpc(plant, TRACK, {"horizon": 0})


def test_unknown_default_plant_and_use_after_failed_create():
    with pytest.raises(diffmpc.DiffmpcError) as e:
        diffmpc.Plant.default("tokamak")
    assert e.value.status == diffmpc.Status.ERROR_INVALID_ARGUMENT
    out = c_void_p(12345)
    assert lib.dmpc_plant_create(b"{not json", byref(out)) == diffmpc.Status.ERROR_CONFIG
    assert not out.value  # reset to NULL
    dims = diffmpc.DmpcDims()
    raw(lib.dmpc_plant_dims(out, byref(dims)), diffmpc.Status.ERROR_NULL_POINTER, "a failed create leaves it NULL")


def test_calls_in_the_wrong_order(plant):
    mpc = diffmpc.Mpc(plant, TRACK)
    with pytest.raises(diffmpc.DiffmpcError, match="call dmpc_mpc_solve first"):
        mpc.plan
    with pytest.raises(diffmpc.DiffmpcError, match="there are no predicted outputs"):
        mpc.predicted_outputs
    assert mpc.loss_history.size == 0
    estimator = diffmpc.Estimator(plant)
    with pytest.raises(diffmpc.DiffmpcError, match="push records first"):
        estimator.estimate([0.3, 0.0])
    with pytest.raises(diffmpc.DiffmpcError, match="inverted bounds"):
        estimator.set_bounds([1.0, 1.0], [0.0, 2.0])
    with pytest.raises(ValueError, match="unknown Reparameterization 'cube'"):
        estimator.set_reparameterization(["log", "cube"])
    with pytest.raises(diffmpc.DiffmpcError, match="scale must be finite and > 0"):
        estimator.set_reparameterization(["log", ("scale", -1.0)])


@pytest.mark.parametrize("order", [(0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)])
def test_free_in_every_order(order):
    plant = diffmpc.Plant(LINEAR)
    objects = [plant, diffmpc.Mpc(plant, TRACK), diffmpc.Estimator(plant)]
    for index in order:
        objects[index].close()
        objects[index].close()  # closing twice is a no-op on the Python side
        if objects[0]._handle.value:
            plant.rollout([0.1], [0.3, 0.0])
        if objects[1]._handle.value:
            objects[1].solve([0.0, 0.0], [0.3, 0.0], [0.0])
        if objects[2]._handle.value:
            objects[2].push([0.0, 0.0], [0.1], [0.2])
            objects[2].estimate([0.3, 0.0])


def test_last_error_truncates_and_reports_the_full_length(plant):
    with pytest.raises(diffmpc.DiffmpcError):
        plant.rollout([0.1], [0.3])
    full = lib.dmpc_last_error_message(None, 0)
    buf = ctypes.create_string_buffer(8)
    assert lib.dmpc_last_error_message(buf, 8) == full > 7
    assert buf.value == diffmpc.last_error_message().encode()[:7]
    plant.rollout([0.1], [0.3, 0.0])
    assert lib.dmpc_last_error_message(None, 0) == 0  # a success clears it
    assert lib.dmpc_status_string(99) == b"DMPC_UNKNOWN_STATUS"
    assert lib.dmpc_status_string(diffmpc.Status.ERROR_PANIC) == b"DMPC_ERROR_PANIC"
