"""``DmpcPlant``: a differentiable plant, its own current state, rollouts and their gradients."""

from __future__ import annotations

import ctypes
from ctypes import byref, c_size_t, c_void_p
from typing import Callable, NamedTuple, Optional, Tuple

import numpy as np

from . import _arrays
from ._arrays import ArrayLike, Json, optional_vector, pointer, sequence, vector
from ._handle import Handle
from ._library import DmpcDims, DmpcProgressFn, lib
from .status import check

#: ``callback(fraction) -> bool``: progress in [0, 1]; return False to cancel.
ProgressCallback = Callable[[float], bool]


class Dims(NamedTuple):
    """``DmpcDims``: state, input, output and unknown-parameter counts."""

    nx: int
    nu: int
    ny: int
    ntheta: int


class Plant(Handle):
    """A plant built from a JSON config (SPEC §2-4; ``"kind"`` picks the plant): a mapping or
    the JSON text. A bad config raises :class:`DiffmpcError` with ``Status.ERROR_CONFIG`` and a
    message naming the offending key. The plant's own state is initialised on first use."""

    _free = lib.dmpc_plant_free

    def __init__(self, config: Json):
        handle = c_void_p()
        text = _arrays.json_text(config)
        check(lib.dmpc_plant_create(text, byref(handle)))
        self._adopt(handle)
        self._spec = ("config", text)

    def _adopt(self, handle: c_void_p) -> None:
        Handle.__init__(self, handle)
        self._progress = None
        #: How to build this plant again (for pickling the objects made from it): ("config",
        #: JSON bytes) or ("default", name); None for a plant of callbacks.
        self._spec: Optional[Tuple[str, object]] = None
        dims = DmpcDims()
        check(lib.dmpc_plant_dims(self._handle, byref(dims)))
        self.dims = Dims(dims.nx, dims.nu, dims.ny, dims.ntheta)

    @classmethod
    def _from_handle(cls, handle: c_void_p) -> "Plant":
        plant = cls.__new__(cls)
        plant._adopt(handle)
        return plant

    @classmethod
    def default(cls, name: str) -> "Plant":
        """One of the paper's embedded plants: ``"ipf"`` (the IPF beamline), ``"swimmer"`` (the
        256² foil), ``"swimmer-small"`` (a coarse foil for tests)."""
        handle = c_void_p()
        check(lib.dmpc_plant_create_default(name.encode(), byref(handle)))
        plant = cls._from_handle(handle)
        plant._spec = ("default", name)
        return plant

    def clone(self) -> "Plant":
        """An independent copy (same config; its own current state, copied). Useful for a
        "true" plant beside a model."""
        handle = c_void_p()
        check(lib.dmpc_plant_clone(self._handle, byref(handle)))
        plant = Plant._from_handle(handle)
        plant._spec = self._spec
        return plant

    def _get(self, function, n: int) -> np.ndarray:
        out = np.empty(n)
        check(function(self._handle, *pointer(out)))
        return out

    def nominal_input(self) -> np.ndarray:
        """The config's default input (nu values, SI units of the plant's inputs)."""
        return self._get(lib.dmpc_plant_nominal_input, self.dims.nu)

    def nominal_theta(self) -> np.ndarray:
        """The config's default theta (ntheta values)."""
        return self._get(lib.dmpc_plant_nominal_theta, self.dims.ntheta)

    @property
    def state(self) -> np.ndarray:
        """The plant's own current state (nx values; layout: :attr:`state_layout`). The first
        use computes the initial state (any warm-up the config asks for). Setting it replaces
        the state (exactly nx finite values; the round trip is exact)."""
        return self._get(lib.dmpc_plant_get_state, self.dims.nx)

    @state.setter
    def state(self, x: ArrayLike) -> None:
        check(lib.dmpc_plant_set_state(self._handle, *pointer(vector(x, "x"))))

    def reset_state(self) -> None:
        """Puts the plant back into its initial state (recomputed on next use)."""
        check(lib.dmpc_plant_reset_state(self._handle))

    def step(self, u: ArrayLike, theta: ArrayLike) -> np.ndarray:
        """Advances the plant's own state by one control step with input ``u`` (nu values) and
        parameters ``theta`` (ntheta values); returns the measurement y_t (ny values). On
        failure the state does not change."""
        y = np.empty(self.dims.ny)
        check(lib.dmpc_plant_step(self._handle, *pointer(vector(u, "u")),
                                  *pointer(vector(theta, "theta")), *pointer(y)))
        return y

    def rollout(self, u_seq: ArrayLike, theta: ArrayLike,
                x0: Optional[ArrayLike] = None) -> Tuple[np.ndarray, np.ndarray]:
        """A pure rollout from ``x0`` (nx values; None: the plant's current state, which is not
        changed) under ``u_seq`` (steps x nu; 1-D when nu = 1) and ``theta``: returns y
        (steps x ny) and x_final (nx values)."""
        u_seq = sequence(u_seq, "u_seq", self.dims.nu, "nu")
        y = np.empty((u_seq.shape[0], self.dims.ny))
        x_final = np.empty(self.dims.nx)
        check(lib.dmpc_rollout(self._handle, *pointer(optional_vector(x0, "x0")),
                               *pointer(u_seq), *pointer(vector(theta, "theta")), *pointer(y),
                               *pointer(x_final)))
        return y, x_final

    def gradient(self, u_seq: ArrayLike, theta: ArrayLike, y_bar: ArrayLike,
                 x0: Optional[ArrayLike] = None,
                 x_final_bar: Optional[ArrayLike] = None
                 ) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The reverse-mode rule (VJP) of :meth:`rollout`: for the output cotangent ``y_bar``
        (steps x ny) and the final-state cotangent ``x_final_bar`` (nx values; None = 0),
        returns (u_bar (steps x nu), theta_bar (ntheta), x0_bar (nx))."""
        u_seq = sequence(u_seq, "u_seq", self.dims.nu, "nu")
        y_bar = sequence(y_bar, "y_bar", self.dims.ny, "ny")
        u_bar = np.empty((u_seq.shape[0], self.dims.nu))
        theta_bar = np.empty(self.dims.ntheta)
        x0_bar = np.empty(self.dims.nx)
        check(lib.dmpc_gradient(
            self._handle, *pointer(optional_vector(x0, "x0")), *pointer(u_seq),
            *pointer(vector(theta, "theta")), *pointer(y_bar),
            *pointer(optional_vector(x_final_bar, "x_final_bar")),
            *pointer(u_bar), *pointer(theta_bar), *pointer(x0_bar)))
        return u_bar, theta_bar, x0_bar

    def set_progress(self, callback: Optional[ProgressCallback]) -> None:
        """``callback(fraction) -> bool`` (False cancels the operation with
        ``Status.ERROR_CANCELLED``) for long plant operations, or None to remove it. An
        exception inside the callback cancels too. Controllers and estimators created
        afterwards inherit it."""
        if callback is None:
            self._progress = None
            check(lib.dmpc_plant_set_progress(self._handle, DmpcProgressFn(), None))
            return

        def trampoline(fraction, _user_data):
            try:
                return 1 if callback(fraction) else 0
            except BaseException:  # an exception cancels; it cannot cross the C frames
                return 0

        self._progress = DmpcProgressFn(trampoline)
        check(lib.dmpc_plant_set_progress(self._handle, self._progress, None))

    @property
    def state_layout(self) -> str:
        """A description of what each entry of the state is."""
        n = c_size_t(0)
        check(lib.dmpc_plant_state_layout(self._handle, None, 0, byref(n)))
        buf = ctypes.create_string_buffer(n.value + 1)
        check(lib.dmpc_plant_state_layout(self._handle, buf, n.value + 1, byref(n)))
        return buf.value.decode()

    def output_layout(self) -> str:
        """A description of the outputs: their names in order, with units (the swimmer's
        probes are named here)."""
        n = c_size_t(0)
        check(lib.dmpc_plant_output_layout(self._handle, None, 0, byref(n)))
        buf = ctypes.create_string_buffer(n.value + 1)
        check(lib.dmpc_plant_output_layout(self._handle, buf, n.value + 1, byref(n)))
        return buf.value.decode()
