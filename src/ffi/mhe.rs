//! `DmpcMhe`: moving-horizon state estimation (paper eq. 8), its options struct, records with
//! per-output validity masks, and the arrival prior.

use crate::control::mhe::{Mhe, MheOptions, MheSolver};
use crate::ffi::boundary::{
    call, call_create, call_void, give, handle_ref, input, out_handle, read_versioned,
    require_finite, take, time_limit, write_blob, write_out, Failure, FfiResult, Handle, Output,
};
use crate::ffi::mpc::{budget_code, budget_from_code, check_info, write_info};
use crate::ffi::plant::DmpcPlant;
use crate::ffi::status::{DmpcSolveInfo, DmpcStatus};

/// The MHE solvers (values of `DmpcMheOptions.solver`).
#[allow(non_camel_case_types)]
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DmpcMheSolver {
    /// Gauss–Newton with Marquardt damping, the Jacobian assembled exactly from JVPs or VJPs:
    /// for states of up to a few hundred values.
    DMPC_MHE_LEVENBERG_MARQUARDT = 0,
    /// Matrix-free projected L-BFGS (one rollout and one VJP per iteration): for field states
    /// such as the swimmer's.
    DMPC_MHE_LBFGSB = 1,
}

/// MHE settings: fill with `dmpc_mhe_options_default`, then change what you need.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DmpcMheOptions {
    /// `sizeof(DmpcMheOptions)`; set by `dmpc_mhe_options_default`.
    pub struct_size: usize,
    /// L, the control steps (records) in the window: 1 … 100000.
    pub window: usize,
    /// A `DmpcMheSolver` value.
    pub solver: u32,
    /// Iterations per estimate (≥ 1).
    pub max_iterations: usize,
    /// LM: relative cost decrease or step; L-BFGS: projected-gradient norm (≥ 0).
    pub tolerance: f64,
    /// The arrival weight P = arrival_weight · I (≥ 0), until `dmpc_mhe_set_arrival_prior`
    /// sets a diagonal. In 1/(state unit)².
    pub arrival_weight: f64,
    /// Non-zero: estimate theta together with the state in the window (fully coupled, paper
    /// §III-F); 0: theta is given (decoupled).
    pub estimate_theta: u32,
    /// λ of the coupled problem's prior λ‖theta − theta_in‖² (≥ 0).
    pub theta_weight: f64,
    /// States a long rollout's gradient may hold at once, as `DmpcMpcOptions.checkpoint_states`.
    pub checkpoint_states: usize,
    /// Wall-clock limit of one estimate in seconds; 0 or INFINITY = none. A solve that hits it
    /// returns its best iterate with `DMPC_SOLVE_TIME_LIMIT`.
    pub time_limit_s: f64,
}

/// The released layouts of `DmpcMheOptions`, oldest first (the last is this header's).
const MHE_OPTIONS_LAYOUTS: [usize; 1] = [std::mem::size_of::<DmpcMheOptions>()];

impl From<&MheOptions> for DmpcMheOptions {
    fn from(o: &MheOptions) -> DmpcMheOptions {
        DmpcMheOptions {
            struct_size: std::mem::size_of::<DmpcMheOptions>(),
            window: o.window,
            solver: (match o.solver {
                MheSolver::LevenbergMarquardt => DmpcMheSolver::DMPC_MHE_LEVENBERG_MARQUARDT,
                MheSolver::Lbfgsb => DmpcMheSolver::DMPC_MHE_LBFGSB,
            }) as u32,
            max_iterations: o.max_iterations,
            tolerance: o.tolerance,
            arrival_weight: o.arrival_weight,
            estimate_theta: o.estimate_theta as u32,
            theta_weight: o.theta_weight,
            checkpoint_states: budget_code(o.memory_budget),
            time_limit_s: o.time_limit_s.unwrap_or(0.0),
        }
    }
}

impl DmpcMheOptions {
    fn to_rust(self) -> FfiResult<MheOptions> {
        Ok(MheOptions {
            window: self.window,
            solver: match self.solver {
                0 => MheSolver::LevenbergMarquardt,
                1 => MheSolver::Lbfgsb,
                other => {
                    return Err(Failure::invalid(format!(
                        "options.solver = {other} is not a DmpcMheSolver (0 or 1)"
                    )))
                }
            },
            max_iterations: self.max_iterations,
            tolerance: self.tolerance,
            arrival_weight: self.arrival_weight,
            estimate_theta: self.estimate_theta != 0,
            theta_weight: self.theta_weight,
            memory_budget: budget_from_code(self.checkpoint_states),
            time_limit_s: time_limit("options.time_limit_s", self.time_limit_s)?,
        })
    }
}

