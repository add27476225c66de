//! `DmpcPlant`: a plant, its own current state, rollouts and their gradients (SPEC §2).

use std::ffi::{c_char, c_int, c_void};
use std::sync::Arc;

use crate::core::alloc::checked_size;
use crate::core::checkpoint::MemoryBudget;
use crate::core::plant::{Plant, Progress};
use crate::core::rollout::{
    check_step_finite, rollout_vjp_with, rollout_with, steps_of, Finiteness,
};
use crate::error::check_vector;
use crate::ffi::boundary::{
    call, call_create, call_void, give, handle_ref, in_callback, input, optional_input, out_handle,
    require_finite, string, take, write_out, write_string, Failure, FfiResult, Handle, Output,
};
use crate::ffi::status::DmpcStatus;
use crate::plants::{default_plant, plant_from_json};

/// A plant and its own current state. The state is created on first use (a fluid plant's
/// warm-up can take minutes: a caller may install a progress callback first).
pub(crate) struct PlantState {
    pub(crate) plant: Box<dyn Plant>,
    state: Option<Vec<f64>>,
}

impl PlantState {
    pub(crate) fn current_state(&mut self) -> FfiResult<&mut Vec<f64>> {
        if self.state.is_none() {
            self.state = Some(
                self.plant
                    .initial_state()
                    .map_err(|e| e.context("initial state"))?,
            );
        }
        Ok(self.state.as_mut().expect("just set"))
    }
}

/// Opaque plant handle. A `const DmpcPlant *` may be used from several threads at once (calls
/// are serialised on an internal lock); a `DmpcPlant *` argument needs exclusive access.
pub struct DmpcPlant {
    pub(crate) handle: Handle<PlantState>,
}

impl DmpcPlant {
    /// Wraps a Rust plant into a C handle (for Rust programs that hand their own plants to C
    /// code). Free it with `dmpc_plant_free`.
    pub fn into_raw(plant: Box<dyn Plant>) -> *mut DmpcPlant {
        Box::into_raw(Box::new(DmpcPlant {
            handle: Handle::new("plant", PlantState { plant, state: None }),
        }))
    }
}

/// The four dimensions of a plant.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct DmpcDims {
    /// State dimension; 0 for a static plant.
    pub nx: usize,
    /// Input dimension.
    pub nu: usize,
    /// Measurement dimension.
    pub ny: usize,
    /// Unknown-parameter (theta) dimension.
    pub ntheta: usize,
}

/// Progress of a long plant operation: `fraction` in [0, 1]. Return non-zero to continue, 0 to
/// cancel (the operation then fails with `DMPC_ERROR_CANCELLED`).
pub type DmpcProgressFn =
    Option<unsafe extern "C" fn(fraction: f64, user_data: *mut c_void) -> c_int>;

/// A C callback and its user data, called from the calling thread or a worker of the plant.
struct CProgress {
    callback: unsafe extern "C" fn(f64, *mut c_void) -> c_int,
    user_data: *mut c_void,
}

// SAFETY: the header documents that the callback and its user data must be usable from the
// thread that calls into the plant; the library never calls it concurrently for one plant.
unsafe impl Send for CProgress {}
// SAFETY: as above; the library only passes the pointer back to the callback.
unsafe impl Sync for CProgress {}

impl CProgress {
    fn report(&self, fraction: f64) -> bool {
        // SAFETY: the caller promised a valid function pointer and user data for the plant's life.
        in_callback(|| unsafe { (self.callback)(fraction, self.user_data) != 0 })
    }
}

/// A C progress callback as the library's [`Progress`] (None for a NULL callback); each call
/// runs under [`in_callback`], so re-entrant calls on busy handles fail instead of waiting.
pub(crate) fn progress_from_c(
    callback: DmpcProgressFn,
    user_data: *mut c_void,
) -> Option<Progress> {
    callback.map(|callback| {
        let c = CProgress {
            callback,
            user_data,
        };
        Arc::new(move |fraction: f64| c.report(fraction)) as Progress
    })
}

