//! `DmpcMpc`: the receding-horizon controller (paper eqs. 5–6), its options struct and the
//! custom objective term callback.

use std::ffi::{c_char, c_int, c_void};

use crate::control::mpc::{Mpc, MpcOptions, MpcSolver};
use crate::control::objective::{ConstraintFunction, CustomTerm, Objective};
use crate::control::SolveInfo;
use crate::core::checkpoint::MemoryBudget;
use crate::error::{check_finite, Error, Result};
use crate::ffi::boundary::{
    call, call_create, call_void, give, handle_ref, in_callback, input, optional_input, out_handle,
    read_versioned, require_finite, string, take, time_limit, write_blob, write_out, Failure,
    FfiResult, Handle, Output,
};
use crate::ffi::plant::{progress_from_c, DmpcPlant, DmpcProgressFn};
use crate::ffi::status::{DmpcSolveInfo, DmpcStatus, SOLVE_INFO_LAYOUTS};

/// The MPC solvers (values of `DmpcMpcOptions.solver`).
#[allow(non_camel_case_types)]
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DmpcMpcSolver {
    /// Adam on a free plan, the objective evaluated on its projection (the paper).
    DMPC_MPC_PROJECTED_ADAM = 0,
    /// Projected Adam steps with Armijo backtracking (the paper's fluid variant).
    DMPC_MPC_ADAM_BACKTRACKING = 1,
    /// SQP with a damped-BFGS model over the exact box ∩ rate polytope; feasible iterates.
    DMPC_MPC_PROJECTED_QUASI_NEWTON = 2,
}

/// Controller settings: fill with `dmpc_mpc_options_default`, then change what you need.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DmpcMpcOptions {
    /// `sizeof(DmpcMpcOptions)`; set by `dmpc_mpc_options_default`.
    pub struct_size: usize,
    /// N, the number of planned stages (1 ≤ N ≤ 10^6; buffers of N·nu and N·ny doubles are
    /// allocated, `DMPC_ERROR_OUT_OF_MEMORY` if they cannot be).
    pub horizon: usize,
    /// A `DmpcMpcSolver` value.
    pub solver: u32,
    /// Iterations per solve (≥ 1).
    pub max_iterations: usize,
    /// Adam's step size in input units, for every input (see `dmpc_mpc_set_learning_rates`);
    /// for the quasi-Newton solver, the size of the first (gradient) step.
    pub learning_rate: f64,
    /// Adam's first-moment decay, in [0, 1).
    pub beta1: f64,
    /// Adam's second-moment decay, in [0, 1).
    pub beta2: f64,
    /// Adam's denominator guard (> 0).
    pub epsilon: f64,
    /// Stop when the step is below this, relative to 1 + ‖u‖∞ (≥ 0).
    pub tolerance: f64,
    /// Armijo's sufficient-decrease constant, in (0, 1).
    pub armijo_c: f64,
    /// Step shrink factor of the backtracking line search, in (0, 1).
    pub backtrack_factor: f64,
    /// Backtracking steps allowed per iteration.
    pub max_backtracks: usize,
    /// Non-zero: start each solve from the previous plan shifted by one (the paper); zero: from
    /// u_prev repeated.
    pub warm_start: u32,
    /// States a dynamic plant's gradient may keep at once: 0 = automatic (≈ 2√N), `SIZE_MAX` =
    /// all, otherwise at most this many (≥ 3).
    pub checkpoint_states: usize,
    /// Hard output constraints (`hard_upper`/`hard_lower` objective terms): the largest violation
    /// accepted, in the objective's scaled output units (default 1e-6).
    pub constraint_tolerance: f64,
    /// Augmented-Lagrangian outer iterations for hard output constraints (default 20).
    pub max_outer_iterations: usize,
    /// First augmented-Lagrangian penalty ρ (default 10; grows tenfold while the violation does
    /// not shrink fourfold, up to 1e6 times this).
    pub penalty: f64,
    /// Wall-clock limit of one solve in seconds (≥ 0; 0 or INFINITY = no limit, the default).
    /// When it runs out the solve returns its best feasible plan with
    /// `DMPC_SOLVE_TIME_LIMIT`. Added in layout v2 (a v1 caller gets no limit).
    pub time_limit_s: f64,
    /// Non-zero (the Adam solvers, with `warm_start`): carry Adam's moments from one solve into
    /// the next, shifted with the plan, so the controller continues one Adam run across cycles
    /// instead of restarting it (the paper restarts; a restarted Adam's first step is ±rate in
    /// every input, which makes the plan jump when a small gradient component changes sign).
    /// Saved and restored with the controller. Added in layout v3 (a v1/v2 caller gets 0).
    pub warm_start_moments: u32,
}

/// `sizeof(DmpcMpcOptions)` of each released layout, oldest first: v1 ends at `penalty`, v2
/// adds `time_limit_s`, v3 (this header) `warm_start_moments`.
const MPC_OPTIONS_LAYOUTS: [usize; 3] = [
    std::mem::offset_of!(DmpcMpcOptions, time_limit_s),
    std::mem::offset_of!(DmpcMpcOptions, warm_start_moments),
    std::mem::size_of::<DmpcMpcOptions>(),
];

fn solver_code(solver: MpcSolver) -> u32 {
    (match solver {
        MpcSolver::ProjectedAdam => DmpcMpcSolver::DMPC_MPC_PROJECTED_ADAM,
        MpcSolver::AdamBacktracking => DmpcMpcSolver::DMPC_MPC_ADAM_BACKTRACKING,
        MpcSolver::ProjectedQuasiNewton => DmpcMpcSolver::DMPC_MPC_PROJECTED_QUASI_NEWTON,
    }) as u32
}

fn solver_from_code(code: u32) -> FfiResult<MpcSolver> {
    match code {
        0 => Ok(MpcSolver::ProjectedAdam),
        1 => Ok(MpcSolver::AdamBacktracking),
        2 => Ok(MpcSolver::ProjectedQuasiNewton),
        other => Err(Failure::invalid(format!(
            "options.solver = {other} is not a DmpcMpcSolver (0, 1 or 2)"
        ))),
    }
}