/// Opaque moving-horizon estimator handle; owns its own copy of the plant. A
/// `const DmpcMhe *` may be used from several threads at once (serialised); a `DmpcMhe *` needs
/// exclusive access.
pub struct DmpcMhe {
    handle: Handle<Mhe>,
}

/// Fills `*options` with the defaults (window 10, Levenberg–Marquardt, 20 iterations,
/// tolerance 1e-12, arrival weight 1, decoupled, automatic memory budget, no time limit) and
/// sets `struct_size`.
///
/// # Safety
/// `options` must be NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn dmpc_mhe_options_default(options: *mut DmpcMheOptions) -> DmpcStatus {
    call("dmpc_mhe_options_default", || unsafe {
        write_out(
            "options",
            options,
            DmpcMheOptions::from(&MheOptions::default()),
        )
    })
}

/// Creates a moving-horizon estimator of the state of the dynamic plant `p` (copied; a static
/// plant is `DMPC_ERROR_INVALID_ARGUMENT`) with `options` (NULL = defaults). The arrival prior
/// starts as the plant's initial state with P = arrival_weight · I; every output weighs 1; the
/// state is unbounded. On success `*out` owns it (free with `dmpc_mhe_free`); on failure `*out`
/// is NULL.
///
/// # Safety
/// `p` NULL or a live plant; `options` NULL or a filled `DmpcMheOptions`; `out` NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn dmpc_mhe_create(
    p: *const DmpcPlant,
    options: *const DmpcMheOptions,
    out: *mut *mut DmpcMhe,
) -> DmpcStatus {
    call_create("dmpc_mhe_create", || unsafe {
        let out = out_handle(out, "out")?;
        let plant = handle_ref(p, "plant")?;
        let options = if options.is_null() {
            MheOptions::default()
        } else {
            read_versioned(
                "options",
                options,
                &MHE_OPTIONS_LAYOUTS,
                DmpcMheOptions::from(&MheOptions::default()),
                "dmpc_mhe_options_default",
            )?
            .to_rust()?
        };
        let plant = plant.handle.lock()?.plant.clone_box();
        let mhe = Mhe::new(plant, options)?;
        give(
            out,
            DmpcMhe {
                handle: Handle::new("MHE", mhe),
            },
        );
        Ok(())
    })
}

/// Frees an MHE. NULL is a no-op; independent of the plant's lifetime.
///
/// # Safety
/// `m` must be NULL or an MHE not freed before, with no call running on it.
#[no_mangle]
pub unsafe extern "C" fn dmpc_mhe_free(m: *mut DmpcMhe) {
    call_void(|| unsafe { take(m) })
}

/// Sets the prior x̄ of the current window's first state (`state`, nx values, in the plant's
/// state units) and the arrival weights P (`weights`: 1 value for P = w·I, or nx values for a
/// diagonal; each finite ≥ 0, in 1/(state unit)²).
///
/// # Safety
/// `m` NULL or a live MHE used by no other call; arrays NULL or of the given length.
#[no_mangle]
pub unsafe extern "C" fn dmpc_mhe_set_arrival_prior(
    m: *mut DmpcMhe,
    state: *const f64,
    nx: usize,
    weights: *const f64,
    nweights: usize,
) -> DmpcStatus {
    call("dmpc_mhe_set_arrival_prior", || unsafe {
        let state = input("state", state, nx)?;
        let weights = input("weights", weights, nweights)?;
        let mut mhe = handle_ref(m.cast_const(), "MHE")?.handle.lock()?;
        mhe.set_arrival_prior(state, weights)?;
        Ok(())
    })
}

