//! Call status codes and the one place where [`crate::Error`] variants become C codes.
//!
//! A *call status* says whether a call did what it was asked; how an optimisation ended
//! (converged, out of iterations) is a *solve status* and lives in [`DmpcSolveInfo`], as in OSQP.

use std::ffi::c_char;

use crate::control::{SolveInfo, SolveStatus};
use crate::error::Error;

/// What a fallible `dmpc_*` call returns. `DMPC_OK` is 0; every other value names one class of
/// failure, and `dmpc_last_error_message` says what exactly went wrong.
#[allow(non_camel_case_types)]
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DmpcStatus {
    /// The call succeeded.
    DMPC_OK = 0,
    /// A required pointer was NULL (a handle, an out-pointer, a string, or an array whose
    /// length is non-zero).
    DMPC_ERROR_NULL_POINTER = 1,
    /// A value is out of its range or contradicts another (inverted bounds, horizon 0, unknown
    /// enum value, wrong `struct_size`, a call made in the wrong order).
    DMPC_ERROR_INVALID_ARGUMENT = 2,
    /// An array's length does not match the plant's dimensions.
    DMPC_ERROR_LENGTH_MISMATCH = 3,
    /// NaN or infinity where a finite number is required.
    DMPC_ERROR_NON_FINITE = 4,
    /// A JSON config or objective is malformed, has an unknown key, a wrong type or an
    /// impossible value.
    DMPC_ERROR_CONFIG = 5,
    /// The computation failed: blow-up, stability limit, divergence, singular system, or a
    /// user callback reported failure.
    DMPC_ERROR_NUMERICAL = 6,
    /// The plant or build does not provide this operation.
    DMPC_ERROR_UNSUPPORTED = 7,
    /// A progress callback asked to stop.
    DMPC_ERROR_CANCELLED = 8,
    /// The library panicked (a bug in diffmpc). The handle used by the call is poisoned.
    DMPC_ERROR_PANIC = 9,
    /// The handle was poisoned by an earlier panic; free it and create a new one.
    DMPC_ERROR_POISONED = 10,
    /// A buffer sized by the caller's numbers (a horizon, a grid, a sequence length) could not be
    /// allocated, or its size overflows. Nothing was changed; smaller sizes may succeed.
    DMPC_ERROR_OUT_OF_MEMORY = 11,
    /// A user callback (a callback plant's `step`, `step_vjp`, `step_jvp`) returned non-zero;
    /// the message names the callback and the step and carries the text the callback passed to
    /// `dmpc_callback_error`.
    DMPC_ERROR_CALLBACK = 12,
}

impl DmpcStatus {
    /// Every status, in code order (for `dmpc_status_string` and the bindings' tests).
    pub const ALL: [DmpcStatus; 13] = [
        DmpcStatus::DMPC_OK,
        DmpcStatus::DMPC_ERROR_NULL_POINTER,
        DmpcStatus::DMPC_ERROR_INVALID_ARGUMENT,
        DmpcStatus::DMPC_ERROR_LENGTH_MISMATCH,
        DmpcStatus::DMPC_ERROR_NON_FINITE,
        DmpcStatus::DMPC_ERROR_CONFIG,
        DmpcStatus::DMPC_ERROR_NUMERICAL,
        DmpcStatus::DMPC_ERROR_UNSUPPORTED,
        DmpcStatus::DMPC_ERROR_CANCELLED,
        DmpcStatus::DMPC_ERROR_PANIC,
        DmpcStatus::DMPC_ERROR_POISONED,
        DmpcStatus::DMPC_ERROR_OUT_OF_MEMORY,
        DmpcStatus::DMPC_ERROR_CALLBACK,
    ];

    /// The static, NUL-terminated name of the code (`"DMPC_ERROR_CONFIG"`).
    pub fn name(self) -> &'static str {
        match self {
            DmpcStatus::DMPC_OK => "DMPC_OK\0",
            DmpcStatus::DMPC_ERROR_NULL_POINTER => "DMPC_ERROR_NULL_POINTER\0",
            DmpcStatus::DMPC_ERROR_INVALID_ARGUMENT => "DMPC_ERROR_INVALID_ARGUMENT\0",
            DmpcStatus::DMPC_ERROR_LENGTH_MISMATCH => "DMPC_ERROR_LENGTH_MISMATCH\0",
            DmpcStatus::DMPC_ERROR_NON_FINITE => "DMPC_ERROR_NON_FINITE\0",
            DmpcStatus::DMPC_ERROR_CONFIG => "DMPC_ERROR_CONFIG\0",
            DmpcStatus::DMPC_ERROR_NUMERICAL => "DMPC_ERROR_NUMERICAL\0",
            DmpcStatus::DMPC_ERROR_UNSUPPORTED => "DMPC_ERROR_UNSUPPORTED\0",
            DmpcStatus::DMPC_ERROR_CANCELLED => "DMPC_ERROR_CANCELLED\0",
            DmpcStatus::DMPC_ERROR_PANIC => "DMPC_ERROR_PANIC\0",
            DmpcStatus::DMPC_ERROR_POISONED => "DMPC_ERROR_POISONED\0",
            DmpcStatus::DMPC_ERROR_OUT_OF_MEMORY => "DMPC_ERROR_OUT_OF_MEMORY\0",
            DmpcStatus::DMPC_ERROR_CALLBACK => "DMPC_ERROR_CALLBACK\0",
        }
    }
}

