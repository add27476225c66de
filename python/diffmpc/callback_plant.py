"""Bring your own plant: a diffmpc plant whose step and reverse-mode rule are numpy functions.

    import numpy as np
    from diffmpc import CallbackPlant, check_gradient

    def step(x, u, theta):                 # -> (x_next (nx), y (ny))
        x_next = 0.9 * x + theta[0] * u
        return x_next, x_next
    def step_vjp(x, u, theta, x_next_bar, y_bar):   # -> (x_bar, u_bar, theta_bar)
        g = x_next_bar + y_bar
        return 0.9 * g, theta[0] * g, [g @ u]
    plant = CallbackPlant(nx=1, nu=1, ny=1, ntheta=1, step=step, step_vjp=step_vjp,
                          nominal_theta=[0.5])
    check_gradient(plant, steps=10)        # worst relative errors, ~1e-10 for a correct VJP

The result is an ordinary :class:`diffmpc.Plant`: rollouts, gradients, clones, every MPC solver
and the estimator work on it. An exception raised in a callback fails the library call with
``DMPC_ERROR_CALLBACK`` and the Python message ("rollout step 3: step callback returned 1:
ValueError: ..."); the original exception is kept in ``plant.callback_errors``. The Python
functions stay alive as long as the plant or any copy of it (clones, controllers, estimators)
does. Copies share the functions: the library calls them one at a time, never concurrently.
"""

from __future__ import annotations

import ctypes
import functools
import itertools
import threading
from ctypes import byref, c_char_p, c_double, c_void_p

import numpy as np

from ._arrays import optional_vector, pointer
from ._library import (DmpcCloneUserDataFn, DmpcFreeUserDataFn, DmpcGradientCheck,
                       DmpcPlantCallbacks, DmpcPlantStepFn, DmpcPlantStepJvpFn,
                       DmpcPlantStepVjpFn, lib)
from .plant import Plant
from .status import Status, check

__all__ = ["CallbackPlant", "check_gradient"]


class _Functions:
    """The Python side of one user_data: the callables, their dims and the errors they raised."""

    def __init__(self, dims, step, step_vjp, step_jvp):
        self.dims = dims
        self.step, self.step_vjp, self.step_jvp = step, step_vjp, step_jvp
        self.errors: list[BaseException] = []


# user_data is a key into this registry; the library calls _free_user_data when the last plant
# using it is freed, which is what keeps the callables alive exactly as long as needed.
_LIVE: dict[int, _Functions] = {}
_LIVE_LOCK = threading.Lock()
_KEYS = itertools.count(1)


@functools.lru_cache(maxsize=None)
def _array_type(n: int):
    return ctypes.c_double * n


def _view(pointer, n: int) -> np.ndarray:
    # The library's buffer as a writable numpy array, without a copy. np.ctypeslib.as_array
    # builds a new ctypes array type on every call (≈ 3× slower): callbacks run thousands of
    # times per solve, so the type is cached per length.
    if not n:
        return np.empty(0)
    return np.frombuffer(_array_type(n).from_address(ctypes.addressof(pointer.contents)),
                         dtype=np.float64)


def _write(pointer, n: int, values, what: str) -> None:
    values = np.asarray(values, dtype=np.float64).reshape(-1)
    if values.size != n:
        raise ValueError(f"{what} has {values.size} values, expected {n}")
    if n:
        _view(pointer, n)[:] = values


def _fail(functions: _Functions, error: BaseException) -> int:
    functions.errors.append(error)
    lib.dmpc_callback_error(f"{type(error).__name__}: {error}".encode("utf-8", "replace"))
    return 1


def _lookup(user_data) -> _Functions:
    with _LIVE_LOCK:
        functions = _LIVE.get(user_data)
    if functions is None:  # a library bug: user_data is released only after the last copy
        lib.dmpc_callback_error(b"callback_plant: unknown user_data")
    return functions


@DmpcPlantStepFn
def _step(x, u, theta, x_next, y, user_data):
    f = _lookup(user_data)
    if f is None:
        return 1
    nx, nu, ny, nt = f.dims
    try:
        x_new, y_new = f.step(_view(x, nx).copy(), _view(u, nu).copy(), _view(theta, nt).copy())
        _write(x_next, nx, x_new, "step: x_next")
        _write(y, ny, y_new, "step: y")
        return 0
    except BaseException as error:  # it cannot cross the C frames: report it instead
        return _fail(f, error)


@DmpcPlantStepVjpFn
def _step_vjp(x, u, theta, x_next_bar, y_bar, x_bar, u_bar, theta_bar, user_data):
    f = _lookup(user_data)
    if f is None:
        return 1
    nx, nu, ny, nt = f.dims
    try:
        xb, ub, tb = f.step_vjp(_view(x, nx).copy(), _view(u, nu).copy(),
                                _view(theta, nt).copy(), _view(x_next_bar, nx).copy(),
                                _view(y_bar, ny).copy())
        _write(x_bar, nx, xb, "step_vjp: x_bar")
        _write(u_bar, nu, ub, "step_vjp: u_bar")
        _write(theta_bar, nt, tb, "step_vjp: theta_bar")
        return 0
    except BaseException as error:
        return _fail(f, error)