unsafe fn create(
    out: *mut *mut DmpcPlant,
    make: impl FnOnce() -> FfiResult<Box<dyn Plant>>,
) -> FfiResult<()> {
    // SAFETY: forwarded from the entry point's contract.
    let out = unsafe { out_handle(out, "out") }?;
    let plant = make()?;
    // SAFETY: `out` was checked non-NULL.
    unsafe {
        give(
            out,
            DmpcPlant {
                handle: Handle::new("plant", PlantState { plant, state: None }),
            },
        )
    };
    Ok(())
}

/// Builds a plant from a JSON config (SPEC §2–4; `"kind"` picks the plant). On success `*out`
/// owns a new plant (free it with `dmpc_plant_free`); on failure `*out` is set to NULL and the
/// message names the offending key (`DMPC_ERROR_CONFIG`). The plant's own state is initialised
/// on first use (`dmpc_plant_get_state`, `dmpc_plant_step`, a rollout from its current state).
///
/// Units of u, theta and y by plant kind (SI throughout):
/// - `"linear"`: the user's own units (x⁺ = A x + B u + w, y = C x + D u).
/// - `"beamline"`: inputs and parameters in the units of their key (quadrupole `k1` in 1/m²,
///   lengths and misalignments in m, angles in rad, energies in eV); outputs `sigma_*`, `mu_*`
///   in m (positions) or rad (angles), `cov_*` in m·rad.
/// - `"swimmer"`: u = gait coefficients [a_1..a_M, b_1..b_M] pitch in rad, [α_1..α_M,
///   β_1..β_M] heave in m; y = [P̄_thrust, P̄_osc] in W per metre of span (ρ = 1); theta the
///   rheology parameters in m²/s (or their natural logarithm for `log_*` paths).
///
/// Size limits (larger values are `DMPC_ERROR_CONFIG`, never an abort): swimmer `grid.nx`,
/// `grid.ny` ≤ 8192 and nx·ny ≤ 2^24 cells; `body.markers` ≤ 100000; `gait.modes` ≤ 1000;
/// solver steps per control step (periods_per_step / (frequency·dt)) ≤ 10^7; warm-up steps
/// ≤ 10^9; `threads` ≤ 1024. A buffer that still cannot be allocated is
/// `DMPC_ERROR_OUT_OF_MEMORY`.
///
/// # Safety
/// `config_json` must be NULL or a NUL-terminated UTF-8 string; `out` NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn dmpc_plant_create(
    config_json: *const c_char,
    out: *mut *mut DmpcPlant,
) -> DmpcStatus {
    call_create("dmpc_plant_create", || unsafe {
        create(out, || {
            let text = string("config_json", config_json)?;
            Ok(plant_from_json(text)?)
        })
    })
}

/// One of the paper's embedded plants: `"ipf"` (the IPF beamline), `"swimmer"` (the 256² foil),
/// `"swimmer-small"` (a coarse foil for tests). Ownership and failure as `dmpc_plant_create`.
///
/// # Safety
/// `name` must be NULL or a NUL-terminated string; `out` NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn dmpc_plant_create_default(
    name: *const c_char,
    out: *mut *mut DmpcPlant,
) -> DmpcStatus {
    call_create("dmpc_plant_create_default", || unsafe {
        create(out, || {
            let name = string("name", name)?;
            Ok(default_plant(name)?)
        })
    })
}

/// An independent copy of a plant (same config, theta-independent; its own current state,
/// copied). Useful for a "true" plant beside a model. Ownership as `dmpc_plant_create`.
///
/// # Safety
/// `p` must be NULL or a live plant; `out` NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn dmpc_plant_clone(
    p: *const DmpcPlant,
    out: *mut *mut DmpcPlant,
) -> DmpcStatus {
    call_create("dmpc_plant_clone", || unsafe {
        let out = out_handle(out, "out")?;
        let source = handle_ref(p, "plant")?.handle.lock()?;
        let copy = PlantState {
            plant: source.plant.clone_box(),
            state: source.state.clone(),
        };
        give(
            out,
            DmpcPlant {
                handle: Handle::new("plant", copy),
            },
        );
        Ok(())
    })
}

