//! `DmpcEstimator`: windowed parameter estimation (paper eqs. 10, 17), its options struct and
//! per-component reparameterisation.

use crate::control::estimation::{
    Estimator, EstimatorOptions, EstimatorSolver, Reparameterization,
};
use crate::ffi::boundary::{
    call, call_create, call_void, give, handle_ref, input, out_handle, read_versioned,
    require_finite, take, time_limit, write_blob, write_out, Failure, FfiResult, Handle, Output,
};
use crate::ffi::mpc::{check_info, write_info};
use crate::ffi::plant::DmpcPlant;
use crate::ffi::status::{DmpcSolveInfo, DmpcStatus};

/// The estimator solvers (values of `DmpcEstimatorOptions.solver`).
#[allow(non_camel_case_types)]
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DmpcEstimatorSolver {
    /// Projected Adam steps (the paper).
    DMPC_ESTIMATOR_ADAM = 0,
    /// Gauss–Newton with Marquardt damping, the Jacobian assembled exactly from VJPs or JVPs.
    DMPC_ESTIMATOR_LEVENBERG_MARQUARDT = 1,
    /// Plain projected gradient steps θ ← Π(θ − learning_rate ∇L) (the paper's swimmer estimator).
    DMPC_ESTIMATOR_GRADIENT_DESCENT = 2,
}

/// How one component of theta is searched (values of the `kinds` array of
/// `dmpc_estimator_set_reparameterization`).
#[allow(non_camel_case_types)]
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DmpcReparameterization {
    /// theta = phi.
    DMPC_REPARAM_IDENTITY = 0,
    /// theta = c · phi with c > 0 from the `scales` array (search in units of c).
    DMPC_REPARAM_SCALE = 1,
    /// theta = exp(phi), for positive parameters (the paper's log viscosity).
    DMPC_REPARAM_LOG = 2,
}

/// Estimator settings: fill with `dmpc_estimator_options_default`, then change what you need.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DmpcEstimatorOptions {
    /// `sizeof(DmpcEstimatorOptions)`; set by `dmpc_estimator_options_default`.
    pub struct_size: usize,
    /// W, the number of most recent records fitted; 0 = every record so far (expanding window).
    pub window: usize,
    /// The most records kept (oldest dropped first; 1 ≤ capacity ≤ 10^7, ≥ window).
    pub capacity: usize,
    /// A `DmpcEstimatorSolver` value.
    pub solver: u32,
    /// Iterations per estimate (≥ 1).
    pub max_iterations: usize,
    /// Adam's step size in the search variable phi (> 0).
    pub learning_rate: f64,
    /// Levenberg–Marquardt's relative stopping tolerance (≥ 0).
    pub tolerance: f64,
    /// Outputs and measurements are multiplied by this before the mismatch (e.g. 1e3 for mm);
    /// finite and non-zero.
    pub output_scale: f64,
    /// Wall-clock limit of one estimate in seconds (≥ 0; 0 or INFINITY = no limit, the
    /// default). When it runs out the estimate returns its best iterate with
    /// `DMPC_SOLVE_TIME_LIMIT`. Added in layout v2 (a v1 caller gets no limit).
    pub time_limit_s: f64,
}

/// `sizeof(DmpcEstimatorOptions)` of each released layout, oldest first: v1 ends at
/// `output_scale`, v2 (this header) adds `time_limit_s`.
const ESTIMATOR_OPTIONS_LAYOUTS: [usize; 2] = [
    std::mem::offset_of!(DmpcEstimatorOptions, time_limit_s),
    std::mem::size_of::<DmpcEstimatorOptions>(),
];

impl From<&EstimatorOptions> for DmpcEstimatorOptions {
    fn from(o: &EstimatorOptions) -> DmpcEstimatorOptions {
        DmpcEstimatorOptions {
            struct_size: std::mem::size_of::<DmpcEstimatorOptions>(),
            window: o.window,
            capacity: o.capacity,
            solver: (match o.solver {
                EstimatorSolver::Adam => DmpcEstimatorSolver::DMPC_ESTIMATOR_ADAM,
                EstimatorSolver::LevenbergMarquardt => {
                    DmpcEstimatorSolver::DMPC_ESTIMATOR_LEVENBERG_MARQUARDT
                }
                EstimatorSolver::GradientDescent => {
                    DmpcEstimatorSolver::DMPC_ESTIMATOR_GRADIENT_DESCENT
                }
            }) as u32,
            max_iterations: o.max_iterations,
            learning_rate: o.learning_rate,
            tolerance: o.tolerance,
            output_scale: o.output_scale,
            time_limit_s: o.time_limit_s.unwrap_or(0.0),
        }
    }
}