/// The one mapping from the crate's error variants to C codes.
impl From<&Error> for DmpcStatus {
    fn from(error: &Error) -> DmpcStatus {
        match error {
            Error::InvalidArgument(_) => DmpcStatus::DMPC_ERROR_INVALID_ARGUMENT,
            Error::LengthMismatch(_) => DmpcStatus::DMPC_ERROR_LENGTH_MISMATCH,
            Error::NonFinite(_) => DmpcStatus::DMPC_ERROR_NON_FINITE,
            Error::Config(_) => DmpcStatus::DMPC_ERROR_CONFIG,
            Error::Numerical(_) => DmpcStatus::DMPC_ERROR_NUMERICAL,
            Error::Unsupported(_) => DmpcStatus::DMPC_ERROR_UNSUPPORTED,
            Error::Cancelled(_) => DmpcStatus::DMPC_ERROR_CANCELLED,
            Error::OutOfMemory(_) => DmpcStatus::DMPC_ERROR_OUT_OF_MEMORY,
            Error::Callback(_) => DmpcStatus::DMPC_ERROR_CALLBACK,
        }
    }
}

/// The static name of a status code, e.g. `"DMPC_ERROR_CONFIG"`; `"DMPC_UNKNOWN_STATUS"` for a
/// value that is not a `DmpcStatus`. Never NULL; the string must not be freed. Thread-safe.
///
/// Declared in the header with a `DmpcStatus` parameter (cbindgen.toml's trailer); taking a plain
/// int here keeps an out-of-range value from C well defined.
#[no_mangle]
pub extern "C" fn dmpc_status_string(status: i32) -> *const c_char {
    let name = DmpcStatus::ALL
        .iter()
        .find(|s| **s as i32 == status)
        .map_or("DMPC_UNKNOWN_STATUS\0", |s| s.name());
    name.as_ptr().cast()
}

/// How a solve ended. Separate from the call status: a solve that hits its iteration limit
/// still succeeds (`DMPC_OK`) and returns its best iterate.
#[allow(non_camel_case_types)]
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DmpcSolveStatus {
    /// The stopping test was met (projected-gradient norm or step below tolerance).
    DMPC_SOLVE_CONVERGED = 0,
    /// The iteration limit was reached first; the best iterate is returned.
    DMPC_SOLVE_MAX_ITERATIONS = 1,
    /// The loss or a gradient became NaN/Inf, or the model refused an iterate (a numerical
    /// failure, e.g. a simulator's stability limit); the last finite iterate is returned.
    DMPC_SOLVE_NON_FINITE = 2,
    /// The line search could not decrease the loss any further.
    DMPC_SOLVE_STALLED = 3,
    /// The options' `time_limit_s` ran out; the best feasible iterate found so far is returned.
    DMPC_SOLVE_TIME_LIMIT = 4,
}

/// What a solve did. The caller sets `struct_size = sizeof(DmpcSolveInfo)` before passing it;
/// the library fills every other field its layout has on success (keeping `struct_size`) and
/// leaves it untouched on failure.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DmpcSolveInfo {
    /// `sizeof(DmpcSolveInfo)`, set by the caller.
    pub struct_size: usize,
    /// How the solve ended (a `DmpcSolveStatus`); every status but an error still returns a
    /// usable, finite iterate.
    pub status: DmpcSolveStatus,
    /// Iterations of the solver performed (for hard output constraints: summed over the
    /// augmented-Lagrangian outer iterations).
    pub iterations: usize,
    /// Forward rollouts (loss evaluations) performed.
    pub loss_evaluations: usize,
    /// Reverse sweeps (gradients) performed.
    pub gradient_evaluations: usize,
    /// Loss of the returned iterate (the objective of SPEC §1 in its scaled units; for the
    /// estimator, the window's weighted least-squares cost).
    pub final_loss: f64,
    /// Norm (∞) of the projected gradient, or of the last step, at the returned iterate; NaN
    /// when the solve ended with `DMPC_SOLVE_NON_FINITE` before one was computed.
    pub optimality: f64,
    /// Wall-clock time of the solve in seconds.
    pub solve_time_s: f64,
    /// The largest constraint violation max(0, max g) left at the returned plan, over the
    /// controller's constraints (hard output bounds in scaled output units, linear constraints
    /// in the units of their `upper`/`lower`, constraint callbacks in theirs); 0 without
    /// constraints and for the estimators. Added in layout v2: a caller built against the v1
    /// header (`struct_size` = the offset of this field) gets every other field, and this one is
    /// not written.
    pub max_constraint_violation: f64,
}

/// `sizeof(DmpcSolveInfo)` of each released layout, oldest first: v1 ends at `solve_time_s`, v2
/// (this header) adds `max_constraint_violation`.
pub(crate) const SOLVE_INFO_LAYOUTS: [usize; 2] = [
    std::mem::offset_of!(DmpcSolveInfo, max_constraint_violation),
    std::mem::size_of::<DmpcSolveInfo>(),
];

impl From<&SolveInfo> for DmpcSolveInfo {
    fn from(info: &SolveInfo) -> DmpcSolveInfo {
        DmpcSolveInfo {
            struct_size: std::mem::size_of::<DmpcSolveInfo>(),
            status: match info.status {
                SolveStatus::Converged => DmpcSolveStatus::DMPC_SOLVE_CONVERGED,
                SolveStatus::MaxIterations => DmpcSolveStatus::DMPC_SOLVE_MAX_ITERATIONS,
                SolveStatus::NonFinite => DmpcSolveStatus::DMPC_SOLVE_NON_FINITE,
                SolveStatus::Stalled => DmpcSolveStatus::DMPC_SOLVE_STALLED,
                SolveStatus::TimeLimit => DmpcSolveStatus::DMPC_SOLVE_TIME_LIMIT,
            },
            iterations: info.iterations,
            loss_evaluations: info.loss_evaluations,
            gradient_evaluations: info.gradient_evaluations,
            final_loss: info.final_loss,
            optimality: info.optimality,
            solve_time_s: info.solve_time_s,
            max_constraint_violation: info.max_constraint_violation,
        }
    }
}