/// Frees a plant. NULL is a no-op. Controllers and estimators made from it own their own copies
/// and stay valid. Needs exclusive access (no call on `p` may be running).
///
/// # Safety
/// `p` must be NULL or a plant from `dmpc_plant_create*` not freed before.
#[no_mangle]
pub unsafe extern "C" fn dmpc_plant_free(p: *mut DmpcPlant) {
    call_void(|| unsafe { take(p) })
}

/// Writes the plant's dimensions `{nx, nu, ny, ntheta}` to `*out`. Thread-safe on a const handle.
///
/// # Safety
/// `p` must be NULL or a live plant; `out` NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn dmpc_plant_dims(p: *const DmpcPlant, out: *mut DmpcDims) -> DmpcStatus {
    call("dmpc_plant_dims", || unsafe {
        let dims = handle_ref(p, "plant")?.handle.lock()?.plant.dims();
        write_out(
            "out",
            out,
            DmpcDims {
                nx: dims.nx,
                nu: dims.nu,
                ny: dims.ny,
                ntheta: dims.ntheta,
            },
        )
    })
}

/// Copies the config's default input (nu values, SI units of the plant's inputs) into `u`,
/// which must hold exactly `nu` values. Thread-safe on a const handle.
///
/// # Safety
/// `p` must be NULL or a live plant; `u` NULL or `nu` writable doubles.
#[no_mangle]
pub unsafe extern "C" fn dmpc_plant_nominal_input(
    p: *const DmpcPlant,
    u: *mut f64,
    nu: usize,
) -> DmpcStatus {
    call("dmpc_plant_nominal_input", || unsafe {
        let u = Output::new("u", u, nu)?;
        let plant = handle_ref(p, "plant")?.handle.lock()?;
        u.expect(plant.plant.dims().nu, "nu of the plant")?;
        u.write(&plant.plant.nominal_input());
        Ok(())
    })
}

/// Copies the config's default theta (ntheta values) into `theta`, which must hold exactly
/// `ntheta` values. Thread-safe on a const handle.
///
/// # Safety
/// `p` must be NULL or a live plant; `theta` NULL or `ntheta` writable doubles.
#[no_mangle]
pub unsafe extern "C" fn dmpc_plant_nominal_theta(
    p: *const DmpcPlant,
    theta: *mut f64,
    ntheta: usize,
) -> DmpcStatus {
    call("dmpc_plant_nominal_theta", || unsafe {
        let theta = Output::new("theta", theta, ntheta)?;
        let plant = handle_ref(p, "plant")?.handle.lock()?;
        theta.expect(plant.plant.dims().ntheta, "ntheta of the plant")?;
        theta.write(&plant.plant.nominal_theta());
        Ok(())
    })
}

/// Copies the plant's own current state (nx values; layout: `dmpc_plant_state_layout`) into
/// `x`. The first use computes the initial state (any warm-up the config asks for). For a
/// static plant pass `(NULL, 0)`. Thread-safe on a const handle.
///
/// # Safety
/// `p` must be NULL or a live plant; `x` NULL or `nx` writable doubles.
#[no_mangle]
pub unsafe extern "C" fn dmpc_plant_get_state(
    p: *const DmpcPlant,
    x: *mut f64,
    nx: usize,
) -> DmpcStatus {
    call("dmpc_plant_get_state", || unsafe {
        let x = Output::new("x", x, nx)?;
        let mut plant = handle_ref(p, "plant")?.handle.lock()?;
        x.expect(plant.plant.dims().nx, "nx of the plant")?;
        let state = plant.current_state()?;
        require_finite("x", state)?;
        x.write(state);
        Ok(())
    })
}

