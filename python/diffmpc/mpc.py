"""``DmpcMpc``: the receding-horizon controller."""

from __future__ import annotations

from ctypes import byref, c_void_p
from enum import IntEnum
from typing import Any, Callable, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from ._arrays import ArrayLike, Json, json_text, optional_vector, pointer, sequence, vector
from ._handle import Handle
from ._library import (DmpcConstraintFn, DmpcConstraintVjpFn, DmpcCustomTerm, DmpcCustomTermFn,
                       DmpcMpcOptions, DmpcProgressFn, lib)
from . import _snapshot
from ._options import fill, history
from .plant import Plant
from .status import DiffmpcError, SolveInfo, Status, check, last_error_message, new_c_info

#: ``fn(y (N x ny), u (N x nu)) -> (loss, y_bar (N x ny), u_bar (N x nu))``.
CustomTerm = Callable[[np.ndarray, np.ndarray], Tuple[float, ArrayLike, ArrayLike]]

#: ``fn(y (N x ny), u (N x nu)) -> g (m values, <= 0 where satisfied)``, y in plant units.
ConstraintValue = Callable[[np.ndarray, np.ndarray], ArrayLike]
#: ``vjp(y, u, lam (m)) -> (y_bar (N x ny), u_bar (N x nu))``: the gradients of lam . g.
ConstraintVjp = Callable[[np.ndarray, np.ndarray, np.ndarray], Tuple[ArrayLike, ArrayLike]]


class MpcSolver(IntEnum):
    """``DmpcMpcSolver``: the solver of each receding-horizon problem."""

    #: The paper's projected Adam.
    PROJECTED_ADAM = 0
    #: Adam directions with an Armijo backtracking line search.
    ADAM_BACKTRACKING = 1
    #: Projected quasi-Newton (BFGS in a sequential QP).
    PROJECTED_QUASI_NEWTON = 2