pub(crate) fn budget_code(budget: MemoryBudget) -> usize {
    match budget {
        MemoryBudget::Auto => 0,
        MemoryBudget::StoreAll => usize::MAX,
        MemoryBudget::States(k) => k,
    }
}

pub(crate) fn budget_from_code(code: usize) -> MemoryBudget {
    match code {
        0 => MemoryBudget::Auto,
        usize::MAX => MemoryBudget::StoreAll,
        k => MemoryBudget::States(k),
    }
}

impl From<&MpcOptions> for DmpcMpcOptions {
    fn from(o: &MpcOptions) -> DmpcMpcOptions {
        DmpcMpcOptions {
            struct_size: std::mem::size_of::<DmpcMpcOptions>(),
            horizon: o.horizon,
            solver: solver_code(o.solver),
            max_iterations: o.max_iterations,
            learning_rate: o.learning_rate,
            beta1: o.beta1,
            beta2: o.beta2,
            epsilon: o.epsilon,
            tolerance: o.tolerance,
            armijo_c: o.armijo_c,
            backtrack_factor: o.backtrack_factor,
            max_backtracks: o.max_backtracks,
            warm_start: o.warm_start as u32,
            checkpoint_states: budget_code(o.memory_budget),
            constraint_tolerance: o.constraint_tolerance,
            max_outer_iterations: o.max_outer_iterations,
            penalty: o.penalty,
            time_limit_s: o.time_limit_s.unwrap_or(0.0),
            warm_start_moments: o.warm_start_moments as u32,
        }
    }
}

impl DmpcMpcOptions {
    fn to_rust(self) -> FfiResult<MpcOptions> {
        Ok(MpcOptions {
            horizon: self.horizon,
            solver: solver_from_code(self.solver)?,
            max_iterations: self.max_iterations,
            learning_rate: self.learning_rate,
            beta1: self.beta1,
            beta2: self.beta2,
            epsilon: self.epsilon,
            tolerance: self.tolerance,
            armijo_c: self.armijo_c,
            backtrack_factor: self.backtrack_factor,
            max_backtracks: self.max_backtracks,
            warm_start: self.warm_start != 0,
            memory_budget: budget_from_code(self.checkpoint_states),
            constraint_tolerance: self.constraint_tolerance,
            max_outer_iterations: self.max_outer_iterations,
            penalty: self.penalty,
            time_limit_s: time_limit("options.time_limit_s", self.time_limit_s)?,
            warm_start_moments: self.warm_start_moments != 0,
        })
    }
}

/// A custom objective term J_c(y, u), evaluated on the whole plan at once. With H = `horizon`
/// and the plant's dimensions ny_p, nu_p:
///
/// - `y` (in): the scaled outputs of the whole horizon, row-major H × ny_p; `ny` is the TOTAL
///   length H · ny_p (not the plant's ny).
/// - `u` (in): the plan, row-major H × nu_p, in the plant's input units; `nu` is the TOTAL
///   length H · nu_p.
/// - `horizon` (in): H, so that ny_p = `ny / horizon` and nu_p = `nu / horizon`.
/// - `y_bar` (out, `ny` values, zeroed on entry): ∂J_c/∂y.
/// - `u_bar` (out, `nu` values, zeroed on entry): ∂J_c/∂u (direct dependence only).
/// - `loss` (out): J_c, finite. The library multiplies the loss and gradients by the weight.
///
/// Return 0 on success; any other value fails the solve with `DMPC_ERROR_NUMERICAL`. Called on
/// the thread running `dmpc_mpc_solve`; from inside it, a call on a busy handle (this
/// controller included) fails with `DMPC_ERROR_INVALID_ARGUMENT` instead of deadlocking.
pub type DmpcCustomTermFn = Option<
    unsafe extern "C" fn(
        y: *const f64,
        ny: usize,
        u: *const f64,
        nu: usize,
        horizon: usize,
        y_bar: *mut f64,
        u_bar: *mut f64,
        loss: *mut f64,
        user_data: *mut c_void,
    ) -> c_int,
>;

/// One custom objective term for `dmpc_mpc_create_with_terms`.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct DmpcCustomTerm {
    /// The callback (non-NULL).
    pub evaluate: DmpcCustomTermFn,
    /// Passed back to `evaluate` unchanged; must stay valid while the controller lives.
    pub user_data: *mut c_void,
    /// The term's weight (finite, ≥ 0).
    pub weight: f64,
}

struct CTerm {
    index: usize,
    evaluate: unsafe extern "C" fn(
        *const f64,
        usize,
        *const f64,
        usize,
        usize,
        *mut f64,
        *mut f64,
        *mut f64,
        *mut c_void,
    ) -> c_int,
    user_data: *mut c_void,
}

// SAFETY: the header requires the callback and its user data to be usable from the thread that
// runs the controller; the library calls it from one thread at a time.
unsafe impl Send for CTerm {}

impl CustomTerm for CTerm {
    fn evaluate(
        &mut self,
        y: &[f64],
        u: &[f64],
        horizon: usize,
        y_bar: &mut [f64],
        u_bar: &mut [f64],
    ) -> Result<f64> {
        let mut loss = f64::NAN;
        // SAFETY: the slices are valid for their lengths; the callback's validity is the caller's
        // promise at registration.
        let rc = in_callback(|| unsafe {
            (self.evaluate)(
                y.as_ptr(),
                y.len(),
                u.as_ptr(),
                u.len(),
                horizon,
                y_bar.as_mut_ptr(),
                u_bar.as_mut_ptr(),
                &mut loss,
                self.user_data,
            )
        });
        let what = format!("custom term {}", self.index);
        if rc != 0 {
            return Err(Error::Numerical(format!("{what}: callback returned {rc}")));
        }
        if !loss.is_finite() {
            return Err(Error::NonFinite(format!(
                "{what}: callback's loss is {loss}"
            )));
        }
        check_finite(&format!("{what}: y_bar"), y_bar)?;
        check_finite(&format!("{what}: u_bar"), u_bar)?;
        Ok(loss)
    }
}