@DmpcPlantStepJvpFn
def _step_jvp(x, u, theta, x_dot, u_dot, theta_dot, x_next_dot, y_dot, user_data):
    f = _lookup(user_data)
    if f is None:
        return 1
    nx, nu, ny, nt = f.dims
    try:
        xd, yd = f.step_jvp(_view(x, nx).copy(), _view(u, nu).copy(), _view(theta, nt).copy(),
                            _view(x_dot, nx).copy(), _view(u_dot, nu).copy(),
                            _view(theta_dot, nt).copy())
        _write(x_next_dot, nx, xd, "step_jvp: x_next_dot")
        _write(y_dot, ny, yd, "step_jvp: y_dot")
        return 0
    except BaseException as error:
        return _fail(f, error)


@DmpcFreeUserDataFn
def _free_user_data(user_data):
    with _LIVE_LOCK:
        _LIVE.pop(user_data, None)


def _names(names, n: int, what: str):
    if names is None:
        return None
    names = [str(name).encode() for name in names]
    if len(names) != n:
        raise ValueError(f"{what} has {len(names)} names, expected {n}")
    return (c_char_p * max(1, n))(*names)


def _optional(values, n: int, what: str):
    if values is None:
        return None
    array = np.ascontiguousarray(values, dtype=np.float64).reshape(-1)
    if array.size != n:
        raise ValueError(f"{what} has {array.size} values, expected {n}")
    return array


class CallbackPlant(Plant):
    """A plant from numpy functions (see the module docstring for their signatures).

    ``step(x, u, theta) -> (x_next, y)``, ``step_vjp(x, u, theta, x_next_bar, y_bar) ->
    (x_bar, u_bar, theta_bar)`` and, optionally, ``step_jvp(x, u, theta, x_dot, u_dot,
    theta_dot) -> (x_next_dot, y_dot)``; every argument is a fresh 1-D float64 array. Defaults
    (``nominal_input``, ``nominal_theta``, ``initial_state``) are zeros unless given; names are
    used in the library's messages."""

    def __init__(self, nx: int, nu: int, ny: int, ntheta: int, step, step_vjp, step_jvp=None, *,
                 nominal_input=None, nominal_theta=None, initial_state=None, input_names=None,
                 output_names=None, parameter_names=None, state_names=None):
        dims = tuple(int(n) for n in (nx, nu, ny, ntheta))
        functions = _Functions(dims, step, step_vjp, step_jvp)
        callbacks = DmpcPlantCallbacks()
        check(lib.dmpc_plant_callbacks_default(byref(callbacks)))
        callbacks.nx, callbacks.nu, callbacks.ny, callbacks.ntheta = dims
        callbacks.step = _step
        callbacks.step_vjp = _step_vjp
        callbacks.step_jvp = _step_jvp if step_jvp is not None else DmpcPlantStepJvpFn()
        callbacks.clone_user_data = DmpcCloneUserDataFn()  # copies share: one call at a time
        callbacks.free_user_data = _free_user_data
        keep = []  # the arrays below only need to outlive the create call (they are copied)
        for field, values, n in (("nominal_input", nominal_input, dims[1]),
                                 ("nominal_theta", nominal_theta, dims[3]),
                                 ("initial_state", initial_state, dims[0])):
            array = _optional(values, n, field)
            if array is not None:
                keep.append(array)
                setattr(callbacks, field, array.ctypes.data_as(ctypes.POINTER(c_double)))
        for field, names, n in (("input_names", input_names, dims[1]),
                                ("output_names", output_names, dims[2]),
                                ("parameter_names", parameter_names, dims[3]),
                                ("state_names", state_names, dims[0])):
            array = _names(names, n, field)
            if array is not None:
                keep.append(array)
                setattr(callbacks, field, array)
        key = next(_KEYS)
        with _LIVE_LOCK:
            _LIVE[key] = functions
        callbacks.user_data = key
        handle = c_void_p()
        status = lib.dmpc_plant_create_callbacks(byref(callbacks), byref(handle))
        if status != Status.OK:
            with _LIVE_LOCK:  # on failure the library did not take user_data
                _LIVE.pop(key, None)
            check(status)
        self._functions = functions
        self._adopt(handle)

    @property
    def callback_errors(self) -> list[BaseException]:
        """Every exception the callbacks raised so far (on this plant and its copies)."""
        return self._functions.errors


def check_gradient(plant: Plant, steps: int, x0=None, u_seq=None, theta=None, seed: int = 1):
    """``dmpc_plant_check_gradient``: the worst relative errors of the plant's VJP against
    central differences (``u``, ``theta``, ``x0``) and against its JVP (``*_jvp``, None when the
    plant has none), over a ``steps``-step rollout from x0 (None: the plant's state) with u_seq
    (None: the nominal input) and theta (None: the nominal theta)."""
    out = DmpcGradientCheck()
    out.struct_size = ctypes.sizeof(DmpcGradientCheck)
    arrays = [optional_vector(v, name) for v, name in ((x0, "x0"), (u_seq, "u_seq"),
                                                         (theta, "theta"))]
    args = [a for array in arrays for a in pointer(array)]
    check(lib.dmpc_plant_check_gradient(plant._handle, *args, int(steps), int(seed),
                                                 byref(out)))
    jvp = (lambda v: float(v)) if out.has_jvp else (lambda v: None)
    return {"u": out.u_error, "theta": out.theta_error, "x0": out.x0_error,
            "u_jvp": jvp(out.u_jvp_error), "theta_jvp": jvp(out.theta_jvp_error),
            "x0_jvp": jvp(out.x0_jvp_error), "max": out.max_error,
            "has_jvp": bool(out.has_jvp), "directions": out.directions}

