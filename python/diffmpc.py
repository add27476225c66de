"""diffmpc from Python: ctypes bindings of the C ABI (include/diffmpc.h) and numpy-friendly
wrappers.

    import diffmpc
    plant = diffmpc.Plant({"kind": "linear", "A": [[0.9]], "B": [[0.5]], "C": [[1.0]],
                           "parameters": ["B.0.0"]})
    y, x_final = plant.rollout(u_seq, plant.nominal_theta())
    u_bar, theta_bar, x0_bar = plant.gradient(u_seq, theta, y_bar)

Every failing call raises :class:`DiffmpcError` carrying the library's status and message.
The library is found through ``$DIFFMPC_LIB`` (a path to ``libdiffmpc.so``) or else in the cargo
target directory of this repository (``$CARGO_TARGET_DIR`` or ``target/``; release before debug).
The raw bindings are :data:`lib` (a ``ctypes.CDLL`` with ``argtypes``/``restype`` set for every
exported function, listed in :data:`FUNCTIONS`).
"""

from __future__ import annotations

import ctypes
import json
import os
import pathlib
from collections import namedtuple
from ctypes import (CFUNCTYPE, POINTER, Structure, byref, c_char, c_char_p, c_double, c_int,
                    c_size_t, c_uint32, c_void_p)

import numpy as np

__all__ = ["DiffmpcError", "Plant", "Mpc", "Estimator", "Dims", "lib", "FUNCTIONS", "STATUS",
           "version", "abi_version", "library_path"]

# --- status codes (DmpcStatus) and enums, as in the header ---------------------------------
STATUS = {
    0: "DMPC_OK",
    1: "DMPC_ERROR_NULL_POINTER",
    2: "DMPC_ERROR_INVALID_ARGUMENT",
    3: "DMPC_ERROR_LENGTH_MISMATCH",
    4: "DMPC_ERROR_NON_FINITE",
    5: "DMPC_ERROR_CONFIG",
    6: "DMPC_ERROR_NUMERICAL",
    7: "DMPC_ERROR_UNSUPPORTED",
    8: "DMPC_ERROR_CANCELLED",
    9: "DMPC_ERROR_PANIC",
    10: "DMPC_ERROR_POISONED",
}
globals().update({name: code for code, name in STATUS.items()})

SOLVE_STATUS = {0: "converged", 1: "max_iterations", 2: "non_finite", 3: "stalled"}
MPC_SOLVERS = {"projected_adam": 0, "adam_backtracking": 1, "projected_quasi_newton": 2}
ESTIMATOR_SOLVERS = {"adam": 0, "levenberg_marquardt": 1, "gradient_descent": 2}
REPARAM = {"identity": 0, "scale": 1, "log": 2}
SIZE_MAX = ctypes.c_size_t(-1).value


class DiffmpcError(Exception):
    """A failed library call: ``status`` is the DmpcStatus code, ``status_name`` its name and
    ``message`` the library's message (which names the offending argument or key)."""

    def __init__(self, status: int, message: str):
        self.status = status
        self.status_name = STATUS.get(status, "DMPC_UNKNOWN_STATUS")
        self.message = message
        super().__init__(f"{self.status_name}: {message}")


# --- C types ---------------------------------------------------------------------------------
class DmpcDims(Structure):
    _fields_ = [("nx", c_size_t), ("nu", c_size_t), ("ny", c_size_t), ("ntheta", c_size_t)]


class DmpcSolveInfo(Structure):
    _fields_ = [("struct_size", c_size_t), ("status", c_int), ("iterations", c_size_t),
                ("loss_evaluations", c_size_t), ("gradient_evaluations", c_size_t),
                ("final_loss", c_double), ("optimality", c_double), ("solve_time_s", c_double)]


class DmpcMpcOptions(Structure):
    _fields_ = [("struct_size", c_size_t), ("horizon", c_size_t), ("solver", c_uint32),
                ("max_iterations", c_size_t), ("learning_rate", c_double), ("beta1", c_double),
                ("beta2", c_double), ("epsilon", c_double), ("tolerance", c_double),
                ("armijo_c", c_double), ("backtrack_factor", c_double),
                ("max_backtracks", c_size_t), ("warm_start", c_uint32),
                ("checkpoint_states", c_size_t), ("constraint_tolerance", c_double),
                ("max_outer_iterations", c_size_t), ("penalty", c_double)]