/// Replaces the plant's own current state with `x` (exactly nx finite values; a round trip with
/// `dmpc_plant_get_state` is exact).
///
/// # Safety
/// `p` must be NULL or a live plant with no other call running on it; `x` NULL or `nx` doubles.
#[no_mangle]
pub unsafe extern "C" fn dmpc_plant_set_state(
    p: *mut DmpcPlant,
    x: *const f64,
    nx: usize,
) -> DmpcStatus {
    call("dmpc_plant_set_state", || unsafe {
        let x = input("x", x, nx)?;
        let mut plant = handle_ref(p.cast_const(), "plant")?.handle.lock()?;
        check_vector("x", x, plant.plant.dims().nx)?;
        plant.state = Some(x.to_vec());
        Ok(())
    })
}

/// Puts the plant back into its initial state (recomputed on next use, including warm-up).
///
/// # Safety
/// `p` must be NULL or a live plant with no other call running on it.
#[no_mangle]
pub unsafe extern "C" fn dmpc_plant_reset_state(p: *mut DmpcPlant) -> DmpcStatus {
    call("dmpc_plant_reset_state", || unsafe {
        handle_ref(p.cast_const(), "plant")?.handle.lock()?.state = None;
        Ok(())
    })
}

/// Advances the plant's own state by one control step with input `u` (nu values) and parameters
/// `theta` (ntheta values), writing the measurement y_t (ny values) to `y`. Use it as the "true"
/// plant of a closed loop. On failure neither the state nor `y` changes.
///
/// # Safety
/// `p` must be NULL or a live plant with no other call running on it; each array NULL or of the
/// given length.
#[no_mangle]
pub unsafe extern "C" fn dmpc_plant_step(
    p: *mut DmpcPlant,
    u: *const f64,
    nu: usize,
    theta: *const f64,
    ntheta: usize,
    y: *mut f64,
    ny: usize,
) -> DmpcStatus {
    call("dmpc_plant_step", || unsafe {
        let u = input("u", u, nu)?;
        let theta = input("theta", theta, ntheta)?;
        let y = Output::new("y", y, ny)?;
        let mut guard = handle_ref(p.cast_const(), "plant")?.handle.lock()?;
        let dims = guard.plant.dims();
        check_vector("u", u, dims.nu)?;
        check_vector("theta", theta, dims.ntheta)?;
        y.expect(dims.ny, "ny of the plant")?;
        let x = guard.current_state()?.clone();
        let mut x_next = vec![0.0; dims.nx];
        let mut y_now = vec![0.0; dims.ny];
        guard.plant.step(&x, u, theta, &mut x_next, &mut y_now)?;
        check_step_finite("plant", 0, "y", &y_now)?;
        check_step_finite("plant", 0, "x_next", &x_next)?;
        guard.state = Some(x_next);
        y.write(&y_now);
        Ok(())
    })
}

/// A pure rollout: from x_0 (`x0`, nx values; NULL means the plant's current state, which is not
/// changed) and `u_seq` (steps × nu values, row-major; steps = nu_seq / nu ≥ 1), writes the
/// outputs y_0..y_{steps-1} (steps × ny values, row-major) to `y_seq` and x_steps to `x_final`
/// (nx values; `(NULL, 0)` if not wanted). Outputs are written only on success. Thread-safe on
/// a const handle.
///
/// # Safety
/// `p` must be NULL or a live plant; each array NULL or of the given length.
#[no_mangle]
pub unsafe extern "C" fn dmpc_rollout(
    p: *const DmpcPlant,
    x0: *const f64,
    nx0: usize,
    u_seq: *const f64,
    nu_seq: usize,
    theta: *const f64,
    ntheta: usize,
    y_seq: *mut f64,
    ny_seq: usize,
    x_final: *mut f64,
    nx_final: usize,
) -> DmpcStatus {
    call("dmpc_rollout", || unsafe {
        let x0 = optional_input("x0", x0, nx0)?;
        let u_seq = input("u_seq", u_seq, nu_seq)?;
        let theta = input("theta", theta, ntheta)?;
        let y_seq = Output::new("y_seq", y_seq, ny_seq)?;
        let x_final = Output::optional("x_final", x_final, nx_final)?;
        let mut guard = handle_ref(p, "plant")?.handle.lock()?;
        let dims = guard.plant.dims();
        let steps = steps_of(dims, u_seq)?;
        y_seq.expect(checked_size("y_seq", steps, dims.ny)?, "steps × ny")?;
        if let Some(x_final) = &x_final {
            x_final.expect(dims.nx, "nx of the plant")?;
        }
        let x0 = match x0 {
            Some(x0) => x0.to_vec(),
            None => guard.current_state()?.clone(),
        };
        let trajectory = rollout_with(
            guard.plant.as_mut(),
            &x0,
            u_seq,
            theta,
            Finiteness::Required,
        )?;
        y_seq.write(&trajectory.y);
        if let Some(x_final) = x_final {
            x_final.write(&trajectory.x_final);
        }
        Ok(())
    })
}

