"""Call statuses, solve statuses, the error every failing call raises, and what a solve did."""

from __future__ import annotations

import ctypes
from dataclasses import dataclass
from enum import IntEnum

from ._library import DmpcSolveInfo, lib


class Status(IntEnum):
    """``DmpcStatus``: what a fallible ``dmpc_*`` call returns. ``OK`` is 0; every other value
    names one class of failure, and :func:`last_error_message` says what exactly went wrong."""

    #: The call succeeded.
    OK = 0
    #: A required pointer was NULL (a handle, an out-pointer, a string, or an array whose
    #: length is non-zero).
    ERROR_NULL_POINTER = 1
    #: A value is out of its range or contradicts another (inverted bounds, horizon 0, unknown
    #: enum value, wrong ``struct_size``, a call made in the wrong order).
    ERROR_INVALID_ARGUMENT = 2
    #: An array's length (or shape) does not match the plant's dimensions.
    ERROR_LENGTH_MISMATCH = 3
    #: NaN or infinity where a finite number is required.
    ERROR_NON_FINITE = 4
    #: A JSON config or objective is malformed, has an unknown key, a wrong type or an
    #: impossible value.
    ERROR_CONFIG = 5
    #: The computation failed: blow-up, stability limit, divergence, singular system, or a
    #: user callback reported failure.
    ERROR_NUMERICAL = 6
    #: The plant or build does not provide this operation.
    ERROR_UNSUPPORTED = 7
    #: A progress callback asked to stop.
    ERROR_CANCELLED = 8
    #: The library panicked (a bug in diffmpc). The handle used by the call is poisoned.
    ERROR_PANIC = 9
    #: The handle was poisoned by an earlier panic; free it and create a new one.
    ERROR_POISONED = 10
    #: A buffer sized by the caller's numbers could not be allocated, or its size overflows.
    ERROR_OUT_OF_MEMORY = 11
    #: A user callback (a plant made of callbacks) reported failure; the message names the
    #: callback, the step and what the callback said.
    ERROR_CALLBACK = 12

    @property
    def c_name(self) -> str:
        """The header's name of this status, e.g. ``"DMPC_ERROR_CONFIG"``."""
        return "DMPC_" + self.name


class SolveStatus(IntEnum):
    """``DmpcSolveStatus``: how a solve ended. Separate from the call status: a solve that hits
    its iteration limit still succeeds and returns its best iterate."""

    #: The stopping test was met (projected-gradient norm or step below tolerance).
    CONVERGED = 0
    #: The iteration limit was reached first; the best iterate is returned.
    MAX_ITERATIONS = 1
    #: The loss or a gradient became NaN/Inf, or the model refused an iterate (a numerical
    #: failure, e.g. a simulator's stability limit); the last finite iterate is returned.
    NON_FINITE = 2
    #: The line search could not decrease the loss any further.
    STALLED = 3
    #: The solve's ``time_limit_s`` ran out; the best feasible iterate is returned.
    TIME_LIMIT = 4

    @property
    def c_name(self) -> str:
        """The header's name, e.g. ``"DMPC_SOLVE_CONVERGED"``."""
        return "DMPC_SOLVE_" + self.name


class DiffmpcError(Exception):
    """A failed library call: ``status`` is the :class:`Status` and ``message`` the library's
    message (which names the offending argument or key)."""

    def __init__(self, status: int, message: str):
        try:
            self.status: Status | int = Status(status)
            name = self.status.c_name
        except ValueError:  # a newer library's code: keep the number
            self.status = status
            name = "DMPC_UNKNOWN_STATUS"
        self.status_name = name
        self.message = message
        super().__init__(f"{name}: {message}")


def last_error_message() -> str:
    """The calling thread's last error message ('' after a successful call)."""
    n = lib.dmpc_last_error_message(None, 0)
    buf = ctypes.create_string_buffer(n + 1)
    lib.dmpc_last_error_message(buf, n + 1)
    return buf.value.decode("utf-8", errors="replace")


def check(status: int) -> None:
    """Raises :class:`DiffmpcError` with the library's message unless ``status`` is OK."""
    if status != Status.OK:
        raise DiffmpcError(status, last_error_message())


@dataclass(frozen=True)
class SolveInfo:
    """``DmpcSolveInfo``: what an MPC solve or an estimate did."""

    #: How the solve ended.
    status: SolveStatus
    #: Iterations performed.
    iterations: int
    #: Forward rollouts (loss evaluations) performed.
    loss_evaluations: int
    #: Reverse sweeps (gradients) performed.
    gradient_evaluations: int
    #: Loss of the returned iterate.
    final_loss: float
    #: Norm of the projected gradient (or step) at the returned iterate.
    optimality: float
    #: Wall-clock time of the solve in seconds.
    solve_time_s: float
    #: The largest constraint violation max(0, max g) left at the returned plan (hard output
    #: bounds, linear ``constraints``, constraint callbacks); 0 without constraints.
    max_constraint_violation: float = 0.0

    @classmethod
    def from_c(cls, info: DmpcSolveInfo) -> "SolveInfo":
        return cls(status=SolveStatus(info.status), iterations=info.iterations,
                   loss_evaluations=info.loss_evaluations,
                   gradient_evaluations=info.gradient_evaluations,
                   final_loss=info.final_loss, optimality=info.optimality,
                   solve_time_s=info.solve_time_s,
                   max_constraint_violation=info.max_constraint_violation)


def new_c_info() -> DmpcSolveInfo:
    """A ``DmpcSolveInfo`` with ``struct_size`` set, to pass to a solve."""
    info = DmpcSolveInfo()
    info.struct_size = ctypes.sizeof(DmpcSolveInfo)
    return info
