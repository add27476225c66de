"""Loading ``libdiffmpc.so.0`` and the ctypes prototypes of its C ABI (``include/diffmpc.h``).

The library is looked up in this order:

1. ``$DIFFMPC_LIB``: the library file, or a directory holding ``libdiffmpc.so.0`` (or
   ``libdiffmpc.so``) -- an override for a library built elsewhere;
2. the copy bundled inside this package (what ``pip install .`` puts there);
3. a source checkout's cargo target directory (``$CARGO_TARGET_DIR`` or ``target/``, release
   before debug), for working on the package without installing it.
"""

from __future__ import annotations

import ctypes
import os
import pathlib
from ctypes import (CFUNCTYPE, POINTER, Structure, c_char, c_char_p, c_double, c_int, c_size_t,
                    c_uint32, c_void_p)

SONAME = "libdiffmpc.so.0"
SIZE_MAX = ctypes.c_size_t(-1).value


class DmpcDims(Structure):
    """``DmpcDims``: the four dimensions of a plant."""

    _fields_ = [("nx", c_size_t), ("nu", c_size_t), ("ny", c_size_t), ("ntheta", c_size_t)]


class DmpcSolveInfo(Structure):
    """``DmpcSolveInfo``: what a solve did (the caller sets ``struct_size``)."""

    _fields_ = [("struct_size", c_size_t), ("status", c_int), ("iterations", c_size_t),
                ("loss_evaluations", c_size_t), ("gradient_evaluations", c_size_t),
                ("final_loss", c_double), ("optimality", c_double), ("solve_time_s", c_double),
                ("max_constraint_violation", c_double)]


class DmpcMpcOptions(Structure):
    """``DmpcMpcOptions``: controller settings (filled by ``dmpc_mpc_options_default``)."""

    _fields_ = [("struct_size", c_size_t), ("horizon", c_size_t), ("solver", c_uint32),
                ("max_iterations", c_size_t), ("learning_rate", c_double), ("beta1", c_double),
                ("beta2", c_double), ("epsilon", c_double), ("tolerance", c_double),
                ("armijo_c", c_double), ("backtrack_factor", c_double),
                ("max_backtracks", c_size_t), ("warm_start", c_uint32),
                ("checkpoint_states", c_size_t), ("constraint_tolerance", c_double),
                ("max_outer_iterations", c_size_t), ("penalty", c_double),
                ("time_limit_s", c_double), ("warm_start_moments", c_uint32)]


class DmpcEstimatorOptions(Structure):
    """``DmpcEstimatorOptions``: estimator settings (filled by
    ``dmpc_estimator_options_default``)."""

    _fields_ = [("struct_size", c_size_t), ("window", c_size_t), ("capacity", c_size_t),
                ("solver", c_uint32), ("max_iterations", c_size_t), ("learning_rate", c_double),
                ("tolerance", c_double), ("output_scale", c_double),
                ("time_limit_s", c_double)]


DmpcProgressFn = CFUNCTYPE(c_int, c_double, c_void_p)
DmpcCustomTermFn = CFUNCTYPE(c_int, POINTER(c_double), c_size_t, POINTER(c_double), c_size_t,
                             c_size_t, POINTER(c_double), POINTER(c_double), POINTER(c_double),
                             c_void_p)


DmpcConstraintFn = CFUNCTYPE(c_int, POINTER(c_double), c_size_t, POINTER(c_double), c_size_t,
                             c_size_t, POINTER(c_double), c_size_t, c_void_p)
DmpcConstraintVjpFn = CFUNCTYPE(c_int, POINTER(c_double), c_size_t, POINTER(c_double), c_size_t,
                                c_size_t, POINTER(c_double), c_size_t, POINTER(c_double),
                                POINTER(c_double), c_void_p)


class DmpcCustomTerm(Structure):
    """``DmpcCustomTerm``: a user objective term (callback, user data, weight)."""

    _fields_ = [("evaluate", DmpcCustomTermFn), ("user_data", c_void_p), ("weight", c_double)]


_d = POINTER(c_double)
_z = c_size_t
_p = c_void_p  # opaque handles
_s = c_int  # DmpcStatus