class DmpcEstimatorOptions(Structure):
    _fields_ = [("struct_size", c_size_t), ("window", c_size_t), ("capacity", c_size_t),
                ("solver", c_uint32), ("max_iterations", c_size_t), ("learning_rate", c_double),
                ("tolerance", c_double), ("output_scale", c_double)]


DmpcProgressFn = CFUNCTYPE(c_int, c_double, c_void_p)
DmpcCustomTermFn = CFUNCTYPE(c_int, POINTER(c_double), c_size_t, POINTER(c_double), c_size_t,
                             c_size_t, POINTER(c_double), POINTER(c_double), POINTER(c_double),
                             c_void_p)


class DmpcCustomTerm(Structure):
    _fields_ = [("evaluate", DmpcCustomTermFn), ("user_data", c_void_p), ("weight", c_double)]


_d = POINTER(c_double)
_z = c_size_t
_p = c_void_p  # opaque handles
_s = c_int  # DmpcStatus

#: Every exported function: name -> (restype, argtypes). tests/test_bindings.py checks this
#: against the library's exported symbols.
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
    "dmpc_mpc_set_plan": (_s, [_p, _d, _z]),
    "dmpc_mpc_reset": (_s, [_p]),
    "dmpc_mpc_solve": (_s, [_p, _d, _z, _d, _z, _d, _z, _d, _z, POINTER(DmpcSolveInfo)]),
    "dmpc_mpc_plan": (_s, [_p, _d, _z]),
    "dmpc_mpc_loss_history": (_s, [_p, _d, _z, POINTER(_z)]),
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
}


# --- user-defined plants and the gradient checker (issue 16) ---------------------------------
# Prototypes only; the wrapper is python/callback_plant.py.
STATUS[12] = "DMPC_ERROR_CALLBACK"
DMPC_ERROR_CALLBACK = 12

DmpcPlantStepFn = CFUNCTYPE(c_int, _d, _d, _d, _d, _d, c_void_p)
DmpcPlantStepVjpFn = CFUNCTYPE(c_int, _d, _d, _d, _d, _d, _d, _d, _d, c_void_p)
DmpcPlantStepJvpFn = CFUNCTYPE(c_int, _d, _d, _d, _d, _d, _d, _d, _d, c_void_p)
DmpcCloneUserDataFn = CFUNCTYPE(c_void_p, c_void_p)
DmpcFreeUserDataFn = CFUNCTYPE(None, c_void_p)


class DmpcPlantCallbacks(Structure):
    _fields_ = [("struct_size", c_size_t), ("nx", c_size_t), ("nu", c_size_t), ("ny", c_size_t),
                ("ntheta", c_size_t), ("step", DmpcPlantStepFn), ("step_vjp", DmpcPlantStepVjpFn),
                ("step_jvp", DmpcPlantStepJvpFn), ("clone_user_data", DmpcCloneUserDataFn),
                ("free_user_data", DmpcFreeUserDataFn), ("user_data", c_void_p),
                ("nominal_input", _d), ("nominal_theta", _d), ("initial_state", _d),
                ("input_names", POINTER(c_char_p)), ("output_names", POINTER(c_char_p)),
                ("parameter_names", POINTER(c_char_p)), ("state_names", POINTER(c_char_p))]


class DmpcGradientCheck(Structure):
    _fields_ = [("struct_size", c_size_t), ("u_error", c_double), ("theta_error", c_double),
                ("x0_error", c_double), ("has_jvp", c_uint32), ("u_jvp_error", c_double),
                ("theta_jvp_error", c_double), ("x0_jvp_error", c_double),
                ("max_error", c_double), ("directions", c_size_t), ("relative_step", c_double)]


FUNCTIONS.update({
    "dmpc_plant_callbacks_default": (_s, [POINTER(DmpcPlantCallbacks)]),
    "dmpc_plant_create_callbacks": (_s, [POINTER(DmpcPlantCallbacks), POINTER(_p)]),
    "dmpc_callback_error": (None, [c_char_p]),
    "dmpc_plant_check_gradient": (_s, [_p, _d, _z, _d, _z, _d, _z, _z, ctypes.c_uint64,
                                       POINTER(DmpcGradientCheck)]),
})
# --- end of issue 16 prototypes ----------------------------------------------------------------