impl DmpcEstimatorOptions {
    fn to_rust(self) -> FfiResult<EstimatorOptions> {
        Ok(EstimatorOptions {
            window: self.window,
            capacity: self.capacity,
            solver: match self.solver {
                0 => EstimatorSolver::Adam,
                1 => EstimatorSolver::LevenbergMarquardt,
                2 => EstimatorSolver::GradientDescent,
                other => {
                    return Err(Failure::invalid(format!(
                        "options.solver = {other} is not a DmpcEstimatorSolver (0, 1 or 2)"
                    )))
                }
            },
            max_iterations: self.max_iterations,
            learning_rate: self.learning_rate,
            tolerance: self.tolerance,
            output_scale: self.output_scale,
            time_limit_s: time_limit("options.time_limit_s", self.time_limit_s)?,
        })
    }
}

/// Opaque estimator handle; owns its own copy of the plant. A `const DmpcEstimator *` may be
/// used from several threads at once (serialised); a `DmpcEstimator *` needs exclusive access.
pub struct DmpcEstimator {
    handle: Handle<Estimator>,
}

/// Fills `*options` with the defaults (expanding window, capacity 10000, Adam, 50 iterations,
/// learning rate 1e-3, output scale 1) and sets `struct_size`.
///
/// # Safety
/// `options` must be NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn dmpc_estimator_options_default(
    options: *mut DmpcEstimatorOptions,
) -> DmpcStatus {
    call("dmpc_estimator_options_default", || unsafe {
        write_out(
            "options",
            options,
            DmpcEstimatorOptions::from(&EstimatorOptions::default()),
        )
    })
}

/// Creates an estimator of theta for plant `p` (copied) with `options` (NULL = defaults). The
/// box is unbounded, there is no prior, every output weighs 1 and every component is searched
/// as itself until changed. On success `*out` owns it (free with `dmpc_estimator_free`); on
/// failure `*out` is NULL.
///
/// # Safety
/// `p` NULL or a live plant; `options` NULL or a filled `DmpcEstimatorOptions`; `out` NULL or
/// writable.
#[no_mangle]
pub unsafe extern "C" fn dmpc_estimator_create(
    p: *const DmpcPlant,
    options: *const DmpcEstimatorOptions,
    out: *mut *mut DmpcEstimator,
) -> DmpcStatus {
    call_create("dmpc_estimator_create", || unsafe {
        let out = out_handle(out, "out")?;
        let plant = handle_ref(p, "plant")?;
        let options = if options.is_null() {
            EstimatorOptions::default()
        } else {
            read_versioned(
                "options",
                options,
                &ESTIMATOR_OPTIONS_LAYOUTS,
                DmpcEstimatorOptions::from(&EstimatorOptions::default()),
                "dmpc_estimator_options_default",
            )?
            .to_rust()?
        };
        let plant = plant.handle.lock()?.plant.clone_box();
        let estimator = Estimator::new(plant, options)?;
        give(
            out,
            DmpcEstimator {
                handle: Handle::new("estimator", estimator),
            },
        );
        Ok(())
    })
}

/// Frees an estimator. NULL is a no-op; independent of the plant's lifetime.
///
/// # Safety
/// `e` must be NULL or an estimator not freed before, with no call running on it.
#[no_mangle]
pub unsafe extern "C" fn dmpc_estimator_free(e: *mut DmpcEstimator) {
    call_void(|| unsafe { take(e) })
}