# User-defined plants (issue 16): the callbacks of DmpcPlantCallbacks and the gradient checker.
DmpcPlantStepFn = CFUNCTYPE(c_int, _d, _d, _d, _d, _d, c_void_p)
DmpcPlantStepVjpFn = CFUNCTYPE(c_int, _d, _d, _d, _d, _d, _d, _d, _d, c_void_p)
DmpcPlantStepJvpFn = CFUNCTYPE(c_int, _d, _d, _d, _d, _d, _d, _d, _d, c_void_p)
DmpcCloneUserDataFn = CFUNCTYPE(c_void_p, c_void_p)
DmpcFreeUserDataFn = CFUNCTYPE(None, c_void_p)


class DmpcPlantCallbacks(Structure):
    """``DmpcPlantCallbacks``: a plant made of C functions (filled by
    ``dmpc_plant_callbacks_default``)."""

    _fields_ = [("struct_size", c_size_t), ("nx", c_size_t), ("nu", c_size_t), ("ny", c_size_t),
                ("ntheta", c_size_t), ("step", DmpcPlantStepFn), ("step_vjp", DmpcPlantStepVjpFn),
                ("step_jvp", DmpcPlantStepJvpFn), ("clone_user_data", DmpcCloneUserDataFn),
                ("free_user_data", DmpcFreeUserDataFn), ("user_data", c_void_p),
                ("nominal_input", _d), ("nominal_theta", _d), ("initial_state", _d),
                ("input_names", POINTER(c_char_p)), ("output_names", POINTER(c_char_p)),
                ("parameter_names", POINTER(c_char_p)), ("state_names", POINTER(c_char_p))]


class DmpcGradientCheck(Structure):
    """``DmpcGradientCheck``: the worst relative errors of a plant's VJP (and JVP)."""

    _fields_ = [("struct_size", c_size_t), ("u_error", c_double), ("theta_error", c_double),
                ("x0_error", c_double), ("has_jvp", c_uint32), ("u_jvp_error", c_double),
                ("theta_jvp_error", c_double), ("x0_jvp_error", c_double),
                ("max_error", c_double), ("directions", c_size_t), ("relative_step", c_double)]


class DmpcIdentifiability(Structure):
    """``DmpcIdentifiability``: what the window's information matrix says about theta."""

    _fields_ = [("struct_size", c_size_t), ("ntheta", c_size_t), ("rank", c_size_t),
                ("residual_count", c_size_t), ("min_eigenvalue", c_double),
                ("max_eigenvalue", c_double), ("reciprocal_condition", c_double),
                ("reciprocal_condition_phi", c_double), ("sigma2", c_double)]


class DmpcMheOptions(Structure):
    """``DmpcMheOptions``: moving-horizon estimator settings (filled by
    ``dmpc_mhe_options_default``)."""

    _fields_ = [("struct_size", c_size_t), ("window", c_size_t), ("solver", c_uint32),
                ("max_iterations", c_size_t), ("tolerance", c_double),
                ("arrival_weight", c_double), ("estimate_theta", c_uint32),
                ("theta_weight", c_double), ("checkpoint_states", c_size_t),
                ("time_limit_s", c_double)]