/// The reverse-mode derivative (VJP) of `dmpc_rollout` at (x0, u_seq, theta): given the output
/// cotangent `y_bar` (steps × ny) and optionally `x_final_bar` (nx; `(NULL, 0)` = zero), writes
/// ū (`u_bar`, steps × nu), θ̄ (`theta_bar`, ntheta) and x̄_0 (`x0_bar`, nx). Each output may be
/// `(NULL, 0)` if not wanted. `x0` NULL means the plant's current state. Exact to the discrete
/// forward computation (no finite differences); long rollouts are checkpointed (O(√steps)
/// stored states). Thread-safe on a const handle.
///
/// # Safety
/// `p` must be NULL or a live plant; each array NULL or of the given length.
#[no_mangle]
pub unsafe extern "C" fn dmpc_gradient(
    p: *const DmpcPlant,
    x0: *const f64,
    nx0: usize,
    u_seq: *const f64,
    nu_seq: usize,
    theta: *const f64,
    ntheta: usize,
    y_bar: *const f64,
    ny_bar: usize,
    x_final_bar: *const f64,
    nxf_bar: usize,
    u_bar: *mut f64,
    nu_bar: usize,
    theta_bar: *mut f64,
    ntheta_bar: usize,
    x0_bar: *mut f64,
    nx0_bar: usize,
) -> DmpcStatus {
    call("dmpc_gradient", || unsafe {
        let x0 = optional_input("x0", x0, nx0)?;
        let u_seq = input("u_seq", u_seq, nu_seq)?;
        let theta = input("theta", theta, ntheta)?;
        let y_bar = input("y_bar", y_bar, ny_bar)?;
        let x_final_bar = optional_input("x_final_bar", x_final_bar, nxf_bar)?;
        let u_bar = Output::optional("u_bar", u_bar, nu_bar)?;
        let theta_bar = Output::optional("theta_bar", theta_bar, ntheta_bar)?;
        let x0_bar = Output::optional("x0_bar", x0_bar, nx0_bar)?;
        let mut guard = handle_ref(p, "plant")?.handle.lock()?;
        let dims = guard.plant.dims();
        steps_of(dims, u_seq)?;
        for (out, expected, why) in [
            (&u_bar, u_seq.len(), "steps × nu"),
            (&theta_bar, dims.ntheta, "ntheta of the plant"),
            (&x0_bar, dims.nx, "nx of the plant"),
        ] {
            if let Some(out) = out {
                out.expect(expected, why)?;
            }
        }
        let x0 = match x0 {
            Some(x0) => x0.to_vec(),
            None => guard.current_state()?.clone(),
        };
        let gradient = rollout_vjp_with(
            guard.plant.as_mut(),
            &x0,
            u_seq,
            theta,
            y_bar,
            x_final_bar,
            MemoryBudget::Auto,
            Finiteness::Required,
        )?;
        for (out, values) in [
            (u_bar, &gradient.u_bar),
            (theta_bar, &gradient.theta_bar),
            (x0_bar, &gradient.x0_bar),
        ] {
            if let Some(out) = out {
                out.write(values);
            }
        }
        Ok(())
    })
}

