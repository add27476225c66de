"""``DmpcMhe``: moving-horizon estimation of the state from (sparse, possibly missing) readings."""

from __future__ import annotations

import ctypes
from ctypes import byref, c_size_t, c_void_p
from enum import IntEnum
from typing import Any, Mapping, Optional, Tuple

import numpy as np

from ._arrays import ArrayLike, pointer, vector
from ._handle import Handle
from ._library import DmpcMheOptions, lib
from . import _snapshot
from ._options import fill, history
from .plant import Plant
from .status import DiffmpcError, SolveInfo, Status, check, new_c_info


class MheSolver(IntEnum):
    """``DmpcMheSolver``: how the window problem is solved."""

    #: Gauss–Newton with Marquardt damping (states of up to a few hundred values).
    LEVENBERG_MARQUARDT = 0
    #: Matrix-free projected L-BFGS (field states such as the swimmer's).
    LBFGSB = 1


class Mhe(Handle):
    """A moving-horizon estimator (paper eq. 8) of the state of a dynamic ``plant`` (copied);
    ``options`` override ``DmpcMheOptions`` by field name (``"solver"`` as an
    :class:`MheSolver` or its lower-case name, ``"estimate_theta"`` a bool). The arrival prior
    starts as the plant's initial state."""

    _free = lib.dmpc_mhe_free

    def __init__(self, plant: Plant, options: Optional[Mapping[str, Any]] = None):
        self._recreate = (getattr(plant, "_spec", None), dict(options or {}))
        opts = DmpcMheOptions()
        check(lib.dmpc_mhe_options_default(byref(opts)))
        options = dict(options or {})
        if "estimate_theta" in options:
            options["estimate_theta"] = 1 if options["estimate_theta"] else 0
        fill(opts, options, {"solver": MheSolver}, "MHE options")
        self.dims = plant.dims
        handle = c_void_p()
        check(lib.dmpc_mhe_create(plant._handle, byref(opts), byref(handle)))
        super().__init__(handle)

    def set_arrival_prior(self, state: ArrayLike, weights: ArrayLike) -> None:
        """The prior of the window's first state (nx values) and P (1 or nx weights >= 0)."""
        check(lib.dmpc_mhe_set_arrival_prior(self._handle, *pointer(vector(state, "state")),
                                             *pointer(vector(weights, "weights"))))

    def set_output_weights(self, weights: ArrayLike) -> None:
        """R = diag(weights): 1 or ny values >= 0 (typically 1/sigma² of each sensor)."""
        check(lib.dmpc_mhe_set_output_weights(self._handle, *pointer(vector(weights, "weights"))))

    def set_state_bounds(self, lower: ArrayLike, upper: ArrayLike) -> None:
        """Box bounds on the window's first state (nx values each; ±inf = none)."""
        lo, hi = vector(lower, "lower"), vector(upper, "upper")
        if lo.size != hi.size:
            raise DiffmpcError(Status.ERROR_LENGTH_MISMATCH,
                               f"lower has {lo.size} values but upper has {hi.size}")
        check(lib.dmpc_mhe_set_state_bounds(self._handle, pointer(lo)[0], pointer(hi)[0], lo.size))

    def push(self, u: ArrayLike, y: ArrayLike, valid: Optional[ArrayLike] = None) -> None:
        """Adds one control step's record: the input applied (nu) and the readings (ny);
        ``valid`` (ny booleans) masks missing readings, which may hold anything (NaN too)."""
        mask = None
        n = 0
        if valid is not None:
            flags = np.ascontiguousarray(np.asarray(valid, dtype=bool).reshape(-1), dtype=np.uint8)
            mask, n = flags.ctypes.data_as(ctypes.POINTER(ctypes.c_uint8)), flags.size
        check(lib.dmpc_mhe_push(self._handle, *pointer(vector(u, "u")),
                                *pointer(vector(y, "y")), mask, n))

    def estimate(self, theta: ArrayLike) -> Tuple[np.ndarray, np.ndarray, SolveInfo]:
        """Solves the window problem: returns (x̂_{t|t}, theta, what the solve did). ``theta`` is
        what the model runs with; with ``estimate_theta`` also the prior and starting guess,
        and the returned theta is the estimate."""
        theta_out = vector(theta, "theta").copy()
        x_hat = np.empty(self.dims.nx)
        info = new_c_info()
        check(lib.dmpc_mhe_estimate(self._handle, *pointer(theta_out), *pointer(x_hat),
                                    byref(info)))
        return x_hat, theta_out, SolveInfo.from_c(info)

    def window_start(self) -> np.ndarray:
        """The estimate of the window's first state (the prior before any solve)."""
        out = np.empty(self.dims.nx)
        check(lib.dmpc_mhe_window_start(self._handle, *pointer(out)))
        return out

    def __len__(self) -> int:
        """The number of records held."""
        n = c_size_t(0)
        check(lib.dmpc_mhe_record_count(self._handle, byref(n)))
        return n.value

    @property
    def loss_history(self) -> np.ndarray:
        """The loss at every iteration of the last estimate."""
        return history(lib.dmpc_mhe_loss_history, self._handle)

    def save(self) -> bytes:
        """The MHE's run-time state (records with their masks, arrival prior and weights,
        output weights, bounds, last estimates, loss history) as a versioned, checksummed
        blob."""
        return _snapshot.save(lib.dmpc_mhe_save, self._handle)

    def restore(self, blob: bytes) -> None:
        """Restores a blob from :meth:`save` of an MHE created from the same plant config and
        options. A truncated, corrupted or foreign blob raises :class:`DiffmpcError` and
        changes nothing."""
        _snapshot.restore(lib.dmpc_mhe_restore, self._handle, blob)

    def __reduce__(self):
        spec, options = self._recreate
        return (_rebuild, (_snapshot.require_spec(spec, "this Mhe"), options, self.save()))


def _rebuild(spec, options, blob) -> Mhe:
    plant = _snapshot.make_plant(spec)
    mhe = Mhe(plant, options)
    mhe.restore(blob)
    plant.close()
    return mhe