#: Every exported function: name -> (restype, argtypes). tests/test_bindings.py checks this
#: against the library's exported symbols and the header's declarations.
FUNCTIONS = {
    "dmpc_version": (c_char_p, []),
    "dmpc_abi_version": (c_uint32, []),
    "dmpc_last_error_message": (c_size_t, [POINTER(c_char), _z]),
    "dmpc_status_string": (c_char_p, [c_int]),
    "dmpc_plant_create": (_s, [c_char_p, POINTER(_p)]),
    "dmpc_plant_create_default": (_s, [c_char_p, POINTER(_p)]),
    "dmpc_plant_clone": (_s, [_p, POINTER(_p)]),
    "dmpc_plant_free": (None, [_p]),
    "dmpc_plant_dims": (_s, [_p, POINTER(DmpcDims)]),
    "dmpc_plant_nominal_input": (_s, [_p, _d, _z]),
    "dmpc_plant_nominal_theta": (_s, [_p, _d, _z]),
    "dmpc_plant_get_state": (_s, [_p, _d, _z]),
    "dmpc_plant_set_state": (_s, [_p, _d, _z]),
    "dmpc_plant_reset_state": (_s, [_p]),
    "dmpc_plant_step": (_s, [_p, _d, _z, _d, _z, _d, _z]),
    "dmpc_rollout": (_s, [_p, _d, _z, _d, _z, _d, _z, _d, _z, _d, _z]),
    "dmpc_gradient": (_s, [_p, _d, _z, _d, _z, _d, _z, _d, _z, _d, _z, _d, _z, _d, _z, _d, _z]),
    "dmpc_plant_set_progress": (_s, [_p, DmpcProgressFn, c_void_p]),
    "dmpc_plant_state_layout": (_s, [_p, POINTER(c_char), _z, POINTER(_z)]),
    "dmpc_mpc_options_default": (_s, [POINTER(DmpcMpcOptions)]),
    "dmpc_mpc_create": (_s, [_p, POINTER(DmpcMpcOptions), c_char_p, POINTER(_p)]),
    "dmpc_mpc_create_with_terms": (_s, [_p, POINTER(DmpcMpcOptions), c_char_p,
                                        POINTER(DmpcCustomTerm), _z, POINTER(_p)]),
    "dmpc_mpc_free": (None, [_p]),
    "dmpc_mpc_set_bounds": (_s, [_p, _d, _d, _z, _d, _z]),
    "dmpc_mpc_set_learning_rates": (_s, [_p, _d, _z]),
    "dmpc_mpc_set_progress": (_s, [_p, DmpcProgressFn, c_void_p]),
    "dmpc_mpc_set_plan": (_s, [_p, _d, _z]),
    "dmpc_mpc_reset": (_s, [_p]),
    "dmpc_mpc_solve": (_s, [_p, _d, _z, _d, _z, _d, _z, _d, _z, POINTER(DmpcSolveInfo)]),
    "dmpc_mpc_plan": (_s, [_p, _d, _z]),
    "dmpc_mpc_predicted_outputs": (_s, [_p, _d, _z]),
    "dmpc_mpc_loss_history": (_s, [_p, _d, _z, POINTER(_z)]),
    "dmpc_mpc_plan_information": (_s, [_p, _d, _z, _d, _z, _d, _z, _d, _z]),
    "dmpc_estimator_options_default": (_s, [POINTER(DmpcEstimatorOptions)]),
    "dmpc_estimator_create": (_s, [_p, POINTER(DmpcEstimatorOptions), POINTER(_p)]),
    "dmpc_estimator_free": (None, [_p]),
    "dmpc_estimator_set_bounds": (_s, [_p, _d, _d, _z]),
    "dmpc_estimator_set_prior": (_s, [_p, _d, _z, c_double]),
    "dmpc_estimator_set_output_weights": (_s, [_p, _d, _z]),
    "dmpc_estimator_set_reparameterization": (_s, [_p, POINTER(c_uint32), _z, _d, _z]),
    "dmpc_estimator_push": (_s, [_p, _d, _z, _d, _z, _d, _z]),
    "dmpc_estimator_record_count": (_s, [_p, POINTER(_z)]),
    "dmpc_estimator_clear": (_s, [_p]),
    "dmpc_estimate_theta": (_s, [_p, _d, _z, POINTER(DmpcSolveInfo)]),
    "dmpc_estimator_standard_errors": (_s, [_p, _d, _z, _d, _z]),
    "dmpc_estimator_loss_history": (_s, [_p, _d, _z, POINTER(_z)]),
    "dmpc_plant_callbacks_default": (_s, [POINTER(DmpcPlantCallbacks)]),
    "dmpc_plant_create_callbacks": (_s, [POINTER(DmpcPlantCallbacks), POINTER(_p)]),
    "dmpc_callback_error": (None, [c_char_p]),
    "dmpc_plant_check_gradient": (_s, [_p, _d, _z, _d, _z, _d, _z, _z, ctypes.c_uint64,
                                       POINTER(DmpcGradientCheck)]),
    "dmpc_plant_output_layout": (_s, [_p, POINTER(c_char), _z, POINTER(_z)]),
    "dmpc_mpc_set_reference": (_s, [_p, _z, _d, _z]),
    "dmpc_mpc_set_bound": (_s, [_p, _z, _d, _z]),
    "dmpc_mpc_set_term_weight": (_s, [_p, _z, c_double]),
    "dmpc_mpc_set_excitation_prior": (_s, [_p, _z, _d, _z]),
    "dmpc_mpc_set_linear_constraint_bounds": (_s, [_p, _z, c_double, c_double]),
    "dmpc_mpc_add_constraint": (_s, [_p, DmpcConstraintFn, DmpcConstraintVjpFn, _z, c_void_p]),
    "dmpc_estimator_set_window": (_s, [_p, _z]),
    "dmpc_mhe_options_default": (_s, [POINTER(DmpcMheOptions)]),
    "dmpc_mhe_create": (_s, [_p, POINTER(DmpcMheOptions), POINTER(_p)]),
    "dmpc_mhe_free": (None, [_p]),
    "dmpc_mhe_set_arrival_prior": (_s, [_p, _d, _z, _d, _z]),
    "dmpc_mhe_set_output_weights": (_s, [_p, _d, _z]),
    "dmpc_mhe_set_state_bounds": (_s, [_p, _d, _d, _z]),
    "dmpc_mhe_set_theta_bounds": (_s, [_p, _d, _d, _z]),
    "dmpc_mhe_push": (_s, [_p, _d, _z, _d, _z, POINTER(ctypes.c_uint8), _z]),
    "dmpc_mhe_estimate": (_s, [_p, _d, _z, _d, _z, POINTER(DmpcSolveInfo)]),
    "dmpc_mhe_window_start": (_s, [_p, _d, _z]),
    "dmpc_mhe_loss_history": (_s, [_p, _d, _z, POINTER(_z)]),
    "dmpc_mhe_record_count": (_s, [_p, POINTER(_z)]),
    "dmpc_estimator_push_masked": (_s, [_p, _d, _z, _d, _z, _d, _z, POINTER(ctypes.c_uint8), _z]),
    "dmpc_mpc_save": (_s, [_p, POINTER(ctypes.c_uint8), _z, POINTER(_z)]),
    "dmpc_mpc_restore": (_s, [_p, POINTER(ctypes.c_uint8), _z]),
    "dmpc_estimator_save": (_s, [_p, POINTER(ctypes.c_uint8), _z, POINTER(_z)]),
    "dmpc_estimator_restore": (_s, [_p, POINTER(ctypes.c_uint8), _z]),
    "dmpc_mhe_save": (_s, [_p, POINTER(ctypes.c_uint8), _z, POINTER(_z)]),
    "dmpc_mhe_restore": (_s, [_p, POINTER(ctypes.c_uint8), _z]),
    "dmpc_estimator_information": (_s, [_p, _d, _z, _d, _z]),
    "dmpc_estimator_diagnostics": (_s, [_p, _d, _z, POINTER(DmpcIdentifiability), _d, _z, _d,
                                        _z, _d, _z]),
}