/// The value of a constraint callback g(Y, U) ≤ 0 over the whole horizon (paper eq. 5e), with
/// H = `horizon` and the plant's dimensions ny_p, nu_p:
///
/// - `y` (in): the plant's outputs of the whole horizon, row-major H × ny_p, in the plant's own
///   units (NOT multiplied by the objective's `output_scale`, unlike a custom term's); `ny` is
///   the TOTAL length H · ny_p.
/// - `u` (in): the plan, row-major H × nu_p; `nu` is the TOTAL length H · nu_p.
/// - `horizon` (in): H.
/// - `g` (out, `m` values): the constraint values, ≤ 0 where satisfied; every one must be
///   written and finite (`DMPC_ERROR_NON_FINITE` otherwise, naming the entry).
///
/// Return 0 on success; any other value fails the solve with `DMPC_ERROR_CALLBACK` (the message
/// set with `dmpc_callback_error`, if any, is part of it). Called on the thread running
/// `dmpc_mpc_solve`, never concurrently for one controller; from inside it, a call on a busy
/// handle (this controller included) fails with `DMPC_ERROR_INVALID_ARGUMENT` instead of
/// deadlocking.
pub type DmpcConstraintFn = Option<
    unsafe extern "C" fn(
        y: *const f64,
        ny: usize,
        u: *const f64,
        nu: usize,
        horizon: usize,
        g: *mut f64,
        m: usize,
        user_data: *mut c_void,
    ) -> c_int,
>;

/// The reverse-mode rule of a constraint callback: given `lambda` (in, `m` values), writes
/// `y_bar` = ∂(λ·g)/∂Y (out, `ny` values, zeroed on entry) and `u_bar` = ∂(λ·g)/∂U (out, `nu`
/// values, zeroed on entry) at (Y, U); the other arguments as in `DmpcConstraintFn`. Same
/// return and threading rules; non-finite cotangents are `DMPC_ERROR_NON_FINITE`.
pub type DmpcConstraintVjpFn = Option<
    unsafe extern "C" fn(
        y: *const f64,
        ny: usize,
        u: *const f64,
        nu: usize,
        horizon: usize,
        lambda: *const f64,
        m: usize,
        y_bar: *mut f64,
        u_bar: *mut f64,
        user_data: *mut c_void,
    ) -> c_int,
>;

type ConstraintValue = unsafe extern "C" fn(
    *const f64,
    usize,
    *const f64,
    usize,
    usize,
    *mut f64,
    usize,
    *mut c_void,
) -> c_int;
type ConstraintVjp = unsafe extern "C" fn(
    *const f64,
    usize,
    *const f64,
    usize,
    usize,
    *const f64,
    usize,
    *mut f64,
    *mut f64,
    *mut c_void,
) -> c_int;

struct CConstraint {
    value: ConstraintValue,
    vjp: ConstraintVjp,
    m: usize,
    user_data: *mut c_void,
}

// SAFETY: the header requires the callbacks and their user data to be usable from the thread
// that runs the controller; the library calls them from one thread at a time.
unsafe impl Send for CConstraint {}

/// A non-zero return as `Error::Callback`, with the message the callback left, if any.
fn callback_failure(what: &str, rc: c_int) -> Error {
    let message =
        crate::user_plant::take_callback_message().map_or_else(String::new, |m| format!(": {m}"));
    Error::Callback(format!("{what} returned {rc}{message}"))
}

impl ConstraintFunction for CConstraint {
    fn count(&self) -> usize {
        self.m
    }

    fn value(&mut self, y: &[f64], u: &[f64], horizon: usize, g: &mut [f64]) -> Result<()> {
        crate::user_plant::clear_callback_message();
        // SAFETY: the slices are valid for their lengths (g has m values); the callback's
        // validity is the caller's promise at registration.
        let rc = in_callback(|| unsafe {
            (self.value)(
                y.as_ptr(),
                y.len(),
                u.as_ptr(),
                u.len(),
                horizon,
                g.as_mut_ptr(),
                g.len(),
                self.user_data,
            )
        });
        if rc != 0 {
            return Err(callback_failure("value callback", rc));
        }
        Ok(())
    }

    fn vjp(
        &mut self,
        y: &[f64],
        u: &[f64],
        horizon: usize,
        lambda: &[f64],
        y_bar: &mut [f64],
        u_bar: &mut [f64],
    ) -> Result<()> {
        crate::user_plant::clear_callback_message();
        // SAFETY: as in `value`.
        let rc = in_callback(|| unsafe {
            (self.vjp)(
                y.as_ptr(),
                y.len(),
                u.as_ptr(),
                u.len(),
                horizon,
                lambda.as_ptr(),
                lambda.len(),
                y_bar.as_mut_ptr(),
                u_bar.as_mut_ptr(),
                self.user_data,
            )
        });
        if rc != 0 {
            return Err(callback_failure("VJP callback", rc));
        }
        Ok(())
    }
}

pub(crate) struct MpcState {
    mpc: Mpc,
    /// Whether a solve has produced a plan yet (`dmpc_mpc_plan` before that is a call-order error).
    solved: bool,
}

/// Opaque controller handle; owns its own copy of the plant, so it outlives the plant it was
/// created from. A `const DmpcMpc *` may be used from several threads at once (serialised); a
/// `DmpcMpc *` argument needs exclusive access.
pub struct DmpcMpc {
    handle: Handle<MpcState>,
}

/// Fills `*options` with the defaults (the paper's accelerator experiment: horizon 5, projected
/// Adam, 50 iterations, learning rate 1e-2) and sets `struct_size`.
///
/// # Safety
/// `options` must be NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn dmpc_mpc_options_default(options: *mut DmpcMpcOptions) -> DmpcStatus {
    call("dmpc_mpc_options_default", || unsafe {
        write_out(
            "options",
            options,
            DmpcMpcOptions::from(&MpcOptions::default()),
        )
    })
}