/// The box Θ: `theta_min ≤ theta ≤ theta_max`, both exactly ntheta values (`n` = ntheta);
/// ±INFINITY = unbounded, NaN or inverted bounds are errors.
///
/// # Safety
/// `e` NULL or a live estimator used by no other call; arrays NULL or `n` doubles.
#[no_mangle]
pub unsafe extern "C" fn dmpc_estimator_set_bounds(
    e: *mut DmpcEstimator,
    theta_min: *const f64,
    theta_max: *const f64,
    n: usize,
) -> DmpcStatus {
    call("dmpc_estimator_set_bounds", || unsafe {
        let theta_min = input("theta_min", theta_min, n)?;
        let theta_max = input("theta_max", theta_max, n)?;
        let mut estimator = handle_ref(e.cast_const(), "estimator")?.handle.lock()?;
        estimator.set_bounds(theta_min, theta_max)?;
        Ok(())
    })
}

/// The prior term λ‖theta − theta_bar‖² (theta_bar: ntheta values, `n` = ntheta; λ finite ≥ 0).
///
/// # Safety
/// `e` NULL or a live estimator used by no other call; `theta_bar` NULL or `n` doubles.
#[no_mangle]
pub unsafe extern "C" fn dmpc_estimator_set_prior(
    e: *mut DmpcEstimator,
    theta_bar: *const f64,
    n: usize,
    lambda: f64,
) -> DmpcStatus {
    call("dmpc_estimator_set_prior", || unsafe {
        let theta_bar = input("theta_bar", theta_bar, n)?;
        let mut estimator = handle_ref(e.cast_const(), "estimator")?.handle.lock()?;
        estimator.set_prior(theta_bar, lambda)?;
        Ok(())
    })
}

/// Changes the window W at run time (0 = every record held; ≤ the capacity).
///
/// # Safety
/// `e` NULL or a live estimator used by no other call.
#[no_mangle]
pub unsafe extern "C" fn dmpc_estimator_set_window(
    e: *mut DmpcEstimator,
    window: usize,
) -> DmpcStatus {
    call("dmpc_estimator_set_window", || unsafe {
        let mut estimator = handle_ref(e.cast_const(), "estimator")?.handle.lock()?;
        estimator.set_window(window)?;
        Ok(())
    })
}

/// The output weights R = diag(weights): ny non-negative values (`n` = ny).
///
/// # Safety
/// `e` NULL or a live estimator used by no other call; `weights` NULL or `n` doubles.
#[no_mangle]
pub unsafe extern "C" fn dmpc_estimator_set_output_weights(
    e: *mut DmpcEstimator,
    weights: *const f64,
    n: usize,
) -> DmpcStatus {
    call("dmpc_estimator_set_output_weights", || unsafe {
        let weights = input("weights", weights, n)?;
        let mut estimator = handle_ref(e.cast_const(), "estimator")?.handle.lock()?;
        estimator.set_output_weights(weights)?;
        Ok(())
    })
}

/// How each component of theta is searched: `kinds` holds ntheta `DmpcReparameterization`
/// values; `scales` holds ntheta values, read only where the kind is `DMPC_REPARAM_SCALE`
/// (finite, > 0), and may be `(NULL, 0)` when no component is scaled. Under `DMPC_REPARAM_LOG`
/// a component's starting guess and bounds must be positive.
///
/// # Safety
/// `e` NULL or a live estimator used by no other call; arrays NULL or of the given length.
#[no_mangle]
pub unsafe extern "C" fn dmpc_estimator_set_reparameterization(
    e: *mut DmpcEstimator,
    kinds: *const u32,
    nkinds: usize,
    scales: *const f64,
    nscales: usize,
) -> DmpcStatus {
    call("dmpc_estimator_set_reparameterization", || unsafe {
        let kinds = input("kinds", kinds, nkinds)?;
        let scales = input("scales", scales, nscales)?;
        let mut estimator = handle_ref(e.cast_const(), "estimator")?.handle.lock()?;
        let parsed = kinds
            .iter()
            .enumerate()
            .map(|(i, &kind)| match kind {
                0 => Ok(Reparameterization::Identity),
                1 => scales
                    .get(i)
                    .map(|&c| Reparameterization::Scale(c))
                    .ok_or_else(|| {
                        Failure::new(
                            DmpcStatus::DMPC_ERROR_LENGTH_MISMATCH,
                            format!(
                                "kinds[{i}] is DMPC_REPARAM_SCALE but scales has {} values \
                                 (expected one per component, {nkinds})",
                                scales.len()
                            ),
                        )
                    }),
                2 => Ok(Reparameterization::Log),
                other => Err(Failure::invalid(format!(
                    "kinds[{i}] = {other} is not a DmpcReparameterization (0, 1 or 2)"
                ))),
            })
            .collect::<FfiResult<Vec<_>>>()?;
        if !scales.is_empty() && scales.len() != nkinds {
            return Err(Failure::new(
                DmpcStatus::DMPC_ERROR_LENGTH_MISMATCH,
                format!(
                    "scales has {} values, expected {nkinds} (one per kind) or (NULL, 0)",
                    scales.len()
                ),
            ));
        }
        estimator.set_reparameterization(&parsed)?;
        Ok(())
    })
}