def _in_directory(directory: pathlib.Path) -> pathlib.Path | None:
    for name in (SONAME, "libdiffmpc.so"):
        if (directory / name).is_file():
            return directory / name
    return None


def find_library() -> pathlib.Path:
    """The path of the library this package loads (see the module docstring for the order)."""
    explicit = os.environ.get("DIFFMPC_LIB")
    if explicit:
        path = pathlib.Path(explicit)
        if path.is_dir():
            found = _in_directory(path)
            if found is None:
                raise OSError(f"DIFFMPC_LIB={explicit} is a directory without {SONAME}")
            return found
        if not path.is_file():
            raise OSError(f"DIFFMPC_LIB={explicit} does not exist")
        return path
    bundled = _in_directory(pathlib.Path(__file__).resolve().parent)
    if bundled is not None:
        return bundled
    repository = pathlib.Path(__file__).resolve().parents[2]
    target = pathlib.Path(os.environ.get("CARGO_TARGET_DIR", repository / "target"))
    for profile in ("release", "debug"):
        candidate = target / profile / "libdiffmpc.so"
        if candidate.is_file():
            return candidate
    raise OSError(f"{SONAME} not found: install the package (`pip install .`), or set "
                  f"DIFFMPC_LIB to the library or its directory")


library_path = find_library()
lib = ctypes.CDLL(str(library_path))
for _name, (_restype, _argtypes) in FUNCTIONS.items():
    _function = getattr(lib, _name)
    _function.restype = _restype
    _function.argtypes = _argtypes