/// Reads any released layout of the options and converts; NULL means the defaults.
///
/// # Safety
/// `options` must be NULL or point to a `DmpcMpcOptions` of at least `struct_size` bytes.
unsafe fn read_options(options: *const DmpcMpcOptions) -> FfiResult<MpcOptions> {
    if options.is_null() {
        return Ok(MpcOptions::default());
    }
    // SAFETY: forwarded from the caller.
    unsafe {
        read_versioned(
            "options",
            options,
            &MPC_OPTIONS_LAYOUTS,
            DmpcMpcOptions::from(&MpcOptions::default()),
            "dmpc_mpc_options_default",
        )
    }?
    .to_rust()
}

/// Creates a controller for plant `p` (copied) with `options` (NULL = defaults) and the
/// objective `objective_json` (SPEC §2: `{"terms": [...], "output_scale": ...}`). On success
/// `*out` owns the controller (free with `dmpc_mpc_free`); on failure `*out` is NULL.
///
/// # Safety
/// `p` NULL or a live plant; `options` NULL or a filled `DmpcMpcOptions`; `objective_json` NULL or
/// a NUL-terminated string; `out` NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn dmpc_mpc_create(
    p: *const DmpcPlant,
    options: *const DmpcMpcOptions,
    objective_json: *const c_char,
    out: *mut *mut DmpcMpc,
) -> DmpcStatus {
    call_create("dmpc_mpc_create", || unsafe {
        create(p, options, objective_json, &[], out)
    })
}

/// As `dmpc_mpc_create`, adding `nterms` custom terms (`terms` may be `(NULL, 0)`) to the
/// objective after those of `objective_json`. With at least one custom term, `objective_json`
/// may be NULL: the objective is then the custom terms alone (no output scaling).
///
/// # Safety
/// As `dmpc_mpc_create`; `terms` NULL or `nterms` readable `DmpcCustomTerm`.
#[no_mangle]
pub unsafe extern "C" fn dmpc_mpc_create_with_terms(
    p: *const DmpcPlant,
    options: *const DmpcMpcOptions,
    objective_json: *const c_char,
    terms: *const DmpcCustomTerm,
    nterms: usize,
    out: *mut *mut DmpcMpc,
) -> DmpcStatus {
    call_create("dmpc_mpc_create_with_terms", || unsafe {
        let terms = input("terms", terms, nterms)?;
        create(p, options, objective_json, terms, out)
    })
}

unsafe fn create(
    p: *const DmpcPlant,
    options: *const DmpcMpcOptions,
    objective_json: *const c_char,
    terms: &[DmpcCustomTerm],
    out: *mut *mut DmpcMpc,
) -> FfiResult<()> {
    // SAFETY: forwarded from the entry points' contracts.
    unsafe {
        let out = out_handle(out, "out")?;
        let plant = handle_ref(p, "plant")?;
        let options = read_options(options)?;
        let text = if objective_json.is_null() && !terms.is_empty() {
            None
        } else {
            Some(string("objective_json", objective_json)?)
        };
        let plant = plant.handle.lock()?.plant.clone_box();
        let dims = plant.dims();
        let mut objective = match text {
            Some(text) => {
                Objective::from_json(text, dims.ny, dims.nu).map_err(|e| e.context("objective"))?
            }
            None => Objective::new(dims.ny, dims.nu),
        };
        for (index, term) in terms.iter().enumerate() {
            let evaluate = term
                .evaluate
                .ok_or_else(|| Failure::null(&format!("terms[{index}].evaluate")))?;
            objective.add_custom(
                term.weight,
                Box::new(CTerm {
                    index,
                    evaluate,
                    user_data: term.user_data,
                }),
            )?;
        }
        let mpc = Mpc::new(plant, options, objective)?;
        give(
            out,
            DmpcMpc {
                handle: Handle::new("mpc", MpcState { mpc, solved: false }),
            },
        );
        Ok(())
    }
}

/// Frees a controller. NULL is a no-op; independent of the plant's lifetime.
///
/// # Safety
/// `m` must be NULL or a controller not freed before, with no call running on it.
#[no_mangle]
pub unsafe extern "C" fn dmpc_mpc_free(m: *mut DmpcMpc) {
    call_void(|| unsafe { take(m) })
}

/// Constraints on every planned input: `u_min ≤ u ≤ u_max` and `|u_{t+k} − u_{t+k−1}| ≤ du_max`
/// (u_{t−1} = the last applied input), each array exactly nu values (`nu` and `ndu` both = nu);
/// ±INFINITY means no limit, and `du_max = (NULL, 0)` means no rate limit on any input. Inverted bounds or a negative rate are `DMPC_ERROR_INVALID_ARGUMENT`.
///
/// # Safety
/// `m` NULL or a live controller used by no other call; arrays NULL or of the given length.
#[no_mangle]
pub unsafe extern "C" fn dmpc_mpc_set_bounds(
    m: *mut DmpcMpc,
    u_min: *const f64,
    u_max: *const f64,
    nu: usize,
    du_max: *const f64,
    ndu: usize,
) -> DmpcStatus {
    call("dmpc_mpc_set_bounds", || unsafe {
        let u_min = input("u_min", u_min, nu)?;
        let u_max = input("u_max", u_max, nu)?;
        let du_max = optional_input("du_max", du_max, ndu)?;
        let mut state = handle_ref(m.cast_const(), "mpc")?.handle.lock()?;
        let unlimited;
        let du_max = match du_max {
            Some(du_max) => du_max,
            None => {
                unlimited = vec![f64::INFINITY; state.mpc.dims().nu];
                &unlimited
            }
        };
        state.mpc.set_bounds(u_min, u_max, du_max)?;
        Ok(())
    })
}

