"""``DmpcEstimator``: windowed estimation of the unknown parameters theta from records."""

from __future__ import annotations

import ctypes
from ctypes import byref, c_size_t, c_uint32, c_void_p, sizeof
from dataclasses import dataclass
from enum import IntEnum
from typing import Any, Mapping, Optional, Sequence, Tuple, Union

import numpy as np

from ._arrays import ArrayLike, optional_vector, pointer, vector
from ._handle import Handle
from ._library import DmpcEstimatorOptions, DmpcIdentifiability, lib
from . import _snapshot
from ._options import enum_value, fill, history
from .plant import Plant
from .status import DiffmpcError, SolveInfo, Status, check, new_c_info


class EstimatorSolver(IntEnum):
    """``DmpcEstimatorSolver``: the solver of each estimate."""

    #: Adam (the paper's accelerator estimator).
    ADAM = 0
    #: Levenberg–Marquardt on the window's residuals.
    LEVENBERG_MARQUARDT = 1
    #: Plain gradient descent.
    GRADIENT_DESCENT = 2


class Reparameterization(IntEnum):
    """``DmpcReparameterization``: how a component of theta is searched."""

    #: As itself.
    IDENTITY = 0
    #: As theta / c for a scale c.
    SCALE = 1
    #: As log theta (starting guess and bounds must be positive).
    LOG = 2


#: One component's reparameterisation: a kind (enum or name) or ``("scale", c)``.
ReparameterizationSpec = Union[Reparameterization, str, Tuple[Union[Reparameterization, str], float]]


@dataclass(frozen=True)
class Diagnostics:
    """Identifiability of theta from the window (``dmpc_estimator_diagnostics``): the
    Gauss–Newton information matrix F = JᵀJ of the weighted residuals w.r.t. theta itself (the
    prior left out). ``condition_number`` is ``inf`` and ``reciprocal_condition`` 0 when F is
    singular (``rank < ntheta``); a parameter in an unidentified direction has an infinite
    standard error and NaN correlations (the C call encodes these as -1 and 0)."""

    information: np.ndarray
    eigenvalues: np.ndarray
    min_eigenvalue: float
    max_eigenvalue: float
    condition_number: float
    reciprocal_condition: float
    condition_number_phi: float
    reciprocal_condition_phi: float
    rank: int
    standard_errors: np.ndarray
    correlation: np.ndarray
    residual_count: int
    sigma2: float

    @property
    def identified(self) -> bool:
        """Whether every direction of theta is determined by the window (full rank)."""
        return self.rank == self.information.shape[0]