def _find_library() -> pathlib.Path:
    explicit = os.environ.get("DIFFMPC_LIB")
    if explicit:
        path = pathlib.Path(explicit)
        if not path.exists():
            raise OSError(f"DIFFMPC_LIB={explicit} does not exist")
        return path
    repo = pathlib.Path(__file__).resolve().parent.parent
    target = pathlib.Path(os.environ.get("CARGO_TARGET_DIR", repo / "target"))
    for profile in ("release", "debug"):
        candidate = target / profile / "libdiffmpc.so"
        if candidate.exists():
            return candidate
    raise OSError(f"libdiffmpc.so not found: set DIFFMPC_LIB or run `cargo build` ({target})")


library_path = _find_library()
lib = ctypes.CDLL(str(library_path))
for _name, (_restype, _argtypes) in FUNCTIONS.items():
    _function = getattr(lib, _name)
    _function.restype = _restype
    _function.argtypes = _argtypes


def version() -> str:
    return lib.dmpc_version().decode()


def abi_version() -> int:
    return lib.dmpc_abi_version()


def last_error_message() -> str:
    """The calling thread's last error message ('' after a successful call)."""
    n = lib.dmpc_last_error_message(None, 0)
    buf = ctypes.create_string_buffer(n + 1)
    lib.dmpc_last_error_message(buf, n + 1)
    return buf.value.decode("utf-8", errors="replace")


def _check(status: int) -> None:
    if status != DMPC_OK:
        raise DiffmpcError(status, last_error_message())


def _array(values, name: str) -> np.ndarray:
    """A contiguous float64 copy-or-view of `values` (any array-like), flattened."""
    array = np.ascontiguousarray(values, dtype=np.float64).reshape(-1)
    return array


def _ptr(array):
    if array is None:
        return None, 0
    return array.ctypes.data_as(_d), array.size


def _info(info: DmpcSolveInfo) -> dict:
    return {"status": SOLVE_STATUS.get(info.status, info.status), "iterations": info.iterations,
            "loss_evaluations": info.loss_evaluations,
            "gradient_evaluations": info.gradient_evaluations, "final_loss": info.final_loss,
            "optimality": info.optimality, "solve_time_s": info.solve_time_s}


def _new_info() -> DmpcSolveInfo:
    info = DmpcSolveInfo()
    info.struct_size = ctypes.sizeof(DmpcSolveInfo)
    return info


def _history(function, handle) -> np.ndarray:
    n = c_size_t(0)
    _check(function(handle, None, 0, byref(n)))
    out = np.empty(n.value)
    _check(function(handle, *_ptr(out), byref(n)))
    return out


def _config_text(config) -> bytes:
    return (config if isinstance(config, str) else json.dumps(config)).encode()


Dims = namedtuple("Dims", "nx nu ny ntheta")