/// One learning rate per input (nu values, each > 0), replacing `options.learning_rate` (inputs
/// of different scales, e.g. the swimmer's pitch and heave coefficients, need different ones).
///
/// # Safety
/// `m` NULL or a live controller used by no other call; `rates` NULL or `n` doubles.
#[no_mangle]
pub unsafe extern "C" fn dmpc_mpc_set_learning_rates(
    m: *mut DmpcMpc,
    rates: *const f64,
    n: usize,
) -> DmpcStatus {
    call("dmpc_mpc_set_learning_rates", || unsafe {
        let rates = input("rates", rates, n)?;
        let mut state = handle_ref(m.cast_const(), "mpc")?.handle.lock()?;
        state.mpc.set_learning_rates(rates)?;
        Ok(())
    })
}

/// Replaces the warm-start plan (horizon × nu values), e.g. to seed the first solve.
///
/// # Safety
/// `m` NULL or a live controller used by no other call; `u_seq` NULL or `len` doubles.
#[no_mangle]
pub unsafe extern "C" fn dmpc_mpc_set_plan(
    m: *mut DmpcMpc,
    u_seq: *const f64,
    len: usize,
) -> DmpcStatus {
    call("dmpc_mpc_set_plan", || unsafe {
        let u_seq = input("u_seq", u_seq, len)?;
        let mut state = handle_ref(m.cast_const(), "mpc")?.handle.lock()?;
        state.mpc.set_plan(u_seq)?;
        Ok(())
    })
}

/// Moves the set point of objective term `term` (its index in the objective JSON's `terms`, hard
/// constraints included; custom terms follow in the order given) at run time: a `track` or
/// `terminal` term takes either one value per listed output or a trajectory r_{t..t+N−1} of
/// horizon × outputs values, stage by stage (paper eq. 4); `n` is their count. Values are in the
/// plant's output units (as the JSON `reference`); the warm start and the rest of the objective
/// are kept.
///
/// # Safety
/// `m` NULL or a live controller used by no other call; `values` NULL or `n` doubles.
#[no_mangle]
pub unsafe extern "C" fn dmpc_mpc_set_reference(
    m: *mut DmpcMpc,
    term: usize,
    values: *const f64,
    n: usize,
) -> DmpcStatus {
    call("dmpc_mpc_set_reference", || unsafe {
        let values = input("values", values, n)?;
        let mut guard = handle_ref(m.cast_const(), "mpc")?.handle.lock()?;
        let horizon = guard.mpc.horizon();
        guard
            .mpc
            .objective_mut()
            .set_reference(term, values, horizon)?;
        Ok(())
    })
}

/// Moves the bound of a `soft_upper` / `soft_lower` term or a hard constraint (`term` as in
/// `dmpc_mpc_set_reference`): one value per listed output (`n` of them), in the plant's output
/// units.
///
/// # Safety
/// `m` NULL or a live controller used by no other call; `values` NULL or `n` doubles.
#[no_mangle]
pub unsafe extern "C" fn dmpc_mpc_set_bound(
    m: *mut DmpcMpc,
    term: usize,
    values: *const f64,
    n: usize,
) -> DmpcStatus {
    call("dmpc_mpc_set_bound", || unsafe {
        let values = input("values", values, n)?;
        let mut guard = handle_ref(m.cast_const(), "mpc")?.handle.lock()?;
        guard.mpc.objective_mut().set_bound(term, values)?;
        Ok(())
    })
}

/// Changes the weight of objective term `term` (as in `dmpc_mpc_set_reference`; finite ≥ 0, 0
/// switches it off; hard constraints take no weight).
///
/// # Safety
/// `m` NULL or a live controller used by no other call.
#[no_mangle]
pub unsafe extern "C" fn dmpc_mpc_set_term_weight(
    m: *mut DmpcMpc,
    term: usize,
    weight: f64,
) -> DmpcStatus {
    call("dmpc_mpc_set_term_weight", || unsafe {
        let mut guard = handle_ref(m.cast_const(), "mpc")?.handle.lock()?;
        guard.mpc.objective_mut().set_term_weight(term, weight)?;
        Ok(())
    })
}

/// Sets the prior information F0 of the excitation term `term` (as in `dmpc_mpc_set_reference`):
/// the term then scores F0 + eps I + sum_k J_kᵀ R J_k, so its log det rewards information in the
/// directions F0 lacks. `prior` holds ntheta × ntheta values, row-major, symmetric and positive
/// semidefinite (to 1e-10 of its largest entry), in the units of J_kᵀ R J_k (the objective's
/// output scales and the term's output weights) — typically `dmpc_estimator_information` at
/// theta_hat after each update, with the estimator and the objective on the same output scale.
/// `(NULL, 0)` clears it. A term that is not an excitation term, or a matrix that is not
/// symmetric positive semidefinite, is `DMPC_ERROR_INVALID_ARGUMENT`; another length is
/// `DMPC_ERROR_LENGTH_MISMATCH`; NaN or infinity is `DMPC_ERROR_NON_FINITE`; an error changes
/// nothing. `dmpc_mpc_save` carries F0.
///
/// # Safety
/// `m` NULL or a live controller used by no other call; `prior` NULL or `len` doubles.
#[no_mangle]
pub unsafe extern "C" fn dmpc_mpc_set_excitation_prior(
    m: *mut DmpcMpc,
    term: usize,
    prior: *const f64,
    len: usize,
) -> DmpcStatus {
    call("dmpc_mpc_set_excitation_prior", || unsafe {
        let prior = optional_input("prior", prior, len)?;
        let mut guard = handle_ref(m.cast_const(), "mpc")?.handle.lock()?;
        let Some(values) = prior else {
            guard.mpc.objective_mut().set_excitation_prior(term, None)?;
            return Ok(());
        };
        let p = guard.mpc.dims().ntheta;
        if values.len() != p * p {
            return Err(Failure::new(
                DmpcStatus::DMPC_ERROR_LENGTH_MISMATCH,
                format!(
                    "prior has length {}, expected {} (ntheta × ntheta of the plant)",
                    values.len(),
                    p * p
                ),
            ));
        }
        check_finite("prior", values)?;
        let f = nalgebra::DMatrix::from_row_slice(p, p, values);
        guard
            .mpc
            .objective_mut()
            .set_excitation_prior(term, Some(&f))?;
        Ok(())
    })
}