class Estimator(Handle):
    """A windowed estimator of theta on its own copy of ``plant``; ``options`` override the
    defaults of ``DmpcEstimatorOptions`` by field name (``"solver"`` as an
    :class:`EstimatorSolver` or its lower-case name). The box is unbounded, there is no prior,
    every output weighs 1 and every component is searched as itself until changed."""

    _free = lib.dmpc_estimator_free

    def __init__(self, plant: Plant, options: Optional[Mapping[str, Any]] = None):
        opts = DmpcEstimatorOptions()
        check(lib.dmpc_estimator_options_default(byref(opts)))
        fill(opts, options, {"solver": EstimatorSolver}, "estimator options")
        self.dims = plant.dims
        self._plant_progress = plant._progress
        self._recreate = (getattr(plant, "_spec", None), dict(options or {}))
        handle = c_void_p()
        check(lib.dmpc_estimator_create(plant._handle, byref(opts), byref(handle)))
        super().__init__(handle)

    def set_bounds(self, theta_min: ArrayLike, theta_max: ArrayLike) -> None:
        """The box ``theta_min <= theta <= theta_max`` (ntheta values each; ±inf = unbounded)."""
        lo, hi = vector(theta_min, "theta_min"), vector(theta_max, "theta_max")
        if lo.size != hi.size:
            raise DiffmpcError(Status.ERROR_LENGTH_MISMATCH,
                               f"theta_min has {lo.size} values but theta_max has {hi.size}")
        check(lib.dmpc_estimator_set_bounds(self._handle, pointer(lo)[0], pointer(hi)[0], lo.size))

    def set_prior(self, theta_bar: ArrayLike, weight: float) -> None:
        """The prior term ``weight * ||theta - theta_bar||²`` (weight finite, >= 0)."""
        check(lib.dmpc_estimator_set_prior(self._handle, *pointer(vector(theta_bar, "theta_bar")),
                                           float(weight)))

    def set_window(self, window: int) -> None:
        """Changes the window W at run time (0 = every record held; at most the capacity)."""
        check(lib.dmpc_estimator_set_window(self._handle, int(window)))

    def set_output_weights(self, weights: ArrayLike) -> None:
        """The output weights R = diag(weights): ny non-negative values."""
        check(lib.dmpc_estimator_set_output_weights(self._handle,
                                                    *pointer(vector(weights, "weights"))))

    def set_reparameterization(self, kinds: Sequence[ReparameterizationSpec]) -> None:
        """How each component is searched: one entry per component, a
        :class:`Reparameterization` (or its name: ``"identity"``, ``"log"``) or
        ``("scale", c)`` with c finite and > 0."""
        codes, scales = [], []
        for kind in kinds:
            name, scale = kind if isinstance(kind, tuple) else (kind, 1.0)
            codes.append(enum_value(Reparameterization, name, "set_reparameterization"))
            scales.append(scale)
        code_array = (c_uint32 * max(1, len(codes)))(*codes)
        check(lib.dmpc_estimator_set_reparameterization(
            self._handle, code_array, len(codes), *pointer(vector(scales, "scales"))))

    def push(self, x_start: Optional[ArrayLike], u: ArrayLike, y: ArrayLike) -> None:
        """Adds one record of a control step: the state it started from (nx values; None for a
        static plant), the input applied (nu) and the measurement (ny). At capacity the oldest
        record is dropped."""
        check(lib.dmpc_estimator_push(
            self._handle, *pointer(optional_vector(x_start, "x_start")),
            *pointer(vector(u, "u")), *pointer(vector(y, "y"))))

    def push_masked(self, x_start: Optional[ArrayLike], u: ArrayLike, y: ArrayLike,
                    valid: Optional[ArrayLike]) -> None:
        """As :meth:`push`, with ``valid`` (ny booleans, None = all valid) masking readings
        that are missing (a retracted screen): a masked output contributes nothing and may
        hold anything (NaN too); a valid one must be finite."""
        mask, n = None, 0
        if valid is not None:
            flags = np.ascontiguousarray(np.asarray(valid, dtype=bool).reshape(-1), dtype=np.uint8)
            mask, n = flags.ctypes.data_as(ctypes.POINTER(ctypes.c_uint8)), flags.size
        check(lib.dmpc_estimator_push_masked(
            self._handle, *pointer(optional_vector(x_start, "x_start")),
            *pointer(vector(u, "u")), *pointer(vector(y, "y")), mask, n))

    def __len__(self) -> int:
        """The number of records stored."""
        n = c_size_t(0)
        check(lib.dmpc_estimator_record_count(self._handle, byref(n)))
        return n.value

    def clear(self) -> None:
        """Drops every stored record."""
        check(lib.dmpc_estimator_clear(self._handle))

    def estimate(self, theta: ArrayLike) -> Tuple[np.ndarray, SolveInfo]:
        """Estimates theta over the window from the starting guess ``theta`` (ntheta values):
        returns the estimate and what the solve did. With no record pushed yet this is a
        call-order error (``Status.ERROR_INVALID_ARGUMENT``)."""
        out = vector(theta, "theta").copy()
        info = new_c_info()
        check(lib.dmpc_estimate_theta(self._handle, *pointer(out), byref(info)))
        return out, SolveInfo.from_c(info)

    def standard_errors(self, theta: ArrayLike) -> np.ndarray:
        """Standard errors of theta at ``theta`` from the Gauss–Newton approximation of the
        window's cost (ntheta values)."""
        se = np.empty(self.dims.ntheta)
        check(lib.dmpc_estimator_standard_errors(self._handle, *pointer(vector(theta, "theta")),
                                                 *pointer(se)))
        return se

    def information(self, theta: ArrayLike) -> np.ndarray:
        """The Gauss–Newton information matrix F = JᵀJ of the window at ``theta`` (ntheta ×
        ntheta), J the Jacobian of the weighted residuals w.r.t. theta itself, prior left out."""
        n = self.dims.ntheta
        out = np.empty(n * n)
        check(lib.dmpc_estimator_information(self._handle, *pointer(vector(theta, "theta")),
                                             *pointer(out)))
        return out.reshape(n, n)

    def diagnostics(self, theta: ArrayLike) -> Diagnostics:
        """Identifiability of theta at ``theta``: F, its eigenvalues (ascending), condition
        number, rank, standard errors and correlations (see :class:`Diagnostics`)."""
        n = self.dims.ntheta
        info = DmpcIdentifiability()
        info.struct_size = sizeof(DmpcIdentifiability)
        eig, se, corr = np.empty(n), np.empty(n), np.empty(n * n)
        check(lib.dmpc_estimator_diagnostics(
            self._handle, *pointer(vector(theta, "theta")), byref(info), *pointer(eig),
            *pointer(se), *pointer(corr)))
        unidentified = se < 0.0
        se = np.where(unidentified, np.inf, se)
        corr = corr.reshape(n, n)
        corr[unidentified, :] = np.nan
        corr[:, unidentified] = np.nan

        def condition(reciprocal: float) -> float:
            return np.inf if reciprocal == 0.0 else 1.0 / reciprocal

        return Diagnostics(
            information=self.information(theta), eigenvalues=eig,
            min_eigenvalue=info.min_eigenvalue, max_eigenvalue=info.max_eigenvalue,
            condition_number=condition(info.reciprocal_condition),
            reciprocal_condition=info.reciprocal_condition,
            condition_number_phi=condition(info.reciprocal_condition_phi),
            reciprocal_condition_phi=info.reciprocal_condition_phi, rank=info.rank,
            standard_errors=se, correlation=corr,
            residual_count=info.residual_count, sigma2=info.sigma2)

    @property
    def loss_history(self) -> np.ndarray:
        """The loss at every iteration of the last estimate."""
        return history(lib.dmpc_estimator_loss_history, self._handle)

    def save(self) -> bytes:
        """The estimator's run-time state (records with their masks, window, box, prior,
        weights, reparameterisation, loss history) as a versioned, checksummed blob."""
        return _snapshot.save(lib.dmpc_estimator_save, self._handle)

    def restore(self, blob: bytes) -> None:
        """Restores a blob from :meth:`save` of an estimator created from the same plant
        config and options. A truncated, corrupted or foreign blob raises
        :class:`DiffmpcError` and changes nothing."""
        _snapshot.restore(lib.dmpc_estimator_restore, self._handle, blob)

    def __reduce__(self):
        spec, options = self._recreate
        return (_rebuild, (_snapshot.require_spec(spec, "this Estimator"), options, self.save()))


def _rebuild(spec, options, blob) -> Estimator:
    plant = _snapshot.make_plant(spec)
    estimator = Estimator(plant, options)
    estimator.restore(blob)
    plant.close()
    return estimator