class _Handle:
    _free = None

    def __init__(self, handle: c_void_p):
        self._handle = handle

    def close(self) -> None:
        """Frees the library object now (also done when garbage-collected)."""
        if getattr(self, "_handle", None) and self._handle.value:
            type(self)._free(self._handle)
            self._handle = c_void_p()

    def __del__(self):
        self.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class Plant(_Handle):
    """A plant built from a JSON config (a dict or a JSON string, SPEC §2-4)."""

    _free = lib.dmpc_plant_free

    def __init__(self, config=None, *, _handle=None):
        if _handle is None:
            _handle = c_void_p()
            _check(lib.dmpc_plant_create(_config_text(config), byref(_handle)))
        super().__init__(_handle)
        self._progress = None
        dims = DmpcDims()
        _check(lib.dmpc_plant_dims(self._handle, byref(dims)))
        self.dims = Dims(dims.nx, dims.nu, dims.ny, dims.ntheta)

    @classmethod
    def default(cls, name: str) -> "Plant":
        """One of the embedded plants: "ipf", "swimmer", "swimmer-small"."""
        handle = c_void_p()
        _check(lib.dmpc_plant_create_default(name.encode(), byref(handle)))
        return cls(_handle=handle)

    def clone(self) -> "Plant":
        handle = c_void_p()
        _check(lib.dmpc_plant_clone(self._handle, byref(handle)))
        return Plant(_handle=handle)

    def _get(self, function, n: int) -> np.ndarray:
        out = np.empty(n)
        _check(function(self._handle, *_ptr(out)))
        return out

    def nominal_input(self) -> np.ndarray:
        return self._get(lib.dmpc_plant_nominal_input, self.dims.nu)

    def nominal_theta(self) -> np.ndarray:
        return self._get(lib.dmpc_plant_nominal_theta, self.dims.ntheta)

    @property
    def state(self) -> np.ndarray:
        """The plant's own current state (nx values)."""
        return self._get(lib.dmpc_plant_get_state, self.dims.nx)

    @state.setter
    def state(self, x) -> None:
        _check(lib.dmpc_plant_set_state(self._handle, *_ptr(_array(x, "x"))))

    def reset_state(self) -> None:
        _check(lib.dmpc_plant_reset_state(self._handle))

    def step(self, u, theta) -> np.ndarray:
        """Advances the plant's own state one control step; returns y (ny values)."""
        y = np.empty(self.dims.ny)
        _check(lib.dmpc_plant_step(self._handle, *_ptr(_array(u, "u")),
                                   *_ptr(_array(theta, "theta")), *_ptr(y)))
        return y

    def _steps(self, u_seq: np.ndarray) -> int:
        return u_seq.size // self.dims.nu if self.dims.nu else 0

    def rollout(self, u_seq, theta, x0=None):
        """y (steps x ny) and x_final (nx) from x0 (None: the plant's own state) and u_seq
        (steps x nu, or flat)."""
        u_seq = _array(u_seq, "u_seq")
        steps = self._steps(u_seq)
        y = np.empty((steps, self.dims.ny))
        x_final = np.empty(self.dims.nx)
        _check(lib.dmpc_rollout(self._handle, *_ptr(None if x0 is None else _array(x0, "x0")),
                                *_ptr(u_seq), *_ptr(_array(theta, "theta")), *_ptr(y),
                                *_ptr(x_final)))
        return y, x_final

    def gradient(self, u_seq, theta, y_bar, x0=None, x_final_bar=None):
        """The VJP of `rollout`: (u_bar (steps x nu), theta_bar (ntheta), x0_bar (nx))."""
        u_seq = _array(u_seq, "u_seq")
        steps = self._steps(u_seq)
        u_bar = np.empty((steps, self.dims.nu))
        theta_bar = np.empty(self.dims.ntheta)
        x0_bar = np.empty(self.dims.nx)
        _check(lib.dmpc_gradient(
            self._handle, *_ptr(None if x0 is None else _array(x0, "x0")), *_ptr(u_seq),
            *_ptr(_array(theta, "theta")), *_ptr(_array(y_bar, "y_bar")),
            *_ptr(None if x_final_bar is None else _array(x_final_bar, "x_final_bar")),
            *_ptr(u_bar), *_ptr(theta_bar), *_ptr(x0_bar)))
        return u_bar, theta_bar, x0_bar

    def set_progress(self, callback) -> None:
        """`callback(fraction) -> bool` (False cancels) for long operations, or None to remove.
        Controllers and estimators created afterwards inherit it."""
        if callback is None:
            self._progress = None
            _check(lib.dmpc_plant_set_progress(self._handle, DmpcProgressFn(), None))
            return

        def trampoline(fraction, _user_data):
            try:
                return 1 if callback(fraction) else 0
            except BaseException:  # an exception cancels; it cannot cross the C frames
                return 0

        self._progress = DmpcProgressFn(trampoline)
        _check(lib.dmpc_plant_set_progress(self._handle, self._progress, None))

    @property
    def state_layout(self) -> str:
        n = c_size_t(0)
        _check(lib.dmpc_plant_state_layout(self._handle, None, 0, byref(n)))
        buf = ctypes.create_string_buffer(n.value + 1)
        _check(lib.dmpc_plant_state_layout(self._handle, buf, n.value + 1, byref(n)))
        return buf.value.decode()


