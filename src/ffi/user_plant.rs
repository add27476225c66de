//! `dmpc_plant_create_callbacks`: a `DmpcPlant` whose step and derivatives are the caller's C
//! functions (issue 16). Pointer checks and conversions only; the plant is
//! [`crate::user_plant::CallbackPlant`].

use std::ffi::{c_char, c_int, c_void, CStr};

use crate::core::plant::Dims;
use crate::ffi::boundary::{
    call, call_create, call_void, check_struct_size, input, out_handle, write_out, Failure,
    FfiResult,
};
use crate::ffi::plant::DmpcPlant;
use crate::ffi::status::DmpcStatus;
use crate::user_plant::{validate_dims, CallbackPlant, Callbacks, Description, Names};

/// One control step of a user plant: from `x` (nx values; not read when nx = 0), `u` (nu) and
/// `theta` (ntheta), write x_{t+1} to `x_next` (nx) and the measurement y_t to `y` (ny). Every
/// output entry must be written (the library fills them with NaN before the call and rejects any
/// non-finite value). Return 0 on success, anything else on failure (optionally after
/// `dmpc_callback_error`).
pub type DmpcPlantStepFn = Option<
    unsafe extern "C" fn(
        x: *const f64,
        u: *const f64,
        theta: *const f64,
        x_next: *mut f64,
        y: *mut f64,
        user_data: *mut c_void,
    ) -> c_int,
>;

/// The reverse-mode rule (VJP) of the step at (`x`, `u`, `theta`): from the cotangents
/// `x_next_bar` (nx) and `y_bar` (ny), write x̄ = (∂x_{t+1}/∂x)ᵀ x̄_{t+1} + (∂y/∂x)ᵀ ȳ to `x_bar`
/// (nx), the same with respect to u to `u_bar` (nu) and to theta to `theta_bar` (ntheta).
/// Overwrite, never accumulate: the library sums over steps. Exact to the forward step (check it
/// with `dmpc_plant_check_gradient`). Returns as `DmpcPlantStepFn`.
pub type DmpcPlantStepVjpFn = Option<
    unsafe extern "C" fn(
        x: *const f64,
        u: *const f64,
        theta: *const f64,
        x_next_bar: *const f64,
        y_bar: *const f64,
        x_bar: *mut f64,
        u_bar: *mut f64,
        theta_bar: *mut f64,
        user_data: *mut c_void,
    ) -> c_int,
>;

/// The forward-mode rule (JVP) of the step, optional: along the tangent (`x_dot`, `u_dot`,
/// `theta_dot`) write ẋ_{t+1} to `x_next_dot` (nx) and ẏ_t to `y_dot` (ny). Used by the estimator's
/// Jacobian when ntheta < ny and by the gradient checker's dot-product test. Returns as
/// `DmpcPlantStepFn`.
pub type DmpcPlantStepJvpFn = Option<
    unsafe extern "C" fn(
        x: *const f64,
        u: *const f64,
        theta: *const f64,
        x_dot: *const f64,
        u_dot: *const f64,
        theta_dot: *const f64,
        x_next_dot: *mut f64,
        y_dot: *mut f64,
        user_data: *mut c_void,
    ) -> c_int,
>;

/// An independent deep copy of `user_data` for a copy of the plant (`dmpc_plant_clone`, and the
/// copy every controller and estimator makes), or NULL if it cannot be made (that copy's
/// callbacks then fail with `DMPC_ERROR_CALLBACK`). Called from the thread making the copy,
/// never while a callback runs on `user_data`.
pub type DmpcCloneUserDataFn = Option<unsafe extern "C" fn(user_data: *mut c_void) -> *mut c_void>;

/// Releases a `user_data` when the last plant using it is freed (the original and every copy
/// made with `clone_user_data` own theirs; copies made without it share the original's).
pub type DmpcFreeUserDataFn = Option<unsafe extern "C" fn(user_data: *mut c_void)>;