/// Installs (callback non-NULL) or removes (NULL) a progress/cancel callback for long plant
/// operations (a fluid control step, a warm-up).
///
/// - Thread: it runs on the thread that made the call or, for a plant with worker threads (the
///   swimmer), on one of the plant's workers; never concurrently for one plant. `user_data` must
///   be usable from those threads.
/// - Re-entry: from inside the callback, a `dmpc_*` call on a handle that is busy (the one whose
///   operation invoked it, or one in use on another thread) fails at once with
///   `DMPC_ERROR_INVALID_ARGUMENT` instead of waiting, so a callback can never deadlock; calls on
///   idle handles work as usual.
/// - Inheritance: controllers and estimators created afterwards from this plant inherit it (they
///   copy the plant). `user_data` is passed back unchanged and must stay valid while any of them
///   may call it.
///
/// # Safety
/// `p` must be NULL or a live plant with no other call running on it; `callback` NULL or a valid
/// function.
#[no_mangle]
pub unsafe extern "C" fn dmpc_plant_set_progress(
    p: *mut DmpcPlant,
    callback: DmpcProgressFn,
    user_data: *mut c_void,
) -> DmpcStatus {
    call("dmpc_plant_set_progress", || unsafe {
        let mut guard = handle_ref(p.cast_const(), "plant")?.handle.lock()?;
        guard
            .plant
            .set_progress(progress_from_c(callback, user_data));
        Ok(())
    })
}

/// Copies a human-readable description of the state vector's layout (which index means what)
/// into `buf` (truncated, NUL-terminated when `len > 0`) and stores its full length in bytes
/// (without the NUL) in `*length`. `(NULL, 0)` asks for the length only. Thread-safe on a const
/// handle.
///
/// # Safety
/// `p` must be NULL or a live plant; `buf` NULL or `len` writable bytes; `length` NULL or
/// writable.
#[no_mangle]
pub unsafe extern "C" fn dmpc_plant_state_layout(
    p: *const DmpcPlant,
    buf: *mut c_char,
    len: usize,
    length: *mut usize,
) -> DmpcStatus {
    call("dmpc_plant_state_layout", || unsafe {
        if length.is_null() {
            return Err(Failure::null("length"));
        }
        if buf.is_null() && len > 0 {
            return Err(Failure::new(
                DmpcStatus::DMPC_ERROR_NULL_POINTER,
                format!("buf is NULL but its length is {len} (pass NULL only with length 0)"),
            ));
        }
        let layout = handle_ref(p, "plant")?.handle.lock()?.plant.state_layout();
        let n = write_string(&layout, buf, len);
        write_out("length", length, n)
    })
}

/// Copies a human-readable description of the outputs (their names in order, with units)
/// into `buf` (truncated, NUL-terminated when `len > 0`) and stores its full length in bytes
/// (without the NUL) in `*length`. `(NULL, 0)` asks for the length only. Thread-safe on a const
/// handle.
///
/// # Safety
/// `p` must be NULL or a live plant; `buf` NULL or `len` writable bytes; `length` NULL or
/// writable.
#[no_mangle]
pub unsafe extern "C" fn dmpc_plant_output_layout(
    p: *const DmpcPlant,
    buf: *mut c_char,
    len: usize,
    length: *mut usize,
) -> DmpcStatus {
    call("dmpc_plant_output_layout", || unsafe {
        if length.is_null() {
            return Err(Failure::null("length"));
        }
        if buf.is_null() && len > 0 {
            return Err(Failure::new(
                DmpcStatus::DMPC_ERROR_NULL_POINTER,
                format!("buf is NULL but its length is {len} (pass NULL only with length 0)"),
            ));
        }
        let layout = handle_ref(p, "plant")?.handle.lock()?.plant.output_layout();
        let n = write_string(&layout, buf, len);
        write_out("length", length, n)
    })
}