def _fill(struct, overrides: dict, enums: dict, what: str):
    for key, value in (overrides or {}).items():
        if key == "struct_size" or key not in dict(struct._fields_):
            known = ", ".join(k for k, _ in struct._fields_ if k != "struct_size")
            raise KeyError(f"{what}: unknown option {key!r} (known: {known})")
        if key in enums:
            if value not in enums[key]:
                raise ValueError(f"{what}: {key} must be one of {sorted(enums[key])}, got {value!r}")
            value = enums[key][value]
        elif key == "warm_start":
            value = 1 if value else 0
        elif key == "checkpoint_states" and value in ("auto", "all"):
            value = 0 if value == "auto" else SIZE_MAX
        setattr(struct, key, value)
    return struct


class Mpc(_Handle):
    """A receding-horizon controller on its own copy of `plant`. `objective`: a dict or JSON
    string (SPEC §2), or None with `custom_terms`; `options`: overrides of the defaults
    (``solver`` by name); `custom_terms`: ``[(fn, weight)]`` with
    ``fn(y (N x ny), u (N x nu)) -> (loss, y_bar, u_bar)``."""

    _free = lib.dmpc_mpc_free

    def __init__(self, plant: Plant, objective, options: dict | None = None, custom_terms=()):
        opts = DmpcMpcOptions()
        _check(lib.dmpc_mpc_options_default(byref(opts)))
        _fill(opts, options, {"solver": MPC_SOLVERS}, "mpc options")
        self.dims = plant.dims
        self.horizon = opts.horizon
        self._plant_progress = plant._progress  # the copy of the plant calls it too
        self._errors = []
        self._callbacks = [DmpcCustomTermFn(self._trampoline(fn)) for fn, _ in custom_terms]
        terms = (DmpcCustomTerm * max(1, len(self._callbacks)))()
        for i, ((_, weight), callback) in enumerate(zip(custom_terms, self._callbacks)):
            terms[i] = DmpcCustomTerm(callback, None, weight)
        text = None if objective is None else _config_text(objective)
        handle = c_void_p()
        _check(lib.dmpc_mpc_create_with_terms(plant._handle, byref(opts), text, terms,
                                              len(self._callbacks), byref(handle)))
        super().__init__(handle)

    def _trampoline(self, fn):
        def evaluate(y, ny, u, nu, horizon, y_bar, u_bar, loss, _user_data):
            try:
                y_arr = np.ctypeslib.as_array(y, (ny,)).reshape(horizon, -1)
                u_arr = np.ctypeslib.as_array(u, (nu,)).reshape(horizon, -1)
                value, gy, gu = fn(y_arr.copy(), u_arr.copy())
                np.ctypeslib.as_array(y_bar, (ny,))[:] = np.asarray(gy, dtype=float).reshape(-1)
                np.ctypeslib.as_array(u_bar, (nu,))[:] = np.asarray(gu, dtype=float).reshape(-1)
                loss[0] = float(value)
                return 0
            except BaseException as error:  # reported after the solve returns
                self._errors.append(error)
                return 1
        return evaluate

    def set_bounds(self, u_min, u_max, du_max) -> None:
        u_min, u_max, du_max = (_array(v, n) for v, n in
                                ((u_min, "u_min"), (u_max, "u_max"), (du_max, "du_max")))
        if u_min.size != u_max.size:
            raise DiffmpcError(DMPC_ERROR_LENGTH_MISMATCH,
                               f"u_min has {u_min.size} values but u_max has {u_max.size}")
        _check(lib.dmpc_mpc_set_bounds(self._handle, _ptr(u_min)[0], _ptr(u_max)[0], u_min.size,
                                       *_ptr(du_max)))

    def set_learning_rates(self, rates) -> None:
        _check(lib.dmpc_mpc_set_learning_rates(self._handle, *_ptr(_array(rates, "rates"))))

    def set_plan(self, u_seq) -> None:
        _check(lib.dmpc_mpc_set_plan(self._handle, *_ptr(_array(u_seq, "u_seq"))))

    def reset(self) -> None:
        _check(lib.dmpc_mpc_reset(self._handle))

    def solve(self, x_hat, theta_hat, u_prev):
        """One receding-horizon solve: (u_apply (nu), info dict)."""
        u_apply = np.empty(self.dims.nu)
        info = _new_info()
        self._errors.clear()
        status = lib.dmpc_mpc_solve(
            self._handle, *_ptr(None if x_hat is None else _array(x_hat, "x_hat")),
            *_ptr(_array(theta_hat, "theta_hat")), *_ptr(_array(u_prev, "u_prev")),
            *_ptr(u_apply), byref(info))
        if status != DMPC_OK and self._errors:
            raise DiffmpcError(status, last_error_message()) from self._errors[0]
        _check(status)
        return u_apply, _info(info)

    @property
    def plan(self) -> np.ndarray:
        out = np.empty((self.horizon, self.dims.nu))
        _check(lib.dmpc_mpc_plan(self._handle, *_ptr(out)))
        return out

    @property
    def loss_history(self) -> np.ndarray:
        return _history(lib.dmpc_mpc_loss_history, self._handle)