/// Moves the bounds of linear constraint `index` (its position in the objective JSON's
/// `constraints` array) at run time: `lower` ≤ a_y·y_k + a_u·u_k ≤ `upper` at the stages it
/// lists, in the plant's units. `lower` = −INFINITY or `upper` = +INFINITY leaves that side
/// out (both: the constraint is off until a later call gives it a side); NaN is
/// `DMPC_ERROR_NON_FINITE`; `lower` > `upper`, `lower` = +INFINITY or `upper` = −INFINITY is
/// `DMPC_ERROR_INVALID_ARGUMENT`; an error changes nothing. The rows a_y, a_u and the stages
/// stay as configured. The next solve uses the new bounds (the SQP as exact polytope rows where
/// a_y is zero, otherwise the augmented Lagrangian); `dmpc_mpc_save` carries them.
///
/// # Safety
/// `m` NULL or a live controller used by no other call.
#[no_mangle]
pub unsafe extern "C" fn dmpc_mpc_set_linear_constraint_bounds(
    m: *mut DmpcMpc,
    index: usize,
    lower: f64,
    upper: f64,
) -> DmpcStatus {
    call("dmpc_mpc_set_linear_constraint_bounds", || unsafe {
        let mut guard = handle_ref(m.cast_const(), "mpc")?.handle.lock()?;
        guard
            .mpc
            .objective_mut()
            .set_linear_constraint_bounds(index, lower, upper)?;
        Ok(())
    })
}

/// Adds a constraint g(Y, U) ≤ 0 of `m` values over the horizon (paper eq. 5e) to the
/// controller's constraint list, after the objective's hard output bounds and linear
/// `constraints` and the constraint callbacks added before. `value` computes g, `vjp` its
/// reverse-mode rule (see `DmpcConstraintFn`, `DmpcConstraintVjpFn`); both non-NULL;
/// 1 ≤ m ≤ 2^24. Every solve then enforces it by the augmented Lagrangian (options
/// `constraint_tolerance`, `max_outer_iterations`, `penalty`) and reports the largest violation
/// in `DmpcSolveInfo.max_constraint_violation`. `user_data` is passed back unchanged and must
/// stay valid while the controller lives; the library never frees it.
///
/// # Safety
/// `m` NULL or a live controller used by no other call; the callbacks honour their contract.
#[no_mangle]
pub unsafe extern "C" fn dmpc_mpc_add_constraint(
    mpc: *mut DmpcMpc,
    value: DmpcConstraintFn,
    vjp: DmpcConstraintVjpFn,
    m: usize,
    user_data: *mut c_void,
) -> DmpcStatus {
    call("dmpc_mpc_add_constraint", || unsafe {
        let value = value.ok_or_else(|| Failure::null("value"))?;
        let vjp = vjp.ok_or_else(|| Failure::null("vjp"))?;
        let mut guard = handle_ref(mpc.cast_const(), "mpc")?.handle.lock()?;
        guard
            .mpc
            .objective_mut()
            .add_constraint(Box::new(CConstraint {
                value,
                vjp,
                m,
                user_data,
            }))?;
        Ok(())
    })
}

/// Forgets the warm start: the next solve starts from u_prev repeated.
///
/// # Safety
/// `m` NULL or a live controller used by no other call.
#[no_mangle]
pub unsafe extern "C" fn dmpc_mpc_reset(m: *mut DmpcMpc) -> DmpcStatus {
    call("dmpc_mpc_reset", || unsafe {
        handle_ref(m.cast_const(), "mpc")?
            .handle
            .lock()?
            .mpc
            .reset();
        Ok(())
    })
}

/// One receding-horizon solve at the state estimate `x_hat` (nx values; `(NULL, 0)` for a static
/// plant) and parameter estimate `theta_hat` (ntheta) given the last applied input `u_prev` (nu).
/// Writes the input to apply now to `u_apply` (`nu_out` = nu) and, if `info` is non-NULL (its
/// `struct_size` set by the caller), what the solve did. Hitting the iteration limit is not an
/// error: see `info->status`.
///
/// # Safety
/// `m` NULL or a live controller used by no other call; arrays NULL or of the given length;
/// `info` NULL or a writable `DmpcSolveInfo`.
#[no_mangle]
pub unsafe extern "C" fn dmpc_mpc_solve(
    m: *mut DmpcMpc,
    x_hat: *const f64,
    nx: usize,
    theta_hat: *const f64,
    ntheta: usize,
    u_prev: *const f64,
    nu: usize,
    u_apply: *mut f64,
    nu_out: usize,
    info: *mut DmpcSolveInfo,
) -> DmpcStatus {
    call("dmpc_mpc_solve", || unsafe {
        let x_hat = input("x_hat", x_hat, nx)?;
        let theta_hat = input("theta_hat", theta_hat, ntheta)?;
        let u_prev = input("u_prev", u_prev, nu)?;
        let u_apply = Output::new("u_apply", u_apply, nu_out)?;
        check_info(info)?;
        let mut state = handle_ref(m.cast_const(), "mpc")?.handle.lock()?;
        u_apply.expect(state.mpc.dims().nu, "nu of the plant")?;
        let solution = state.mpc.solve(x_hat, theta_hat, u_prev)?;
        require_finite("u_apply", &solution.u_apply)?;
        require_finite("plan", state.mpc.plan())?;
        state.solved = true;
        u_apply.write(&solution.u_apply);
        write_info(info, &solution.info);
        Ok(())
    })
}