class Mpc(Handle):
    """A receding-horizon controller on its own copy of ``plant`` (it outlives the plant).

    ``objective``: a mapping or JSON text (SPEC §2: ``{"terms": [...], "output_scale": ...}``),
    or None when ``custom_terms`` are given; ``options``: overrides of the defaults of
    ``DmpcMpcOptions`` by field name (``"solver"`` as an :class:`MpcSolver` or its lower-case
    name, ``"checkpoint_states"`` may be ``"auto"`` or ``"all"``); ``custom_terms``:
    ``[(fn, weight)]`` added after the objective's terms, each ``fn(y, u) -> (loss, y_bar,
    u_bar)`` over the horizon."""

    _free = lib.dmpc_mpc_free

    def __init__(self, plant: Plant, objective: Optional[Json],
                 options: Optional[Mapping[str, Any]] = None,
                 custom_terms: Sequence[Tuple[CustomTerm, float]] = ()):
        opts = DmpcMpcOptions()
        check(lib.dmpc_mpc_options_default(byref(opts)))
        fill(opts, options, {"solver": MpcSolver}, "mpc options")
        self.dims = plant.dims
        self.horizon: int = opts.horizon
        self._plant_progress = plant._progress  # the copy of the plant calls it too
        self._errors: List[BaseException] = []
        self._callbacks = [DmpcCustomTermFn(self._trampoline(fn)) for fn, _ in custom_terms]
        terms = (DmpcCustomTerm * max(1, len(self._callbacks)))()
        for i, ((_, weight), callback) in enumerate(zip(custom_terms, self._callbacks)):
            terms[i] = DmpcCustomTerm(callback, None, weight)
        text = None if objective is None else json_text(objective)
        self._recreate = (getattr(plant, "_spec", None), text, dict(options or {}),
                          bool(custom_terms))
        handle = c_void_p()
        check(lib.dmpc_mpc_create_with_terms(plant._handle, byref(opts), text, terms,
                                             len(self._callbacks), byref(handle)))
        super().__init__(handle)

    def _trampoline(self, fn: CustomTerm):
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

    def add_constraint(self, fn: ConstraintValue, vjp: ConstraintVjp, m: int) -> None:
        """Adds a constraint ``g(y, u) <= 0`` of ``m`` values over the horizon (paper eq. 5e),
        enforced by the augmented Lagrangian in every solve after the objective's hard bounds and
        linear ``constraints``. ``fn(y, u)`` returns g; ``vjp(y, u, lam)`` returns the gradients
        of ``lam @ g`` w.r.t. y and u. ``y`` (horizon x ny) is in the plant's own units (not
        multiplied by ``output_scale``), ``u`` is the plan (horizon x nu). An exception raised in
        either is the ``__cause__`` of the solve's :class:`DiffmpcError` (``ERROR_CALLBACK``);
        non-finite values are ``ERROR_NON_FINITE``. The functions live as long as the
        controller."""
        m = int(m)
        value_fn = DmpcConstraintFn(self._constraint_value(fn, m))
        vjp_fn = DmpcConstraintVjpFn(self._constraint_vjp(vjp, m))
        check(lib.dmpc_mpc_add_constraint(self._handle, value_fn, vjp_fn, m, None))
        self._callbacks.extend([value_fn, vjp_fn])

    def _fail(self, error: BaseException) -> int:
        self._errors.append(error)
        lib.dmpc_callback_error(f"{type(error).__name__}: {error}".encode("utf-8", "replace"))
        return 1

    def _constraint_value(self, fn: ConstraintValue, m: int):
        def value(y, ny, u, nu, horizon, g, count, _user_data):
            try:
                y_arr = np.ctypeslib.as_array(y, (ny,)).reshape(horizon, -1)
                u_arr = np.ctypeslib.as_array(u, (nu,)).reshape(horizon, -1)
                out = np.asarray(fn(y_arr.copy(), u_arr.copy()), dtype=float).reshape(-1)
                if out.size != count:
                    raise ValueError(f"the constraint returned {out.size} values, expected m = "
                                     f"{count}")
                np.ctypeslib.as_array(g, (count,))[:] = out
                return 0
            except BaseException as error:  # reported after the solve returns
                return self._fail(error)
        return value

    def _constraint_vjp(self, vjp: ConstraintVjp, m: int):
        def evaluate(y, ny, u, nu, horizon, lam, count, y_bar, u_bar, _user_data):
            try:
                y_arr = np.ctypeslib.as_array(y, (ny,)).reshape(horizon, -1)
                u_arr = np.ctypeslib.as_array(u, (nu,)).reshape(horizon, -1)
                lam_arr = np.ctypeslib.as_array(lam, (count,)).copy()
                gy, gu = vjp(y_arr.copy(), u_arr.copy(), lam_arr)
                gy = np.asarray(gy, dtype=float).reshape(-1)
                gu = np.asarray(gu, dtype=float).reshape(-1)
                if gy.size != ny or gu.size != nu:
                    raise ValueError(f"the constraint VJP returned {gy.size} and {gu.size} "
                                     f"values, expected {ny} (y_bar) and {nu} (u_bar)")
                np.ctypeslib.as_array(y_bar, (ny,))[:] = gy
                np.ctypeslib.as_array(u_bar, (nu,))[:] = gu
                return 0
            except BaseException as error:
                return self._fail(error)
        return evaluate

    def set_bounds(self, u_min: ArrayLike, u_max: ArrayLike, du_max: ArrayLike) -> None:
        """Constraints on every planned input: ``u_min <= u <= u_max`` and
        ``|u_{t+k} - u_{t+k-1}| <= du_max`` (u_{t-1} = the last applied input), each nu values;
        ±inf means no limit."""
        u_min, u_max, du_max = (vector(v, n) for v, n in
                                ((u_min, "u_min"), (u_max, "u_max"), (du_max, "du_max")))
        if u_min.size != u_max.size:
            raise DiffmpcError(Status.ERROR_LENGTH_MISMATCH,
                               f"u_min has {u_min.size} values but u_max has {u_max.size}")
        check(lib.dmpc_mpc_set_bounds(self._handle, pointer(u_min)[0], pointer(u_max)[0],
                                      u_min.size, *pointer(du_max)))

    def set_learning_rates(self, rates: ArrayLike) -> None:
        """One learning rate per input (nu values, each > 0), replacing
        ``options["learning_rate"]``."""
        check(lib.dmpc_mpc_set_learning_rates(self._handle, *pointer(vector(rates, "rates"))))

    def set_progress(self, callback: Optional[Callable[[float], bool]]) -> None:
        """``callback(fraction) -> bool`` after each gradient evaluation of a solve, with
        ``fraction`` = k / max_iterations (so ``round(fraction * max_iterations)`` is the
        iteration), or None to remove it. False, or an exception, cancels the solve with
        ``Status.ERROR_CANCELLED``."""
        if callback is None:
            self._progress = None
            check(lib.dmpc_mpc_set_progress(self._handle, DmpcProgressFn(), None))
            return

        def trampoline(fraction, _user_data):
            try:
                return 1 if callback(fraction) else 0
            except BaseException:  # an exception cancels; it cannot cross the C frames
                return 0

        self._progress = DmpcProgressFn(trampoline)
        check(lib.dmpc_mpc_set_progress(self._handle, self._progress, None))

    def set_plan(self, u_seq: ArrayLike) -> None:
        """Replaces the warm-start plan (horizon x nu), e.g. to seed the first solve."""
        check(lib.dmpc_mpc_set_plan(self._handle,
                                    *pointer(sequence(u_seq, "u_seq", self.dims.nu, "nu"))))

    def reset(self) -> None:
        """Forgets the warm start: the next solve starts from u_prev repeated."""
        check(lib.dmpc_mpc_reset(self._handle))

    def set_reference(self, term: int, values: ArrayLike) -> None:
        """Moves the set point of objective term ``term`` (its index in the objective's
        ``terms``): one value per listed output, or a (horizon, outputs) trajectory, in the
        plant's output units. The warm start is kept."""
        flat = np.ascontiguousarray(values, dtype=np.float64).reshape(-1)
        check(lib.dmpc_mpc_set_reference(self._handle, int(term), *pointer(flat)))

    def set_bound(self, term: int, values: ArrayLike) -> None:
        """Moves the bound of a soft or hard output-bound term (one value per listed output, in
        the plant's output units)."""
        check(lib.dmpc_mpc_set_bound(self._handle, int(term), *pointer(vector(values, "values"))))

    def set_term_weight(self, term: int, weight: float) -> None:
        """Changes the weight of objective term ``term`` (finite, >= 0)."""
        check(lib.dmpc_mpc_set_term_weight(self._handle, int(term), float(weight)))

    def set_excitation_prior(self, term: int, prior: Optional[ArrayLike]) -> None:
        """Sets the prior information F0 (ntheta x ntheta, symmetric positive semidefinite) of
        the excitation term ``term``: the term then scores log det(F0 + eps I + sum_k J_k^T R
        J_k), rewarding information in the directions F0 lacks. Typically
        ``Estimator.information(theta_hat)`` after each update (same output scale in both).
        ``None`` clears it. Saved by :meth:`save`."""
        if prior is None:
            check(lib.dmpc_mpc_set_excitation_prior(self._handle, int(term), None, 0))
            return
        p = self.dims.ntheta
        f = np.ascontiguousarray(prior, dtype=np.float64)
        if f.shape != (p, p):
            raise ValueError(f"prior must be {p} x {p} (ntheta x ntheta), got shape {f.shape}")
        check(lib.dmpc_mpc_set_excitation_prior(self._handle, int(term),
                                                *pointer(f.reshape(-1))))

    def set_linear_constraint_bounds(self, index: int, lower: float = -np.inf,
                                     upper: float = np.inf) -> None:
        """Moves the bounds of linear constraint ``index`` (its position in the objective's
        ``constraints``): ``lower <= a_y . y_k + a_u . u_k <= upper``, plant units. An infinite
        side (``-inf`` lower, ``inf`` upper) is absent; NaN or ``lower > upper`` raises and
        changes nothing. Saved by :meth:`save`."""
        check(lib.dmpc_mpc_set_linear_constraint_bounds(self._handle, int(index), float(lower),
                                                        float(upper)))

    def solve(self, x_hat: Optional[ArrayLike], theta_hat: ArrayLike,
              u_prev: ArrayLike) -> Tuple[np.ndarray, SolveInfo]:
        """One receding-horizon solve at the state estimate ``x_hat`` (nx values; None for a
        static plant) and parameter estimate ``theta_hat`` (ntheta) given the last applied
        input ``u_prev`` (nu): returns the input to apply now (nu values) and what the solve
        did. Hitting the iteration limit is not an error: see ``info.status``. An exception
        raised by a custom term or a constraint callback is the ``__cause__`` of the
        :class:`DiffmpcError`."""
        u_apply = np.empty(self.dims.nu)
        info = new_c_info()
        self._errors.clear()
        status = lib.dmpc_mpc_solve(
            self._handle, *pointer(optional_vector(x_hat, "x_hat")),
            *pointer(vector(theta_hat, "theta_hat")), *pointer(vector(u_prev, "u_prev")),
            *pointer(u_apply), byref(info))
        if status != Status.OK and self._errors:
            raise DiffmpcError(status, last_error_message()) from self._errors[0]
        check(status)
        return u_apply, SolveInfo.from_c(info)

    @property
    def plan(self) -> np.ndarray:
        """The plan of the last solve (horizon x nu, feasible). Before the first solve this is
        a call-order error."""
        out = np.empty((self.horizon, self.dims.nu))
        check(lib.dmpc_mpc_plan(self._handle, *pointer(out)))
        return out

    @property
    def predicted_outputs(self) -> np.ndarray:
        """The model's outputs over the horizon at the plan of the last solve (horizon x ny),
        from that solve's own rollout of it: the same bits as stepping the plant through the
        plan again, at no cost. Before the first solve, after ``set_plan``/``reset``/``restore``
        or a failed solve, or when the solver returned a plan it had not evaluated, this is a
        call-order error (:class:`DiffmpcError`)."""
        out = np.empty((self.horizon, self.dims.ny))
        check(lib.dmpc_mpc_predicted_outputs(self._handle, *pointer(out)))
        return out

    def plan_information(self, x_hat: Optional[ArrayLike], theta_hat: ArrayLike,
                         plan: ArrayLike) -> np.ndarray:
        """The information about theta that ``plan`` (horizon x nu) would carry, rolled out from
        ``x_hat`` (None for a static plant) at ``theta_hat``: eps I + sum_k J_k^T R J_k as the
        objective's first excitation term sees it (``dmpc_mpc_plan_information``; ntheta x
        ntheta). An objective without an excitation term raises :class:`DiffmpcError`."""
        p = self.dims.ntheta
        out = np.empty((p, p))
        u_seq = sequence(plan, "plan", self.dims.nu, "nu")
        check(lib.dmpc_mpc_plan_information(
            self._handle, *pointer(optional_vector(x_hat, "x_hat")),
            *pointer(vector(theta_hat, "theta_hat")), *pointer(u_seq), *pointer(out)))
        return out

    @property
    def loss_history(self) -> np.ndarray:
        """The loss at every iteration of the last solve (empty before the first)."""
        return history(lib.dmpc_mpc_loss_history, self._handle)

    def save(self) -> bytes:
        """The controller's run-time state (warm-start plan, bounds, learning rates, the
        objective's current references, bounds and weights, loss history) as a versioned,
        checksummed blob."""
        return _snapshot.save(lib.dmpc_mpc_save, self._handle)

    def restore(self, blob: bytes) -> None:
        """Restores a blob from :meth:`save` of a controller created from the same plant
        config, objective and options: the next solve continues bit for bit. A truncated,
        corrupted or foreign blob raises :class:`DiffmpcError` and changes nothing."""
        _snapshot.restore(lib.dmpc_mpc_restore, self._handle, blob)

    def __reduce__(self):
        spec, text, options, custom = self._recreate
        if custom:
            raise TypeError("an Mpc with custom terms cannot be pickled (its terms are "
                            "callbacks); use save() and restore() into an Mpc you create")
        return (_rebuild, (_snapshot.require_spec(spec, "this Mpc"), text, options, self.save()))


def _rebuild(spec, text, options, blob) -> Mpc:
    plant = _snapshot.make_plant(spec)
    mpc = Mpc(plant, None if text is None else text.decode(), options)
    mpc.restore(blob)
    plant.close()
    return mpc
