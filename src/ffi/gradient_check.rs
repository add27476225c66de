//! `dmpc_plant_check_gradient`: any plant's VJP against central differences of its rollout (and
//! its JVP), through [`crate::core::gradient_check`].

use crate::core::gradient_check::{check_gradient, ArgumentCheck, GradientCheckOptions};
use crate::ffi::boundary::{call, check_struct_size, handle_ref, optional_input, Failure};
use crate::ffi::plant::DmpcPlant;
use crate::ffi::status::DmpcStatus;

/// What `dmpc_plant_check_gradient` found: the worst relative error, over its random directions,
/// of the plant's VJP of a rollout against central differences of that rollout (`*_error`) and
/// against the plant's JVP (`*_jvp_error`, the dot-product identity), per argument. A correct VJP
/// gives ≲ 1e-8 (the tolerance to use: 1e-7); a wrong one (a transposed block, a missing term)
/// gives errors of order 0.01–1. An empty argument (nx = 0, ntheta = 0) reports 0. The caller sets
/// `struct_size = sizeof(DmpcGradientCheck)`; every other field is written on success.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DmpcGradientCheck {
    /// `sizeof(DmpcGradientCheck)`, set by the caller.
    pub struct_size: usize,
    /// VJP vs central differences along random directions in the inputs u_0..u_{n-1}.
    pub u_error: f64,
    /// VJP vs central differences along random directions in theta.
    pub theta_error: f64,
    /// VJP vs central differences along random directions in x_0.
    pub x0_error: f64,
    /// 1 if the plant has a JVP and the `*_jvp_error` fields were computed, else 0.
    pub has_jvp: u32,
    /// VJP vs JVP in u (NaN when `has_jvp` is 0).
    pub u_jvp_error: f64,
    /// VJP vs JVP in theta (NaN when `has_jvp` is 0).
    pub theta_jvp_error: f64,
    /// VJP vs JVP in x_0 (NaN when `has_jvp` is 0).
    pub x0_jvp_error: f64,
    /// The largest of the errors above.
    pub max_error: f64,
    /// Random directions tried per argument.
    pub directions: usize,
    /// The finite-difference step, relative to each entry's magnitude (1 for zero entries).
    pub relative_step: f64,
}

/// Checks the plant's reverse-mode rule over a `steps`-step rollout from `x0` (nx values; NULL:
/// the plant's current state) with inputs `u_seq` (steps × nu; `(NULL, 0)`: the nominal input at
/// every step) and `theta` (ntheta; `(NULL, 0)`: the nominal theta). Random output cotangents and
/// directions come from `seed` (same seed, same check). Works on every plant, built-in or made of
/// callbacks; costs 12 rollouts and one gradient per direction (3 directions), plus the JVPs.
/// Fails only if the plant fails (its status and message); the verdict is in `*out`.
///
/// # Safety
/// `p` NULL or a live plant; arrays NULL or of the given length; `out` NULL or a writable
/// `DmpcGradientCheck` with `struct_size` set.
#[no_mangle]
pub unsafe extern "C" fn dmpc_plant_check_gradient(
    p: *const DmpcPlant,
    x0: *const f64,
    nx0: usize,
    u_seq: *const f64,
    nu_seq: usize,
    theta: *const f64,
    ntheta: usize,
    steps: usize,
    seed: u64,
    out: *mut DmpcGradientCheck,
) -> DmpcStatus {
    call("dmpc_plant_check_gradient", || unsafe {
        if out.is_null() {
            return Err(Failure::null("out"));
        }
        check_struct_size(
            "out",
            (*out).struct_size,
            std::mem::size_of::<DmpcGradientCheck>(),
            "sizeof(DmpcGradientCheck)",
        )?;
        let x0 = optional_input("x0", x0, nx0)?;
        let u_seq = optional_input("u_seq", u_seq, nu_seq)?;
        let theta = optional_input("theta", theta, ntheta)?;
        let mut guard = handle_ref(p, "plant")?.handle.lock()?;
        let dims = guard.plant.dims();
        if steps == 0 {
            return Err(Failure::invalid("steps is 0"));
        }
        let u_seq = match u_seq {
            Some(u) => {
                if u.len() != steps.saturating_mul(dims.nu) {
                    return Err(Failure::new(
                        DmpcStatus::DMPC_ERROR_LENGTH_MISMATCH,
                        format!(
                            "u_seq has {} values, expected steps × nu = {steps} × {}",
                            u.len(),
                            dims.nu
                        ),
                    ));
                }
                u.to_vec()
            }
            None => {
                let nominal = guard.plant.nominal_input();
                if steps > isize::MAX as usize / 8 / nominal.len().max(1) {
                    return Err(Failure::invalid(format!(
                        "steps = {steps} is impossibly large"
                    )));
                }
                nominal.repeat(steps)
            }
        };
        let theta = match theta {
            Some(theta) => theta.to_vec(),
            None => guard.plant.nominal_theta(),
        };
        let x0 = match x0 {
            Some(x0) => x0.to_vec(),
            None => guard.current_state()?.clone(),
        };
        let options = GradientCheckOptions {
            seed,
            ..GradientCheckOptions::default()
        };
        let check = check_gradient(guard.plant.as_mut(), &x0, &u_seq, &theta, &options)?;
        let jvp = |a: ArgumentCheck| a.vjp_vs_jvp.unwrap_or(f64::NAN);
        out.write(DmpcGradientCheck {
            struct_size: std::mem::size_of::<DmpcGradientCheck>(),
            u_error: check.u.vjp_vs_differences,
            theta_error: check.theta.vjp_vs_differences,
            x0_error: check.x0.vjp_vs_differences,
            has_jvp: u32::from(check.has_jvp),
            u_jvp_error: jvp(check.u),
            theta_jvp_error: jvp(check.theta),
            x0_jvp_error: jvp(check.x0),
            max_error: check.worst(),
            directions: check.directions,
            relative_step: options.relative_step,
        });
        Ok(())
    })
}