/// The output weights R = diag(weights): 1 value for all outputs or ny values, each finite ≥ 0
/// (typically 1/σ² of each sensor's noise, in 1/(output unit)²).
///
/// # Safety
/// `m` NULL or a live MHE used by no other call; `weights` NULL or `n` doubles.
#[no_mangle]
pub unsafe extern "C" fn dmpc_mhe_set_output_weights(
    m: *mut DmpcMhe,
    weights: *const f64,
    n: usize,
) -> DmpcStatus {
    call("dmpc_mhe_set_output_weights", || unsafe {
        let weights = input("weights", weights, n)?;
        let mut mhe = handle_ref(m.cast_const(), "MHE")?.handle.lock()?;
        mhe.set_output_weights(weights)?;
        Ok(())
    })
}

/// Box bounds on the window's first state: `lower`, `upper` nx values each (±INFINITY = none;
/// NaN or lower > upper are errors).
///
/// # Safety
/// `m` NULL or a live MHE used by no other call; arrays NULL or `n` doubles.
#[no_mangle]
pub unsafe extern "C" fn dmpc_mhe_set_state_bounds(
    m: *mut DmpcMhe,
    lower: *const f64,
    upper: *const f64,
    n: usize,
) -> DmpcStatus {
    call("dmpc_mhe_set_state_bounds", || unsafe {
        let lower = input("lower", lower, n)?;
        let upper = input("upper", upper, n)?;
        let mut mhe = handle_ref(m.cast_const(), "MHE")?.handle.lock()?;
        mhe.set_state_bounds(lower, upper)?;
        Ok(())
    })
}

/// Box bounds on theta for the coupled problem (`estimate_theta`): ntheta values each.
///
/// # Safety
/// `m` NULL or a live MHE used by no other call; arrays NULL or `n` doubles.
#[no_mangle]
pub unsafe extern "C" fn dmpc_mhe_set_theta_bounds(
    m: *mut DmpcMhe,
    lower: *const f64,
    upper: *const f64,
    n: usize,
) -> DmpcStatus {
    call("dmpc_mhe_set_theta_bounds", || unsafe {
        let lower = input("lower", lower, n)?;
        let upper = input("upper", upper, n)?;
        let mut mhe = handle_ref(m.cast_const(), "MHE")?.handle.lock()?;
        mhe.set_theta_bounds(lower, upper)?;
        Ok(())
    })
}

/// Adds one control step's record: the input applied (`u`, nu values) and the outputs measured
/// (`y`, ny values, the plant's output units). `valid` marks which readings exist (ny bytes,
/// non-zero = valid), or `(NULL, 0)` for all valid: a masked reading contributes nothing and may
/// hold anything (NaN included); a valid one must be finite. Records beyond the window are
/// dropped by the next estimate, which moves the arrival prior through them.
///
/// # Safety
/// `m` NULL or a live MHE used by no other call; arrays NULL or of the given length.
#[no_mangle]
pub unsafe extern "C" fn dmpc_mhe_push(
    m: *mut DmpcMhe,
    u: *const f64,
    nu: usize,
    y: *const f64,
    ny: usize,
    valid: *const u8,
    nvalid: usize,
) -> DmpcStatus {
    call("dmpc_mhe_push", || unsafe {
        let u = input("u", u, nu)?;
        let y = input("y", y, ny)?;
        let valid = input("valid", valid, nvalid)?;
        let mask: Option<Vec<bool>> =
            (!valid.is_empty()).then(|| valid.iter().map(|&v| v != 0).collect());
        let mut mhe = handle_ref(m.cast_const(), "MHE")?.handle.lock()?;
        mhe.push(u, y, mask.as_deref())?;
        Ok(())
    })
}

/// Solves the window problem and writes x̂_{t|t} (the state after the last record; nx values)
/// to `x_hat`. `theta` (ntheta values) is the parameter vector the model runs with; with
/// `estimate_theta` it is also the prior and starting guess, and receives the estimate. `info`
/// as in `dmpc_mpc_solve`. With no record pushed yet this is a call-order error
/// (`DMPC_ERROR_INVALID_ARGUMENT`). Outputs are written only on success, and only finite.
///
/// # Safety
/// `m` NULL or a live MHE used by no other call; arrays NULL or of the given length; `info`
/// NULL or a writable `DmpcSolveInfo`.
#[no_mangle]
pub unsafe extern "C" fn dmpc_mhe_estimate(
    m: *mut DmpcMhe,
    theta: *mut f64,
    ntheta: usize,
    x_hat: *mut f64,
    nx: usize,
    info: *mut DmpcSolveInfo,
) -> DmpcStatus {
    call("dmpc_mhe_estimate", || unsafe {
        let theta_out = Output::new("theta", theta, ntheta)?;
        let mut estimate = input("theta", theta.cast_const(), ntheta)?.to_vec();
        let x_out = Output::new("x_hat", x_hat, nx)?;
        check_info(info)?;
        let mut mhe = handle_ref(m.cast_const(), "MHE")?.handle.lock()?;
        x_out.expect(mhe.dims().nx, "nx of the plant")?;
        let result = mhe.estimate(&mut estimate)?;
        require_finite("theta", &estimate)?;
        require_finite("x_hat", mhe.state_estimate())?;
        theta_out.write(&estimate);
        x_out.write(mhe.state_estimate());
        write_info(info, &result);
        Ok(())
    })
}