/// Checks a caller's info struct before any work is done: its `struct_size` must be a released
/// layout of `DmpcSolveInfo` (v1 without `max_constraint_violation`, or this header's).
///
/// # Safety
/// `info` NULL or pointing to at least a `size_t`.
pub(crate) unsafe fn check_info(info: *const DmpcSolveInfo) -> FfiResult<()> {
    if info.is_null() {
        return Ok(());
    }
    // SAFETY: non-NULL; struct_size is the first field.
    let size = unsafe { info.cast::<usize>().read_unaligned() };
    if SOLVE_INFO_LAYOUTS.contains(&size) {
        return Ok(());
    }
    Err(Failure::invalid(format!(
        "info.struct_size is {size}, which is no released layout of DmpcSolveInfo (known: {} \
         (v1), {} (v2, this library's header)): set it to sizeof(DmpcSolveInfo)",
        SOLVE_INFO_LAYOUTS[0], SOLVE_INFO_LAYOUTS[1]
    )))
}

/// Writes what a solve did into a caller's info struct checked by [`check_info`]: the fields of
/// the caller's layout, `struct_size` left as the caller set it. NULL is a no-op.
///
/// # Safety
/// `info` NULL or writable for its `struct_size` bytes, which [`check_info`] accepted.
pub(crate) unsafe fn write_info(info: *mut DmpcSolveInfo, solve: &SolveInfo) {
    if info.is_null() {
        return;
    }
    // SAFETY: non-NULL; struct_size is the first field and was checked to be a released layout.
    let size = unsafe { info.cast::<usize>().read_unaligned() };
    let mut value = DmpcSolveInfo::from(solve);
    value.struct_size = size;
    let size = size.min(std::mem::size_of::<DmpcSolveInfo>());
    // SAFETY: the caller's struct holds `size` writable bytes of the same prefix layout.
    unsafe {
        std::ptr::copy_nonoverlapping(
            (&value as *const DmpcSolveInfo).cast::<u8>(),
            info.cast::<u8>(),
            size,
        )
    };
}

/// Copies the plan of the last solve (horizon × nu values, row-major, feasible) to `u_seq`,
/// which must hold exactly that many. Before the first solve this is a call-order error
/// (`DMPC_ERROR_INVALID_ARGUMENT`). Thread-safe on a const handle.
///
/// # Safety
/// `m` NULL or a live controller; `u_seq` NULL or `len` writable doubles.
#[no_mangle]
pub unsafe extern "C" fn dmpc_mpc_plan(
    m: *const DmpcMpc,
    u_seq: *mut f64,
    len: usize,
) -> DmpcStatus {
    call("dmpc_mpc_plan", || unsafe {
        let u_seq = Output::new("u_seq", u_seq, len)?;
        let state = handle_ref(m, "mpc")?.handle.lock()?;
        if !state.solved {
            return Err(Failure::invalid(
                "there is no plan yet: call dmpc_mpc_solve first",
            ));
        }
        let plan = state.mpc.plan();
        u_seq.expect(plan.len(), "horizon × nu")?;
        u_seq.write(plan);
        Ok(())
    })
}

/// Copies the model's outputs over the horizon at the plan of the last solve (horizon × ny
/// values, row-major: y_{t|t}, …, y_{t+N−1|t}, rolled out from that solve's `x_hat` at its
/// `theta_hat`) to `y_seq`, which must hold exactly that many. They are the solve's own rollout of
/// the plan it returned, so the same bits as stepping the plant through the plan again, without
/// the cost (a swimmer control step is seconds). `DMPC_ERROR_INVALID_ARGUMENT` (a call-order
/// error) before the first solve, after `dmpc_mpc_set_plan`, `dmpc_mpc_reset`,
/// `dmpc_mpc_restore` or a failed solve, and when the solver returned a plan it had not
/// evaluated; then step the plant yourself. Thread-safe on a const handle.
/// The values are in the plant's output units (those of `dmpc_plant_step`'s y); `y_seq` stays
/// the caller's.
///
/// # Safety
/// `m` NULL or a live controller; `y_seq` NULL or `len` writable doubles.
#[no_mangle]
pub unsafe extern "C" fn dmpc_mpc_predicted_outputs(
    m: *const DmpcMpc,
    y_seq: *mut f64,
    len: usize,
) -> DmpcStatus {
    call("dmpc_mpc_predicted_outputs", || unsafe {
        let y_seq = Output::new("y_seq", y_seq, len)?;
        let state = handle_ref(m, "mpc")?.handle.lock()?;
        let Some(predicted) = state.mpc.predicted_outputs() else {
            return Err(Failure::invalid(
                "there are no predicted outputs: they come from the last dmpc_mpc_solve's own \
                 evaluation of its plan (none yet, or since dmpc_mpc_set_plan, dmpc_mpc_reset or \
                 dmpc_mpc_restore, or the solve failed or returned a plan it had not evaluated)",
            ));
        };
        y_seq.expect(predicted.len(), "horizon × ny")?;
        require_finite("y_seq", predicted)?;
        y_seq.write(predicted);
        Ok(())
    })
}

/// The information about theta that the plan `u_seq` (horizon × nu values, row-major) would
/// carry, rolled out from the state estimate `x_hat` (nx values; `(NULL, 0)` for a static plant)
/// at `theta_hat` (ntheta): F = F0 + eps I + sum_k J_kᵀ R J_k with J_k = dy_k/dtheta along the
/// plan, as the objective's first excitation term sees it (its prior F0 from
/// `dmpc_mpc_set_excitation_prior`, zero when none is set; its eps and output weights; the
/// objective's output scales). Written row-major to `info`, which must hold exactly
/// ntheta × ntheta values. An objective without an excitation term is
/// `DMPC_ERROR_INVALID_ARGUMENT` (nothing written); the plant needs a forward-mode rule.
///
/// # Safety
/// `m` NULL or a live controller used by no other call; arrays NULL or of the given length.
#[no_mangle]
#[allow(clippy::too_many_arguments)]
pub unsafe extern "C" fn dmpc_mpc_plan_information(
    m: *mut DmpcMpc,
    x_hat: *const f64,
    nx: usize,
    theta_hat: *const f64,
    ntheta: usize,
    u_seq: *const f64,
    len: usize,
    info: *mut f64,
    ninfo: usize,
) -> DmpcStatus {
    call("dmpc_mpc_plan_information", || unsafe {
        let x_hat = input("x_hat", x_hat, nx)?;
        let theta_hat = input("theta_hat", theta_hat, ntheta)?;
        let u_seq = input("u_seq", u_seq, len)?;
        let info = Output::new("info", info, ninfo)?;
        let mut state = handle_ref(m.cast_const(), "mpc")?.handle.lock()?;
        let p = state.mpc.dims().ntheta;
        info.expect(p * p, "ntheta × ntheta of the plant")?;
        let Some(f) = state.mpc.plan_information(x_hat, theta_hat, u_seq)? else {
            return Err(Failure::invalid(
                "the objective has no excitation term, whose eps and output weights define \
                 the plan's information",
            ));
        };
        let values: Vec<f64> = (0..p)
            .flat_map(|i| (0..p).map(move |j| (i, j)))
            .map(|(i, j)| f[(i, j)])
            .collect();
        require_finite("info", &values)?;
        info.write(&values);
        Ok(())
    })
}