/// Adds one record of a control step: the state it started from (`x_start`, nx values;
/// `(NULL, 0)` for a static plant), the input applied (`u`, nu) and the measurement (`y`, ny).
/// At capacity the oldest record is dropped.
///
/// # Safety
/// `e` NULL or a live estimator used by no other call; arrays NULL or of the given length.
#[no_mangle]
pub unsafe extern "C" fn dmpc_estimator_push(
    e: *mut DmpcEstimator,
    x_start: *const f64,
    nx: usize,
    u: *const f64,
    nu: usize,
    y: *const f64,
    ny: usize,
) -> DmpcStatus {
    call("dmpc_estimator_push", || unsafe {
        let x_start = input("x_start", x_start, nx)?;
        let u = input("u", u, nu)?;
        let y = input("y", y, ny)?;
        let mut estimator = handle_ref(e.cast_const(), "estimator")?.handle.lock()?;
        estimator.push(x_start, u, y)?;
        Ok(())
    })
}

/// The number of records stored, in `*count`. Thread-safe on a const handle.
///
/// # Safety
/// `e` NULL or a live estimator; `count` NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn dmpc_estimator_record_count(
    e: *const DmpcEstimator,
    count: *mut usize,
) -> DmpcStatus {
    call("dmpc_estimator_record_count", || unsafe {
        let n = handle_ref(e, "estimator")?.handle.lock()?.len();
        write_out("count", count, n)
    })
}

/// Drops every stored record.
///
/// # Safety
/// `e` NULL or a live estimator used by no other call.
#[no_mangle]
pub unsafe extern "C" fn dmpc_estimator_clear(e: *mut DmpcEstimator) -> DmpcStatus {
    call("dmpc_estimator_clear", || unsafe {
        handle_ref(e.cast_const(), "estimator")?
            .handle
            .lock()?
            .clear();
        Ok(())
    })
}

/// Estimates theta over the window: `theta` (ntheta values) is the starting guess on entry and
/// the estimate on success (unchanged on failure). `info` as in `dmpc_mpc_solve`. With no record
/// pushed yet this is a call-order error (`DMPC_ERROR_INVALID_ARGUMENT`).
///
/// # Safety
/// `e` NULL or a live estimator used by no other call; `theta` NULL or `ntheta` doubles; `info`
/// NULL or a writable `DmpcSolveInfo`.
#[no_mangle]
pub unsafe extern "C" fn dmpc_estimate_theta(
    e: *mut DmpcEstimator,
    theta: *mut f64,
    ntheta: usize,
    info: *mut DmpcSolveInfo,
) -> DmpcStatus {
    call("dmpc_estimate_theta", || unsafe {
        let out = Output::new("theta", theta, ntheta)?;
        let mut estimate = input("theta", theta.cast_const(), ntheta)?.to_vec();
        check_info(info)?;
        let mut estimator = handle_ref(e.cast_const(), "estimator")?.handle.lock()?;
        let result = estimator.estimate(&mut estimate)?;
        require_finite("theta", &estimate)?;
        out.write(&estimate);
        write_info(info, &result);
        Ok(())
    })
}