class Estimator(_Handle):
    """A windowed estimator of theta on its own copy of `plant`; `options` override the
    defaults (``solver`` by name: "adam" or "levenberg_marquardt")."""

    _free = lib.dmpc_estimator_free

    def __init__(self, plant: Plant, options: dict | None = None):
        opts = DmpcEstimatorOptions()
        _check(lib.dmpc_estimator_options_default(byref(opts)))
        _fill(opts, options, {"solver": ESTIMATOR_SOLVERS}, "estimator options")
        self.dims = plant.dims
        self._plant_progress = plant._progress
        handle = c_void_p()
        _check(lib.dmpc_estimator_create(plant._handle, byref(opts), byref(handle)))
        super().__init__(handle)

    def set_bounds(self, theta_min, theta_max) -> None:
        lo, hi = _array(theta_min, "theta_min"), _array(theta_max, "theta_max")
        if lo.size != hi.size:
            raise DiffmpcError(DMPC_ERROR_LENGTH_MISMATCH,
                               f"theta_min has {lo.size} values but theta_max has {hi.size}")
        _check(lib.dmpc_estimator_set_bounds(self._handle, _ptr(lo)[0], _ptr(hi)[0], lo.size))

    def set_prior(self, theta_bar, weight: float) -> None:
        _check(lib.dmpc_estimator_set_prior(self._handle, *_ptr(_array(theta_bar, "theta_bar")),
                                            float(weight)))

    def set_output_weights(self, weights) -> None:
        _check(lib.dmpc_estimator_set_output_weights(self._handle,
                                                     *_ptr(_array(weights, "weights"))))

    def set_reparameterization(self, kinds) -> None:
        """One entry per component: "identity", "log", or ("scale", c)."""
        codes, scales = [], []
        for kind in kinds:
            name, scale = (kind, 1.0) if isinstance(kind, str) else kind
            if name not in REPARAM:
                raise ValueError(f"unknown reparameterisation {name!r} (known: {sorted(REPARAM)})")
            codes.append(REPARAM[name])
            scales.append(scale)
        code_array = (c_uint32 * max(1, len(codes)))(*codes)
        _check(lib.dmpc_estimator_set_reparameterization(
            self._handle, code_array, len(codes), *_ptr(_array(scales, "scales"))))

    def push(self, x_start, u, y) -> None:
        _check(lib.dmpc_estimator_push(
            self._handle, *_ptr(None if x_start is None else _array(x_start, "x_start")),
            *_ptr(_array(u, "u")), *_ptr(_array(y, "y"))))

    def __len__(self) -> int:
        n = c_size_t(0)
        _check(lib.dmpc_estimator_record_count(self._handle, byref(n)))
        return n.value

    def clear(self) -> None:
        _check(lib.dmpc_estimator_clear(self._handle))

    def estimate(self, theta):
        """From the starting guess `theta`: (estimate (ntheta), info dict)."""
        out = _array(theta, "theta").copy()
        info = _new_info()
        _check(lib.dmpc_estimate_theta(self._handle, *_ptr(out), byref(info)))
        return out, _info(info)

    def standard_errors(self, theta) -> np.ndarray:
        se = np.empty(self.dims.ntheta)
        _check(lib.dmpc_estimator_standard_errors(self._handle, *_ptr(_array(theta, "theta")),
                                                  *_ptr(se)))
        return se

    @property
    def loss_history(self) -> np.ndarray:
        return _history(lib.dmpc_estimator_loss_history, self._handle)