/// The estimate of the window's first state ẑ_{t−L} from the last solve (the prior before any;
/// nx values).
///
/// # Safety
/// `m` NULL or a live MHE; `state` NULL or `nx` writable doubles.
#[no_mangle]
pub unsafe extern "C" fn dmpc_mhe_window_start(
    m: *const DmpcMhe,
    state: *mut f64,
    nx: usize,
) -> DmpcStatus {
    call("dmpc_mhe_window_start", || unsafe {
        let out = Output::new("state", state, nx)?;
        let mhe = handle_ref(m, "MHE")?.handle.lock()?;
        out.expect(mhe.dims().nx, "nx of the plant")?;
        out.write(mhe.window_start_estimate());
        Ok(())
    })
}

/// The loss at every iteration of the last estimate; semantics of `dmpc_mpc_loss_history`.
///
/// # Safety
/// `m` NULL or a live MHE; `buf` NULL or `len` writable doubles; `written` NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn dmpc_mhe_loss_history(
    m: *const DmpcMhe,
    buf: *mut f64,
    len: usize,
    written: *mut usize,
) -> DmpcStatus {
    call("dmpc_mhe_loss_history", || unsafe {
        let buf = Output::new("buf", buf, len)?;
        if written.is_null() {
            return Err(Failure::null("written"));
        }
        let mhe = handle_ref(m, "MHE")?.handle.lock()?;
        let history = mhe.loss_history();
        buf.write(history);
        write_out("written", written, history.len())
    })
}

/// The number of records held (the window, once an estimate has slid it).
///
/// # Safety
/// `m` NULL or a live MHE; `count` NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn dmpc_mhe_record_count(m: *const DmpcMhe, count: *mut usize) -> DmpcStatus {
    call("dmpc_mhe_record_count", || unsafe {
        let mhe = handle_ref(m, "MHE")?.handle.lock()?;
        write_out("count", count, mhe.record_count())
    })
}

/// Saves the MHE's run-time state (records with their masks, arrival prior and weights, output
/// weights, bounds, the last estimates, loss history and solve info) as a versioned byte blob
/// with a checksum and a fingerprint of the plant and options; size query and buffer semantics
/// of `dmpc_mpc_save`. Thread-safe on a const handle.
///
/// # Safety
/// `m` NULL or a live MHE; `buf` NULL or `capacity` writable bytes; `written` NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn dmpc_mhe_save(
    m: *const DmpcMhe,
    buf: *mut u8,
    capacity: usize,
    written: *mut usize,
) -> DmpcStatus {
    call("dmpc_mhe_save", || unsafe {
        let blob = handle_ref(m, "MHE")?.handle.lock()?.save();
        write_blob(&blob, buf, capacity, written)
    })
}

/// Restores a blob from `dmpc_mhe_save` into an MHE created from the same plant config and
/// options; errors as `dmpc_mpc_restore`, leaving the MHE as it was.
///
/// # Safety
/// `m` NULL or a live MHE used by no other call; `buf` NULL or `len` readable bytes.
#[no_mangle]
pub unsafe extern "C" fn dmpc_mhe_restore(
    m: *mut DmpcMhe,
    buf: *const u8,
    len: usize,
) -> DmpcStatus {
    call("dmpc_mhe_restore", || unsafe {
        let blob = input("buf", buf, len)?;
        let mut mhe = handle_ref(m.cast_const(), "MHE")?.handle.lock()?;
        mhe.restore(blob)?;
        Ok(())
    })
}