/// Standard errors of theta at `theta` (ntheta values) from the Gauss–Newton approximation of
/// the window's cost, written to `se` (ntheta values).
///
/// # Safety
/// `e` NULL or a live estimator used by no other call; arrays NULL or of the given length.
#[no_mangle]
pub unsafe extern "C" fn dmpc_estimator_standard_errors(
    e: *mut DmpcEstimator,
    theta: *const f64,
    ntheta: usize,
    se: *mut f64,
    nse: usize,
) -> DmpcStatus {
    call("dmpc_estimator_standard_errors", || unsafe {
        let theta = input("theta", theta, ntheta)?;
        let se = Output::new("se", se, nse)?;
        let mut estimator = handle_ref(e.cast_const(), "estimator")?.handle.lock()?;
        se.expect(estimator.dims().ntheta, "ntheta of the plant")?;
        let values = estimator.standard_errors(theta)?;
        require_finite("se", &values)?;
        se.write(&values);
        Ok(())
    })
}

/// The loss at every iteration of the last estimate; semantics of `dmpc_mpc_loss_history`.
///
/// # Safety
/// `e` NULL or a live estimator; `buf` NULL or `len` writable doubles; `written` NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn dmpc_estimator_loss_history(
    e: *const DmpcEstimator,
    buf: *mut f64,
    len: usize,
    written: *mut usize,
) -> DmpcStatus {
    call("dmpc_estimator_loss_history", || unsafe {
        let buf = Output::new("buf", buf, len)?;
        if written.is_null() {
            return Err(Failure::null("written"));
        }
        let estimator = handle_ref(e, "estimator")?.handle.lock()?;
        let history = estimator.loss_history();
        buf.write(history);
        write_out("written", written, history.len())
    })
}

/// As `dmpc_estimator_push`, with a validity mask for missing readings (a retracted screen, a
/// dead probe), as `dmpc_mhe_push`: `valid` holds ny bytes (non-zero = valid) or is
/// `(NULL, 0)` for all valid. A masked output contributes nothing to the fit and may hold
/// anything (NaN included); a valid one must be finite.
///
/// # Safety
/// `e` NULL or a live estimator used by no other call; arrays NULL or of the given length.
#[no_mangle]
#[allow(clippy::too_many_arguments)]
pub unsafe extern "C" fn dmpc_estimator_push_masked(
    e: *mut DmpcEstimator,
    x_start: *const f64,
    nx: usize,
    u: *const f64,
    nu: usize,
    y: *const f64,
    ny: usize,
    valid: *const u8,
    nvalid: usize,
) -> DmpcStatus {
    call("dmpc_estimator_push_masked", || unsafe {
        let x_start = input("x_start", x_start, nx)?;
        let u = input("u", u, nu)?;
        let y = input("y", y, ny)?;
        let valid = input("valid", valid, nvalid)?;
        let mask: Option<Vec<bool>> =
            (!valid.is_empty()).then(|| valid.iter().map(|&v| v != 0).collect());
        let mut estimator = handle_ref(e.cast_const(), "estimator")?.handle.lock()?;
        estimator.push_masked(x_start, u, y, mask.as_deref())?;
        Ok(())
    })
}

/// Saves the estimator's run-time state (every record held with its mask, the window, box,
/// prior, output weights, reparameterisation, loss history) as a versioned byte blob with a
/// checksum and a fingerprint of the plant and options; size query and buffer semantics of
/// `dmpc_mpc_save`. Thread-safe on a const handle.
///
/// # Safety
/// `e` NULL or a live estimator; `buf` NULL or `capacity` writable bytes; `written` NULL or
/// writable.
#[no_mangle]
pub unsafe extern "C" fn dmpc_estimator_save(
    e: *const DmpcEstimator,
    buf: *mut u8,
    capacity: usize,
    written: *mut usize,
) -> DmpcStatus {
    call("dmpc_estimator_save", || unsafe {
        let blob = handle_ref(e, "estimator")?.handle.lock()?.save();
        write_blob(&blob, buf, capacity, written)
    })
}

/// Restores a blob from `dmpc_estimator_save` into an estimator created from the same plant
/// config and options (the window may differ: it is restored); errors as `dmpc_mpc_restore`,
/// leaving the estimator as it was.
///
/// # Safety
/// `e` NULL or a live estimator used by no other call; `buf` NULL or `len` readable bytes.
#[no_mangle]
pub unsafe extern "C" fn dmpc_estimator_restore(
    e: *mut DmpcEstimator,
    buf: *const u8,
    len: usize,
) -> DmpcStatus {
    call("dmpc_estimator_restore", || unsafe {
        let blob = input("buf", buf, len)?;
        let mut estimator = handle_ref(e.cast_const(), "estimator")?.handle.lock()?;
        estimator.restore(blob)?;
        Ok(())
    })
}