/// A user-defined plant: its dimensions, its step and reverse-mode rule as C functions, and
/// optional defaults and names. Fill it with `dmpc_plant_callbacks_default` (which sets
/// `struct_size` and leaves every optional field NULL), set the fields, and pass it to
/// `dmpc_plant_create_callbacks`.
///
/// The callback contract:
/// - **Thread.** Every callback runs on the thread that called the `dmpc_*` function using the
///   plant (or a controller or estimator made from it). One `user_data` is never entered by two
///   threads at once: the library serialises calls on it. To run copies in parallel (two
///   controllers on two threads), give `clone_user_data`: each copy then has its own.
/// - **When.** `step` for every simulated step (rollouts, every loss evaluation of a solve,
///   `dmpc_plant_step`); `step_vjp` for every step of a reverse sweep (gradients, with states
///   recomputed by `step` where checkpointing dropped them); `step_jvp` (if given) for Jacobians
///   and checks. The library keeps no tape: each call gets its full primal point.
/// - **No re-entry.** A callback must not call back into a handle that is running it (the
///   plant, or the controller or estimator using a copy of it), nor into a plant that shares its
///   `user_data`: such a call fails at once with `DMPC_ERROR_INVALID_ARGUMENT` ("re-entrant
///   call"), never deadlocks. Other handles may be used freely.
/// - **Failure.** Return non-zero; before returning, a callback may call
///   `dmpc_callback_error("why")`. The library call fails with `DMPC_ERROR_CALLBACK` and a message
///   naming the callback, the step ("rollout step 17: step callback returned 1: why") and the
///   call. Nothing is written to the caller's outputs.
/// - **Values.** A callback that writes NaN or ±Inf, or leaves an entry unwritten, fails the call
///   with `DMPC_ERROR_NON_FINITE` naming the output, its index (and name, if given) and the step.
/// - **Progress.** A progress callback installed with `dmpc_plant_set_progress` is asked (with
///   fraction 0) before every callback call; returning 0 cancels with `DMPC_ERROR_CANCELLED`.
/// - **Lifetime.** On success the plant owns `user_data` (released with `free_user_data`, if
///   given, when the last plant using it is freed); on failure the caller still owns it. The
///   functions and `user_data` must stay valid while the plant or any copy lives.
///
/// The optional arrays are copied at creation (the caller may free them afterwards).
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct DmpcPlantCallbacks {
    /// `sizeof(DmpcPlantCallbacks)`, set by `dmpc_plant_callbacks_default`.
    pub struct_size: usize,
    /// State dimension; 0 for a static plant (y_t = h(u_t; theta)).
    pub nx: usize,
    /// Input dimension (≥ 1).
    pub nu: usize,
    /// Measurement dimension (≥ 1).
    pub ny: usize,
    /// Unknown-parameter (theta) dimension (may be 0).
    pub ntheta: usize,
    /// The step (required).
    pub step: DmpcPlantStepFn,
    /// Its reverse-mode rule (required).
    pub step_vjp: DmpcPlantStepVjpFn,
    /// Its forward-mode rule (optional, NULL if none).
    pub step_jvp: DmpcPlantStepJvpFn,
    /// Deep copy of `user_data` for plant copies (optional; needs `free_user_data`).
    pub clone_user_data: DmpcCloneUserDataFn,
    /// Releases `user_data` (optional: NULL leaves it to the caller).
    pub free_user_data: DmpcFreeUserDataFn,
    /// Passed to every callback unchanged.
    pub user_data: *mut c_void,
    /// Default input, nu values (NULL: zeros); `dmpc_plant_nominal_input`.
    pub nominal_input: *const f64,
    /// Default theta, ntheta values (NULL: zeros); `dmpc_plant_nominal_theta`.
    pub nominal_theta: *const f64,
    /// The plant's initial state, nx values (NULL: zeros); `dmpc_plant_get_state` starts here.
    pub initial_state: *const f64,
    /// Names of the nu inputs (NULL: none), used in messages.
    pub input_names: *const *const c_char,
    /// Names of the ny outputs (NULL: none), used in messages.
    pub output_names: *const *const c_char,
    /// Names of the ntheta parameters (NULL: none), used in messages.
    pub parameter_names: *const *const c_char,
    /// Names of the nx state entries (NULL: none): messages and `dmpc_plant_state_layout`.
    pub state_names: *const *const c_char,
}

impl Default for DmpcPlantCallbacks {
    fn default() -> Self {
        DmpcPlantCallbacks {
            struct_size: std::mem::size_of::<DmpcPlantCallbacks>(),
            nx: 0,
            nu: 0,
            ny: 0,
            ntheta: 0,
            step: None,
            step_vjp: None,
            step_jvp: None,
            clone_user_data: None,
            free_user_data: None,
            user_data: std::ptr::null_mut(),
            nominal_input: std::ptr::null(),
            nominal_theta: std::ptr::null(),
            initial_state: std::ptr::null(),
            input_names: std::ptr::null(),
            output_names: std::ptr::null(),
            parameter_names: std::ptr::null(),
            state_names: std::ptr::null(),
        }
    }
}

/// Fills `*callbacks` with zero dims, NULL pointers and `struct_size`.
///
/// # Safety
/// `callbacks` must be NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn dmpc_plant_callbacks_default(
    callbacks: *mut DmpcPlantCallbacks,
) -> DmpcStatus {
    call("dmpc_plant_callbacks_default", || unsafe {
        write_out("callbacks", callbacks, DmpcPlantCallbacks::default())
    })
}