/// Copies the loss at every iteration of the last solve into `buf` (at most `len` values) and
/// stores the full history length in `*written` (so `(NULL, 0)` asks for the length; a
/// `*written > len` means the copy was truncated). Empty before the first solve. Thread-safe on
/// a const handle. This is the one output that may hold a non-finite value: it records the loss
/// of every evaluated iterate as it was, so an entry is INFINITY or NaN exactly where an
/// iteration's loss was not finite (the solve then says `DMPC_SOLVE_NON_FINITE` and returns the
/// last finite plan).
///
/// # Safety
/// `m` NULL or a live controller; `buf` NULL or `len` writable doubles; `written` NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn dmpc_mpc_loss_history(
    m: *const DmpcMpc,
    buf: *mut f64,
    len: usize,
    written: *mut usize,
) -> DmpcStatus {
    call("dmpc_mpc_loss_history", || unsafe {
        let buf = Output::new("buf", buf, len)?;
        if written.is_null() {
            return Err(Failure::null("written"));
        }
        let state = handle_ref(m, "mpc")?.handle.lock()?;
        let history = state.mpc.loss_history();
        buf.write(history);
        write_out("written", written, history.len())
    })
}

/// Saves the controller's run-time state (warm-start plan, bounds, learning rates, the
/// objective's current references, bounds and weights, loss history, and with
/// `warm_start_moments` Adam's carried moments) as a versioned byte blob
/// with a checksum and a fingerprint of the plant, options and objective. `(NULL, 0)` stores the
/// blob's size in `*written` and copies nothing; with a buffer of at least that many bytes the
/// blob is copied and `*written` is its size; a smaller buffer is `DMPC_ERROR_LENGTH_MISMATCH`
/// (nothing written; the message names the size needed). Custom terms' own state is the
/// caller's and is not saved. Thread-safe on a const handle.
///
/// # Safety
/// `m` NULL or a live controller; `buf` NULL or `capacity` writable bytes; `written` NULL or
/// writable.
#[no_mangle]
pub unsafe extern "C" fn dmpc_mpc_save(
    m: *const DmpcMpc,
    buf: *mut u8,
    capacity: usize,
    written: *mut usize,
) -> DmpcStatus {
    call("dmpc_mpc_save", || unsafe {
        let blob = handle_ref(m, "mpc")?.handle.lock()?.mpc.save();
        write_blob(&blob, buf, capacity, written)
    })
}

/// Restores a blob from `dmpc_mpc_save` (`len` bytes) into a controller created from the same
/// plant config, options and objective (e.g. after a restart): its next solve continues bit for
/// bit as the saved controller's would have. A truncated, corrupted (checksum), other-version
/// or foreign blob (another object kind, plant, options or objective) is
/// `DMPC_ERROR_INVALID_ARGUMENT` with a message saying which, and leaves the controller as it
/// was. After a restore `dmpc_mpc_plan` reports the restored plan when the saved controller had
/// one (from a solve or `dmpc_mpc_set_plan`).
///
/// # Safety
/// `m` NULL or a live controller used by no other call; `buf` NULL or `len` readable bytes.
#[no_mangle]
pub unsafe extern "C" fn dmpc_mpc_restore(
    m: *mut DmpcMpc,
    buf: *const u8,
    len: usize,
) -> DmpcStatus {
    call("dmpc_mpc_restore", || unsafe {
        let blob = input("buf", buf, len)?;
        let mut state = handle_ref(m.cast_const(), "mpc")?.handle.lock()?;
        state.mpc.restore(blob)?;
        state.solved = state.mpc.has_plan();
        Ok(())
    })
}

/// Installs (callback non-NULL) or removes (NULL) a progress/cancel callback for long solves:
/// after the k-th gradient evaluation of a `dmpc_mpc_solve` it is called with
/// `fraction` = k / `options.max_iterations` (capped at 1), so `k = round(fraction ×
/// max_iterations)` is the iteration of the first-order solvers (about it for the line-search
/// ones; an augmented-Lagrangian solve's outer iterations keep counting). Return 0 to cancel:
/// the solve then fails with `DMPC_ERROR_CANCELLED`. Thread and re-entry rules as for
/// `dmpc_plant_set_progress` (it runs on the thread that called `dmpc_mpc_solve`); the
/// controller's plant keeps its own progress callback, if any.
///
/// # Safety
/// `m` NULL or a live controller used by no other call; `callback` NULL or a valid function;
/// `user_data` valid for as long as the callback may be called.
#[no_mangle]
pub unsafe extern "C" fn dmpc_mpc_set_progress(
    m: *mut DmpcMpc,
    callback: DmpcProgressFn,
    user_data: *mut c_void,
) -> DmpcStatus {
    call("dmpc_mpc_set_progress", || unsafe {
        let mut state = handle_ref(m.cast_const(), "mpc")?.handle.lock()?;
        state.mpc.set_progress(progress_from_c(callback, user_data));
        Ok(())
    })
}