/// What the window's Gauss–Newton information matrix F = JᵀJ says about theta at one point
/// (J the Jacobian of the weighted residuals √w s (ŷ − y) w.r.t. theta itself, the prior left
/// out). Every field is finite (the ABI never reports success with inf or NaN): a singular F
/// shows as `rank < ntheta` and `reciprocal_condition = 0` (condition number 1/that, infinite).
/// The caller sets `struct_size = sizeof(DmpcIdentifiability)`; every other field is written on
/// success. Later layouts only append fields; the library writes the prefix the caller's
/// `struct_size` names.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DmpcIdentifiability {
    /// `sizeof(DmpcIdentifiability)`, set by the caller.
    pub struct_size: usize,
    /// The number of parameters (the side of F).
    pub ntheta: usize,
    /// The number of eigenvalues of F above the singularity threshold ntheta · 8 DBL_EPSILON ·
    /// λ_max; below ntheta, some direction of theta is not identified by the window.
    pub rank: usize,
    /// The residuals m in the window (records × ny).
    pub residual_count: usize,
    /// The smallest and largest eigenvalue of F (units: residual² / theta²).
    pub min_eigenvalue: f64,
    pub max_eigenvalue: f64,
    /// λ_min / λ_max in [0, 1], the reciprocal condition number; exactly 0 when rank < ntheta.
    pub reciprocal_condition: f64,
    /// The same for F in the estimator's search variable phi (theta = T(phi)): D F D with
    /// D = diag(dtheta/dphi), the matrix Levenberg–Marquardt sees.
    pub reciprocal_condition_phi: f64,
    /// σ² = SSR / (m − ntheta), the residual variance the standard errors use.
    pub sigma2: f64,
}

/// `sizeof(DmpcIdentifiability)` of each released layout, oldest first.
const IDENTIFIABILITY_LAYOUTS: [usize; 1] = [std::mem::size_of::<DmpcIdentifiability>()];

/// The Gauss–Newton information matrix F = JᵀJ of the window at `theta` (ntheta values), with J
/// the Jacobian of the weighted residuals w.r.t. theta itself (not the search variable) and the
/// prior left out, written row-major to `info` (ntheta × ntheta values). Any window with a record
/// works; a singular F is a result, not an error.
///
/// # Safety
/// `e` NULL or a live estimator used by no other call; arrays NULL or of the given length.
#[no_mangle]
pub unsafe extern "C" fn dmpc_estimator_information(
    e: *mut DmpcEstimator,
    theta: *const f64,
    ntheta: usize,
    info: *mut f64,
    ninfo: usize,
) -> DmpcStatus {
    call("dmpc_estimator_information", || unsafe {
        let theta = input("theta", theta, ntheta)?;
        let info = Output::new("info", info, ninfo)?;
        let mut estimator = handle_ref(e.cast_const(), "estimator")?.handle.lock()?;
        let p = estimator.dims().ntheta;
        info.expect(p * p, "ntheta × ntheta of the plant")?;
        let f = estimator.information(theta)?;
        let values: Vec<f64> = (0..p)
            .flat_map(|i| (0..p).map(move |j| (i, j)))
            .map(|(i, j)| f[(i, j)])
            .collect();
        require_finite("info", &values)?;
        info.write(&values);
        Ok(())
    })
}