/// `len` strings from a NULL or `len`-entry array of NUL-terminated UTF-8 strings.
///
/// # Safety
/// `names` must be NULL or point to `len` pointers, each NULL or a NUL-terminated string.
unsafe fn read_names(
    what: &str,
    names: *const *const c_char,
    len: usize,
) -> FfiResult<Vec<String>> {
    if names.is_null() {
        return Ok(Vec::new());
    }
    // SAFETY: the caller's contract; `input` checks alignment and size.
    let pointers = unsafe { input(what, names, len) }?;
    pointers
        .iter()
        .enumerate()
        .map(|(i, &p)| {
            if p.is_null() {
                return Err(Failure::null(&format!("{what}[{i}]")));
            }
            // SAFETY: non-NULL and NUL-terminated per the caller's contract.
            unsafe { CStr::from_ptr(p) }
                .to_str()
                .map(str::to_string)
                .map_err(|e| Failure::invalid(format!("{what}[{i}] is not valid UTF-8: {e}")))
        })
        .collect()
}

/// A default vector: `len` values from `ptr`, or zeros when `ptr` is NULL.
///
/// # Safety
/// `ptr` must be NULL or point to `len` readable doubles.
unsafe fn read_default(what: &str, ptr: *const f64, len: usize) -> FfiResult<Vec<f64>> {
    if ptr.is_null() {
        return Ok(vec![0.0; len]);
    }
    // SAFETY: the caller's contract.
    Ok(unsafe { input(what, ptr, len) }?.to_vec())
}

/// Builds a plant from user callbacks (see `DmpcPlantCallbacks` for the contract). The result is
/// an ordinary plant: rollouts, gradients, controllers, estimators and clones all work on it.
/// Checks: `struct_size`, `step` and `step_vjp` non-NULL, nu ≥ 1, ny ≥ 1, no dimension above
/// 2^26, finite defaults, names valid UTF-8, `clone_user_data` only with `free_user_data`. On
/// success `*out` owns the plant (free with `dmpc_plant_free`) and `user_data`; on failure `*out`
/// is NULL and the caller keeps `user_data`.
///
/// # Safety
/// `callbacks` NULL or a `DmpcPlantCallbacks` of at least `struct_size` bytes whose pointers
/// honour its documentation; `out` NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn dmpc_plant_create_callbacks(
    callbacks: *const DmpcPlantCallbacks,
    out: *mut *mut DmpcPlant,
) -> DmpcStatus {
    call_create("dmpc_plant_create_callbacks", || unsafe {
        let out = out_handle(out, "out")?;
        if callbacks.is_null() {
            return Err(Failure::null("callbacks"));
        }
        // SAFETY: non-NULL; struct_size is the first field of every version of the struct.
        let size = (*callbacks).struct_size;
        check_struct_size(
            "callbacks",
            size,
            std::mem::size_of::<DmpcPlantCallbacks>(),
            "dmpc_plant_callbacks_default",
        )?;
        // SAFETY: the caller's struct has this library's size; every field is plain data.
        let c = callbacks.read();
        let step = c.step.ok_or_else(|| Failure::null("callbacks.step"))?;
        let step_vjp = c
            .step_vjp
            .ok_or_else(|| Failure::null("callbacks.step_vjp"))?;
        let dims = Dims {
            nx: c.nx,
            nu: c.nu,
            ny: c.ny,
            ntheta: c.ntheta,
        };
        // Dims first: the arrays below are read, and allocated, with these lengths.
        validate_dims(dims).map_err(|e| e.context("callbacks"))?;
        let description = Description {
            dims,
            nominal_input: read_default("callbacks.nominal_input", c.nominal_input, dims.nu)?,
            nominal_theta: read_default("callbacks.nominal_theta", c.nominal_theta, dims.ntheta)?,
            initial_state: read_default("callbacks.initial_state", c.initial_state, dims.nx)?,
            names: Names {
                inputs: read_names("callbacks.input_names", c.input_names, dims.nu)?,
                outputs: read_names("callbacks.output_names", c.output_names, dims.ny)?,
                parameters: read_names(
                    "callbacks.parameter_names",
                    c.parameter_names,
                    dims.ntheta,
                )?,
                states: read_names("callbacks.state_names", c.state_names, dims.nx)?,
            },
        };
        let plant = CallbackPlant::new(
            Callbacks {
                step,
                step_vjp,
                step_jvp: c.step_jvp,
                clone_user_data: c.clone_user_data,
                free_user_data: c.free_user_data,
            },
            description,
            c.user_data,
        )
        .map_err(|e| e.context("callbacks"))?;
        *out = DmpcPlant::into_raw(Box::new(plant));
        Ok(())
    })
}

/// Called by a user callback before it returns non-zero: `message` (NUL-terminated UTF-8, copied;
/// NULL clears it) becomes part of the failing call's error message. Affects only the calling
/// thread, i.e. the call the callback is running in; the last message wins. Never fails.
///
/// # Safety
/// `message` must be NULL or a NUL-terminated string.
#[no_mangle]
pub unsafe extern "C" fn dmpc_callback_error(message: *const c_char) {
    call_void(|| {
        if message.is_null() {
            crate::user_plant::clear_callback_message();
        } else {
            // SAFETY: non-NULL and NUL-terminated per the caller's contract.
            let text = unsafe { CStr::from_ptr(message) }.to_string_lossy();
            crate::user_plant::set_callback_message(&text);
        }
    })
}