/// Identifiability of theta at `theta` (ntheta values) from the window: the scalars in `*out`,
/// and, each optional (`(NULL, 0)` to decline, else exactly the length given): the eigenvalues
/// of F ascending (`eigenvalues`, ntheta), the standard errors σ (F⁻¹)_ii^½ (`standard_errors`,
/// ntheta; the same numbers as `dmpc_estimator_standard_errors` where F is regular) and the
/// correlation matrix of σ² F⁻¹ (`correlation`, ntheta × ntheta row-major). A parameter with a
/// component in an unidentified direction has no finite standard error: its entry is −1 (a
/// standard error is never negative), and its row and column of `correlation` are 0 (its
/// diagonal too). Needs more residuals than parameters. A singular F is reported, not refused;
/// every output is finite.
///
/// # Safety
/// `e` NULL or a live estimator used by no other call; `out` NULL or a writable
/// `DmpcIdentifiability` with `struct_size` set; arrays NULL or of the given length.
#[no_mangle]
#[allow(clippy::too_many_arguments)]
pub unsafe extern "C" fn dmpc_estimator_diagnostics(
    e: *mut DmpcEstimator,
    theta: *const f64,
    ntheta: usize,
    out: *mut DmpcIdentifiability,
    eigenvalues: *mut f64,
    neigenvalues: usize,
    standard_errors: *mut f64,
    nstandard_errors: usize,
    correlation: *mut f64,
    ncorrelation: usize,
) -> DmpcStatus {
    call("dmpc_estimator_diagnostics", || unsafe {
        if out.is_null() {
            return Err(Failure::null("out"));
        }
        // SAFETY: non-NULL; struct_size is the first field of every layout.
        let size = out.cast::<usize>().read_unaligned();
        if !IDENTIFIABILITY_LAYOUTS.contains(&size) {
            return Err(Failure::invalid(format!(
                "out.struct_size is {size}, which is no released layout of DmpcIdentifiability \
                 (known: {IDENTIFIABILITY_LAYOUTS:?}): set it to sizeof(DmpcIdentifiability)"
            )));
        }
        let theta = input("theta", theta, ntheta)?;
        let eigenvalues = Output::optional("eigenvalues", eigenvalues, neigenvalues)?;
        let standard_errors =
            Output::optional("standard_errors", standard_errors, nstandard_errors)?;
        let correlation = Output::optional("correlation", correlation, ncorrelation)?;
        let mut estimator = handle_ref(e.cast_const(), "estimator")?.handle.lock()?;
        let p = estimator.dims().ntheta;
        for (o, n) in [
            (&eigenvalues, p),
            (&standard_errors, p),
            (&correlation, p * p),
        ] {
            if let Some(o) = o {
                o.expect(n, "ntheta (or ntheta × ntheta) of the plant")?;
            }
        }
        let d = estimator.diagnostics(theta)?;
        let scalars = DmpcIdentifiability {
            struct_size: size,
            ntheta: p,
            rank: d.rank,
            residual_count: d.residual_count,
            min_eigenvalue: d.min_eigenvalue,
            max_eigenvalue: d.max_eigenvalue,
            reciprocal_condition: d.reciprocal_condition,
            reciprocal_condition_phi: d.reciprocal_condition_phi,
            sigma2: d.sigma2,
        };
        // The C encoding of "no finite standard error" (Rust: +∞ and NaN correlations).
        let se: Vec<f64> = d
            .standard_errors
            .iter()
            .map(|s| if s.is_finite() { *s } else { -1.0 })
            .collect();
        let corr: Vec<f64> = (0..p)
            .flat_map(|i| (0..p).map(move |j| (i, j)))
            .map(|(i, j)| {
                if se[i] < 0.0 || se[j] < 0.0 {
                    0.0
                } else {
                    d.correlation[(i, j)]
                }
            })
            .collect();
        let scalar_values = [
            scalars.min_eigenvalue,
            scalars.max_eigenvalue,
            scalars.reciprocal_condition,
            scalars.reciprocal_condition_phi,
            scalars.sigma2,
        ];
        require_finite("out", &scalar_values)?;
        require_finite("eigenvalues", &d.eigenvalues)?;
        require_finite("standard_errors", &se)?;
        require_finite("correlation", &corr)?;
        if let Some(o) = eigenvalues {
            o.write(&d.eigenvalues);
        }
        if let Some(o) = standard_errors {
            o.write(&se);
        }
        if let Some(o) = correlation {
            o.write(&corr);
        }
        // SAFETY: `size` bytes of `*out` are writable (the caller's layout), a prefix of ours.
        std::ptr::copy_nonoverlapping(
            (&scalars as *const DmpcIdentifiability).cast::<u8>(),
            out.cast::<u8>(),
            size,
        );
        Ok(())
    })
}
