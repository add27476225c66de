//! The C ABI called from Rust: it must give exactly what the Rust API gives (the layer is thin),
//! reject every bad pointer, length and number with the right status and a message naming the
//! problem, keep the last error per thread, and turn a panic into DMPC_ERROR_PANIC that poisons
//! only the handle it happened on.

use std::ffi::{c_char, c_int, c_void, CStr, CString};
use std::ptr::{null, null_mut};
use std::sync::Arc;

use diffmpc::control::estimation::{Estimator, EstimatorOptions, EstimatorSolver};
use diffmpc::control::mpc::{Mpc, MpcOptions, MpcSolver};
use diffmpc::control::objective::Objective;
use diffmpc::core::checkpoint::MemoryBudget;
use diffmpc::core::plant::{Dims, Plant, Progress};
use diffmpc::core::rollout::{rollout, rollout_vjp};
use diffmpc::error::{Error, Result};
use diffmpc::ffi::boundary::{dmpc_last_error_message, last_error};
use diffmpc::ffi::estimator::*;
use diffmpc::ffi::mpc::*;
use diffmpc::ffi::plant::*;
use diffmpc::ffi::status::*;
use diffmpc::plants::plant_from_json;

use DmpcStatus::*;

/// x⁺ = A x + B u, y = C x; theta = (A[1][1], B[1][0]). Stable, two inputs, two outputs.
const LINEAR: &str = r#"{"kind": "linear",
  "A": [[1.0, 0.1], [-0.2, 0.9]], "B": [[0.0, 0.05], [0.1, 0.02]], "C": [[1.0, 0.0], [0.3, 1.0]],
  "x0": [1.0, -0.5], "parameters": ["A.1.1", "B.1.0"]}"#;

fn plant() -> *mut DmpcPlant {
    let config = CString::new(LINEAR).unwrap();
    let mut p = null_mut();
    assert_eq!(
        unsafe { dmpc_plant_create(config.as_ptr(), &mut p) },
        DMPC_OK
    );
    assert!(!p.is_null());
    p
}

/// Deterministic, non-symmetric values (no zeros, no repeated entries).
fn values(n: usize, seed: f64) -> Vec<f64> {
    (0..n)
        .map(|i| ((i as f64 + 1.0) * 0.7548776662 + seed).sin() * 0.8 + 0.05)
        .collect()
}

fn expect_error(status: DmpcStatus, expected: DmpcStatus, needle: &str) {
    assert_eq!(status, expected, "message: {}", last_error());
    let message = last_error();
    assert!(
        message.contains(needle),
        "message {message:?} does not name {needle:?}"
    );
}

#[test]
fn rollout_through_the_abi_equals_the_rust_rollout() {
    let p = plant();
    let (u, theta) = (values(6, 0.3), vec![0.85, 0.12]);
    let x0 = [0.4, -0.2];
    let (mut y, mut xf) = (vec![0.0; 6], vec![0.0; 2]);
    let status = unsafe {
        dmpc_rollout(
            p,
            x0.as_ptr(),
            2,
            u.as_ptr(),
            6,
            theta.as_ptr(),
            2,
            y.as_mut_ptr(),
            6,
            xf.as_mut_ptr(),
            2,
        )
    };
    assert_eq!(status, DMPC_OK, "{}", last_error());
    let mut reference = plant_from_json(LINEAR).unwrap();
    let expected = rollout(reference.as_mut(), &x0, &u, &theta).unwrap();
    assert_eq!(y, expected.y);
    assert_eq!(xf, expected.x_final);
    // x0 = NULL starts from the plant's own state (the config's x0) and leaves it unchanged.
    let mut y_own = vec![0.0; 6];
    let status = unsafe {
        dmpc_rollout(
            p,
            null(),
            0,
            u.as_ptr(),
            6,
            theta.as_ptr(),
            2,
            y_own.as_mut_ptr(),
            6,
            null_mut(),
            0,
        )
    };
    assert_eq!(status, DMPC_OK, "{}", last_error());
    let from_config = rollout(reference.as_mut(), &[1.0, -0.5], &u, &theta).unwrap();
    assert_eq!(y_own, from_config.y);
    unsafe { dmpc_plant_free(p) };
}

#[test]
fn gradient_through_the_abi_equals_the_rust_vjp() {
    let p = plant();
    let (u, theta, x0) = (values(8, 0.1), vec![0.87, 0.09], [0.3, 0.6]);
    let (y_bar, xf_bar) = (values(8, 1.7), [0.25, -0.4]);
    let (mut u_bar, mut theta_bar, mut x0_bar) = (vec![0.0; 8], vec![0.0; 2], vec![0.0; 2]);
    let status = unsafe {
        dmpc_gradient(
            p,
            x0.as_ptr(),
            2,
            u.as_ptr(),
            8,
            theta.as_ptr(),
            2,
            y_bar.as_ptr(),
            8,
            xf_bar.as_ptr(),
            2,
            u_bar.as_mut_ptr(),
            8,
            theta_bar.as_mut_ptr(),
            2,
            x0_bar.as_mut_ptr(),
            2,
        )
    };
    assert_eq!(status, DMPC_OK, "{}", last_error());
    let mut reference = plant_from_json(LINEAR).unwrap();
    let expected = rollout_vjp(
        reference.as_mut(),
        &x0,
        &u,
        &theta,
        &y_bar,
        Some(&xf_bar),
        MemoryBudget::Auto,
    )
    .unwrap();
    assert_eq!(u_bar, expected.u_bar);
    assert_eq!(theta_bar, expected.theta_bar);
    assert_eq!(x0_bar, expected.x0_bar);
    // Outputs not wanted may be (NULL, 0); the others are unchanged by that.
    let mut theta_bar_only = vec![0.0; 2];
    let status = unsafe {
        dmpc_gradient(
            p,
            x0.as_ptr(),
            2,
            u.as_ptr(),
            8,
            theta.as_ptr(),
            2,
            y_bar.as_ptr(),
            8,
            xf_bar.as_ptr(),
            2,
            null_mut(),
            0,
            theta_bar_only.as_mut_ptr(),
            2,
            null_mut(),
            0,
        )
    };
    assert_eq!(status, DMPC_OK, "{}", last_error());
    assert_eq!(theta_bar_only, expected.theta_bar);
    unsafe { dmpc_plant_free(p) };
}

#[test]
fn step_advances_the_plants_own_state_and_state_round_trips_exactly() {
    let p = plant();
    let mut dims = DmpcDims::default();
    assert_eq!(unsafe { dmpc_plant_dims(p, &mut dims) }, DMPC_OK);
    assert_eq!((dims.nx, dims.nu, dims.ny, dims.ntheta), (2, 2, 2, 2));
    let mut theta = [0.0; 2];
    assert_eq!(
        unsafe { dmpc_plant_nominal_theta(p, theta.as_mut_ptr(), 2) },
        DMPC_OK
    );
    assert_eq!(theta, [0.9, 0.1]);
    let x = [0.123456789, -9.87654321e-3];
    assert_eq!(unsafe { dmpc_plant_set_state(p, x.as_ptr(), 2) }, DMPC_OK);
    let mut back = [0.0; 2];
    assert_eq!(
        unsafe { dmpc_plant_get_state(p, back.as_mut_ptr(), 2) },
        DMPC_OK
    );
    assert_eq!(back, x);
    let u = [0.3, -0.1];
    let mut y = [0.0; 2];
    assert_eq!(
        unsafe { dmpc_plant_step(p, u.as_ptr(), 2, theta.as_ptr(), 2, y.as_mut_ptr(), 2) },
        DMPC_OK
    );
    let mut reference = plant_from_json(LINEAR).unwrap();
    let (mut x_next, mut y_ref) = ([0.0; 2], [0.0; 2]);
    reference
        .step(&x, &u, &theta, &mut x_next, &mut y_ref)
        .unwrap();
    assert_eq!(y, y_ref);
    assert_eq!(
        unsafe { dmpc_plant_get_state(p, back.as_mut_ptr(), 2) },
        DMPC_OK
    );
    assert_eq!(back, x_next);
    // A failed step changes neither the state nor y.
    let bad_u = [f64::NAN, 0.0];
    let mut y_kept = [7.0; 2];
    expect_error(
        unsafe {
            dmpc_plant_step(
                p,
                bad_u.as_ptr(),
                2,
                theta.as_ptr(),
                2,
                y_kept.as_mut_ptr(),
                2,
            )
        },
        DMPC_ERROR_NON_FINITE,
        "u[0] is NaN",
    );
    assert_eq!(y_kept, [7.0; 2]);
    let mut after = [0.0; 2];
    unsafe { dmpc_plant_get_state(p, after.as_mut_ptr(), 2) };
    assert_eq!(after, x_next);
    assert_eq!(unsafe { dmpc_plant_reset_state(p) }, DMPC_OK);
    unsafe { dmpc_plant_get_state(p, after.as_mut_ptr(), 2) };
    assert_eq!(after, [1.0, -0.5]);
    unsafe { dmpc_plant_free(p) };
}

#[test]
fn null_pointers_are_rejected_with_the_argument_named() {
    let p = plant();
    let u = values(4, 0.2);
    let theta = [0.9, 0.1];
    let mut y = vec![0.0; 4];
    let mut out = null_mut();
    expect_error(
        unsafe { dmpc_plant_create(null(), &mut out) },
        DMPC_ERROR_NULL_POINTER,
        "config_json",
    );
    let config = CString::new(LINEAR).unwrap();
    expect_error(
        unsafe { dmpc_plant_create(config.as_ptr(), null_mut()) },
        DMPC_ERROR_NULL_POINTER,
        "out",
    );
    expect_error(
        unsafe { dmpc_plant_create_default(null(), &mut out) },
        DMPC_ERROR_NULL_POINTER,
        "name",
    );
    expect_error(
        unsafe { dmpc_plant_dims(null(), &mut DmpcDims::default()) },
        DMPC_ERROR_NULL_POINTER,
        "plant handle",
    );
    expect_error(
        unsafe { dmpc_plant_dims(p, null_mut()) },
        DMPC_ERROR_NULL_POINTER,
        "out",
    );
    expect_error(
        unsafe {
            dmpc_rollout(
                p,
                null(),
                0,
                null(),
                4,
                theta.as_ptr(),
                2,
                y.as_mut_ptr(),
                4,
                null_mut(),
                0,
            )
        },
        DMPC_ERROR_NULL_POINTER,
        "u_seq is NULL but its length is 4",
    );
    expect_error(
        unsafe {
            dmpc_rollout(
                p,
                null(),
                0,
                u.as_ptr(),
                4,
                theta.as_ptr(),
                2,
                null_mut(),
                4,
                null_mut(),
                0,
            )
        },
        DMPC_ERROR_NULL_POINTER,
        "y_seq is NULL",
    );
    expect_error(
        unsafe {
            dmpc_rollout(
                null(),
                null(),
                0,
                u.as_ptr(),
                4,
                theta.as_ptr(),
                2,
                y.as_mut_ptr(),
                4,
                null_mut(),
                0,
            )
        },
        DMPC_ERROR_NULL_POINTER,
        "plant handle",
    );
    // (NULL, 0) is the empty array, which is then the wrong length.
    expect_error(
        unsafe {
            dmpc_rollout(
                p,
                null(),
                0,
                u.as_ptr(),
                4,
                null(),
                0,
                y.as_mut_ptr(),
                4,
                null_mut(),
                0,
            )
        },
        DMPC_ERROR_LENGTH_MISMATCH,
        "theta has 0 values, expected 2",
    );
    let mut written = 0usize;
    expect_error(
        unsafe { dmpc_plant_state_layout(p, null_mut(), 0, null_mut()) },
        DMPC_ERROR_NULL_POINTER,
        "length",
    );
    assert_eq!(
        unsafe { dmpc_plant_state_layout(p, null_mut(), 0, &mut written) },
        DMPC_OK
    );
    assert!(written > 0);
    unsafe {
        dmpc_plant_free(null_mut());
        dmpc_mpc_free(null_mut());
        dmpc_estimator_free(null_mut());
        dmpc_plant_free(p);
    }
}

#[test]
fn wrong_lengths_and_non_finite_inputs_name_the_array() {
    let p = plant();
    let theta = [0.9, 0.1];
    let u = values(5, 0.4);
    let mut y = vec![0.0; 6];
    expect_error(
        unsafe {
            dmpc_rollout(
                p,
                null(),
                0,
                u.as_ptr(),
                5,
                theta.as_ptr(),
                2,
                y.as_mut_ptr(),
                6,
                null_mut(),
                0,
            )
        },
        DMPC_ERROR_LENGTH_MISMATCH,
        "u has 5 values, expected a positive multiple of nu = 2",
    );
    expect_error(
        unsafe {
            dmpc_rollout(
                p,
                null(),
                0,
                u.as_ptr(),
                4,
                theta.as_ptr(),
                2,
                y.as_mut_ptr(),
                6,
                null_mut(),
                0,
            )
        },
        DMPC_ERROR_LENGTH_MISMATCH,
        "y_seq has length 6, expected 4",
    );
    let x0 = [0.0, f64::INFINITY];
    expect_error(
        unsafe {
            dmpc_rollout(
                p,
                x0.as_ptr(),
                2,
                u.as_ptr(),
                4,
                theta.as_ptr(),
                2,
                y.as_mut_ptr(),
                4,
                null_mut(),
                0,
            )
        },
        DMPC_ERROR_NON_FINITE,
        "x0[1] is inf",
    );
    let mut small = [0.0; 1];
    expect_error(
        unsafe { dmpc_plant_nominal_input(p, small.as_mut_ptr(), 1) },
        DMPC_ERROR_LENGTH_MISMATCH,
        "u has length 1, expected 2",
    );
    unsafe { dmpc_plant_free(p) };
}

#[test]
fn malformed_unknown_key_and_unknown_default_configs_are_config_errors() {
    let mut p = null_mut();
    let bad = CString::new(r#"{"kind": "linear", "A": [[1.0]]"#).unwrap();
    expect_error(
        unsafe { dmpc_plant_create(bad.as_ptr(), &mut p) },
        DMPC_ERROR_CONFIG,
        "malformed JSON",
    );
    assert!(p.is_null());
    let unknown =
        CString::new(r#"{"kind": "linear", "A": [[1.0]], "B": [[1.0]], "C": [[1.0]], "gain": 3}"#)
            .unwrap();
    expect_error(
        unsafe { dmpc_plant_create(unknown.as_ptr(), &mut p) },
        DMPC_ERROR_CONFIG,
        "gain",
    );
    let name = CString::new("tokamak").unwrap();
    expect_error(
        unsafe { dmpc_plant_create_default(name.as_ptr(), &mut p) },
        DMPC_ERROR_INVALID_ARGUMENT,
        "tokamak",
    );
    let bytes = [0xffu8 as c_char, 0];
    expect_error(
        unsafe { dmpc_plant_create(bytes.as_ptr(), &mut p) },
        DMPC_ERROR_INVALID_ARGUMENT,
        "UTF-8",
    );
}

#[test]
fn last_error_is_per_thread_truncated_nul_terminated_and_cleared_on_success() {
    let mut p = null_mut();
    let status = unsafe { dmpc_plant_create(null(), &mut p) };
    assert_eq!(status, DMPC_ERROR_NULL_POINTER);
    let full = unsafe { dmpc_last_error_message(null_mut(), 0) };
    let message = last_error();
    assert_eq!(full, message.len());
    assert!(message.starts_with("dmpc_plant_create: "), "{message}");
    let mut buf = [1 as c_char; 8];
    assert_eq!(
        unsafe { dmpc_last_error_message(buf.as_mut_ptr(), 8) },
        full
    );
    let truncated = unsafe { CStr::from_ptr(buf.as_ptr()) }.to_str().unwrap();
    assert_eq!(truncated, &message[..7]);
    // Another thread has its own (empty) last error.
    let other = std::thread::spawn(|| unsafe { dmpc_last_error_message(null_mut(), 0) })
        .join()
        .unwrap();
    assert_eq!(other, 0);
    let q = plant();
    assert_eq!(unsafe { dmpc_last_error_message(null_mut(), 0) }, 0);
    unsafe { dmpc_plant_free(q) };
    let name = unsafe { CStr::from_ptr(diffmpc::ffi::status::dmpc_status_string(5)) };
    assert_eq!(name.to_str().unwrap(), "DMPC_ERROR_CONFIG");
    let unknown = unsafe { CStr::from_ptr(diffmpc::ffi::status::dmpc_status_string(-3)) };
    assert_eq!(unknown.to_str().unwrap(), "DMPC_UNKNOWN_STATUS");
}

/// A plant that panics in `step` and reports progress from `step_vjp`: the failure modes a
/// linear plant cannot produce.
#[derive(Clone)]
struct Hostile {
    progress: Option<Progress>,
}

impl Plant for Hostile {
    fn kind(&self) -> &'static str {
        "hostile"
    }
    fn dims(&self) -> Dims {
        Dims {
            nx: 0,
            nu: 1,
            ny: 1,
            ntheta: 1,
        }
    }
    fn nominal_input(&self) -> Vec<f64> {
        vec![0.0]
    }
    fn nominal_theta(&self) -> Vec<f64> {
        vec![1.0]
    }
    fn initial_state(&mut self) -> Result<Vec<f64>> {
        Ok(vec![])
    }
    fn step(
        &mut self,
        _x: &[f64],
        u: &[f64],
        _t: &[f64],
        _xn: &mut [f64],
        y: &mut [f64],
    ) -> Result<()> {
        if u[0] > 0.0 {
            panic!("hostile plant: u = {} is positive", u[0]);
        }
        y[0] = u[0];
        Ok(())
    }
    fn step_vjp(
        &mut self,
        _x: &[f64],
        _u: &[f64],
        _t: &[f64],
        _xnb: &[f64],
        yb: &[f64],
        _xb: &mut [f64],
        ub: &mut [f64],
        tb: &mut [f64],
    ) -> Result<()> {
        for k in 0..4 {
            if let Some(progress) = &self.progress {
                if !progress(k as f64 / 4.0) {
                    return Err(Error::Cancelled("hostile plant: asked to stop".into()));
                }
            }
        }
        ub[0] = yb[0];
        tb[0] = 0.0;
        Ok(())
    }
    fn clone_box(&self) -> Box<dyn Plant> {
        Box::new(self.clone())
    }
    fn set_progress(&mut self, progress: Option<Progress>) {
        self.progress = progress;
    }
}

#[test]
fn a_panic_becomes_a_status_and_poisons_only_its_handle() {
    let poisoned = DmpcPlant::into_raw(Box::new(Hostile { progress: None }));
    let healthy = DmpcPlant::into_raw(Box::new(Hostile { progress: None }));
    let (theta, mut y) = ([1.0], [0.0]);
    let status = unsafe {
        dmpc_plant_step(
            poisoned,
            [2.0].as_ptr(),
            1,
            theta.as_ptr(),
            1,
            y.as_mut_ptr(),
            1,
        )
    };
    expect_error(status, DMPC_ERROR_PANIC, "hostile plant: u = 2 is positive");
    let status = unsafe {
        dmpc_plant_step(
            poisoned,
            [-2.0].as_ptr(),
            1,
            theta.as_ptr(),
            1,
            y.as_mut_ptr(),
            1,
        )
    };
    expect_error(
        status,
        DMPC_ERROR_POISONED,
        "earlier call (dmpc_plant_step) panicked",
    );
    let mut dims = DmpcDims::default();
    expect_error(
        unsafe { dmpc_plant_dims(poisoned, &mut dims) },
        DMPC_ERROR_POISONED,
        "dmpc_plant_free",
    );
    let status = unsafe {
        dmpc_plant_step(
            healthy,
            [-2.0].as_ptr(),
            1,
            theta.as_ptr(),
            1,
            y.as_mut_ptr(),
            1,
        )
    };
    assert_eq!(status, DMPC_OK, "{}", last_error());
    assert_eq!(y, [-2.0]);
    unsafe {
        dmpc_plant_free(poisoned);
        dmpc_plant_free(healthy);
    }
}

struct Counter {
    calls: c_int,
    stop_after: c_int,
}

unsafe extern "C" fn count_progress(_fraction: f64, user_data: *mut c_void) -> c_int {
    let counter = unsafe { &mut *(user_data as *mut Counter) };
    counter.calls += 1;
    (counter.calls < counter.stop_after) as c_int
}

#[test]
fn a_progress_callback_that_returns_zero_cancels_the_operation() {
    let p = DmpcPlant::into_raw(Box::new(Hostile { progress: None }));
    let mut counter = Counter {
        calls: 0,
        stop_after: 3,
    };
    let status = unsafe {
        dmpc_plant_set_progress(
            p,
            Some(count_progress),
            &mut counter as *mut Counter as *mut c_void,
        )
    };
    assert_eq!(status, DMPC_OK);
    let (u, theta, y_bar) = ([-1.0], [1.0], [1.0]);
    let mut u_bar = [0.0];
    let status = unsafe {
        dmpc_gradient(
            p,
            null(),
            0,
            u.as_ptr(),
            1,
            theta.as_ptr(),
            1,
            y_bar.as_ptr(),
            1,
            null(),
            0,
            u_bar.as_mut_ptr(),
            1,
            null_mut(),
            0,
            null_mut(),
            0,
        )
    };
    expect_error(status, DMPC_ERROR_CANCELLED, "asked to stop");
    assert_eq!(counter.calls, 3);
    assert_eq!(u_bar, [0.0], "a failed call writes no output");
    // Removing the callback lets the operation run to the end.
    assert_eq!(
        unsafe { dmpc_plant_set_progress(p, None, null_mut()) },
        DMPC_OK
    );
    let status = unsafe {
        dmpc_gradient(
            p,
            null(),
            0,
            u.as_ptr(),
            1,
            theta.as_ptr(),
            1,
            y_bar.as_ptr(),
            1,
            null(),
            0,
            u_bar.as_mut_ptr(),
            1,
            null_mut(),
            0,
            null_mut(),
            0,
        )
    };
    assert_eq!(status, DMPC_OK, "{}", last_error());
    assert_eq!(u_bar, [1.0]);
    unsafe { dmpc_plant_free(p) };
}

const OBJECTIVE: &str = r#"{"terms": [
  {"type": "track", "outputs": [0, 1], "reference": [0.2, -0.1], "weight": 1.0},
  {"type": "smooth", "weight": 1e-3}]}"#;

fn mpc_options() -> DmpcMpcOptions {
    let mut options = unsafe { std::mem::zeroed::<DmpcMpcOptions>() };
    assert_eq!(unsafe { dmpc_mpc_options_default(&mut options) }, DMPC_OK);
    options.horizon = 4;
    options.solver = DmpcMpcSolver::DMPC_MPC_PROJECTED_QUASI_NEWTON as u32;
    options.max_iterations = 30;
    options
}

#[test]
fn mpc_solve_through_the_abi_equals_the_rust_controller() {
    let p = plant();
    let options = mpc_options();
    let objective = CString::new(OBJECTIVE).unwrap();
    let mut m = null_mut();
    let status = unsafe { dmpc_mpc_create(p, &options, objective.as_ptr(), &mut m) };
    assert_eq!(status, DMPC_OK, "{}", last_error());
    let (u_min, u_max, du_max) = ([-0.5, -0.5], [0.5, 0.4], [0.2, 0.2]);
    assert_eq!(
        unsafe { dmpc_mpc_set_bounds(m, u_min.as_ptr(), u_max.as_ptr(), 2, du_max.as_ptr(), 2) },
        DMPC_OK
    );
    let (x_hat, theta, u_prev) = ([0.4, -0.3], [0.9, 0.1], [0.05, -0.02]);
    let mut u_apply = [0.0; 2];
    let mut info = DmpcSolveInfo {
        struct_size: std::mem::size_of::<DmpcSolveInfo>(),
        ..unsafe { std::mem::zeroed() }
    };
    let status = unsafe {
        dmpc_mpc_solve(
            m,
            x_hat.as_ptr(),
            2,
            theta.as_ptr(),
            2,
            u_prev.as_ptr(),
            2,
            u_apply.as_mut_ptr(),
            2,
            &mut info,
        )
    };
    assert_eq!(status, DMPC_OK, "{}", last_error());

    let mut reference = Mpc::new(
        plant_from_json(LINEAR).unwrap(),
        MpcOptions {
            horizon: 4,
            solver: MpcSolver::ProjectedQuasiNewton,
            max_iterations: 30,
            ..MpcOptions::default()
        },
        Objective::from_json(OBJECTIVE, 2, 2).unwrap(),
    )
    .unwrap();
    reference.set_bounds(&u_min, &u_max, &du_max).unwrap();
    let expected = reference.solve(&x_hat, &theta, &u_prev).unwrap();
    assert_eq!(u_apply.to_vec(), expected.u_apply);
    assert_eq!(info.iterations, expected.info.iterations);
    assert_eq!(info.final_loss, expected.info.final_loss);
    let mut plan = [0.0; 8];
    assert_eq!(unsafe { dmpc_mpc_plan(m, plan.as_mut_ptr(), 8) }, DMPC_OK);
    assert_eq!(plan.to_vec(), reference.plan());
    // The model's outputs at that plan (horizon 4 × ny 2), the reference's to the bit; a wrong
    // length is named, and after a set_plan there are none until the next solve.
    let mut predicted = [0.0; 8];
    assert_eq!(
        unsafe { dmpc_mpc_predicted_outputs(m, predicted.as_mut_ptr(), 8) },
        DMPC_OK
    );
    let expected_outputs = reference.predicted_outputs().unwrap();
    assert_eq!(
        predicted.map(f64::to_bits).to_vec(),
        expected_outputs
            .iter()
            .map(|y| y.to_bits())
            .collect::<Vec<_>>()
    );
    assert_eq!(
        unsafe { dmpc_mpc_predicted_outputs(m, predicted.as_mut_ptr(), 7) },
        DMPC_ERROR_LENGTH_MISMATCH
    );
    assert_eq!(unsafe { dmpc_mpc_set_plan(m, plan.as_ptr(), 8) }, DMPC_OK);
    assert_eq!(
        unsafe { dmpc_mpc_predicted_outputs(m, predicted.as_mut_ptr(), 8) },
        DMPC_ERROR_INVALID_ARGUMENT
    );
    assert!(last_error().contains("there are no predicted outputs"));
    let mut n = 0usize;
    assert_eq!(
        unsafe { dmpc_mpc_loss_history(m, null_mut(), 0, &mut n) },
        DMPC_OK
    );
    assert_eq!(n, reference.loss_history().len());
    let mut history = vec![0.0; n];
    assert_eq!(
        unsafe { dmpc_mpc_loss_history(m, history.as_mut_ptr(), n, &mut n) },
        DMPC_OK
    );
    assert_eq!(history, reference.loss_history());
    // The controller owns its plant: freeing the plant first leaves it usable.
    unsafe { dmpc_plant_free(p) };
    let status = unsafe {
        dmpc_mpc_solve(
            m,
            x_hat.as_ptr(),
            2,
            theta.as_ptr(),
            2,
            u_apply.as_ptr(),
            2,
            u_apply.as_mut_ptr(),
            2,
            null_mut(),
        )
    };
    assert_eq!(status, DMPC_OK, "{}", last_error());
    unsafe { dmpc_mpc_free(m) };
}

#[test]
fn mpc_rejects_bad_options_objectives_and_call_order() {
    let p = plant();
    let objective = CString::new(OBJECTIVE).unwrap();
    let mut m = null_mut();
    let mut options = mpc_options();
    options.struct_size = 8;
    expect_error(
        unsafe { dmpc_mpc_create(p, &options, objective.as_ptr(), &mut m) },
        DMPC_ERROR_INVALID_ARGUMENT,
        "struct_size is 8",
    );
    assert!(m.is_null());
    let mut options = mpc_options();
    options.solver = 7;
    expect_error(
        unsafe { dmpc_mpc_create(p, &options, objective.as_ptr(), &mut m) },
        DMPC_ERROR_INVALID_ARGUMENT,
        "solver = 7",
    );
    options = mpc_options();
    options.horizon = 0;
    expect_error(
        unsafe { dmpc_mpc_create(p, &options, objective.as_ptr(), &mut m) },
        DMPC_ERROR_INVALID_ARGUMENT,
        "horizon",
    );
    let unknown = CString::new(
        r#"{"terms": [{"type": "track", "outputs": [0], "reference": [0], "wieght": 1}]}"#,
    )
    .unwrap();
    expect_error(
        unsafe { dmpc_mpc_create(p, null(), unknown.as_ptr(), &mut m) },
        DMPC_ERROR_CONFIG,
        "wieght",
    );
    let out_of_range =
        CString::new(r#"{"terms": [{"type": "track", "outputs": [5], "reference": [0]}]}"#)
            .unwrap();
    expect_error(
        unsafe { dmpc_mpc_create(p, null(), out_of_range.as_ptr(), &mut m) },
        DMPC_ERROR_CONFIG,
        "5",
    );
    assert!(m.is_null());
    // NULL options = defaults.
    assert_eq!(
        unsafe { dmpc_mpc_create(p, null(), objective.as_ptr(), &mut m) },
        DMPC_OK,
        "{}",
        last_error()
    );
    let mut plan = [0.0; 10];
    expect_error(
        unsafe { dmpc_mpc_plan(m, plan.as_mut_ptr(), 10) },
        DMPC_ERROR_INVALID_ARGUMENT,
        "call dmpc_mpc_solve first",
    );
    let (lo, hi) = ([0.5, 0.5], [-0.5, 0.5]);
    expect_error(
        unsafe { dmpc_mpc_set_bounds(m, lo.as_ptr(), hi.as_ptr(), 2, [0.1].as_ptr(), 1) },
        DMPC_ERROR_LENGTH_MISMATCH,
        "du_max",
    );
    let mut info = DmpcSolveInfo {
        struct_size: 3,
        ..unsafe { std::mem::zeroed() }
    };
    let mut u = [0.0; 2];
    expect_error(
        unsafe {
            dmpc_mpc_solve(
                m,
                [0.0, 0.0].as_ptr(),
                2,
                [0.9, 0.1].as_ptr(),
                2,
                u.as_ptr(),
                2,
                u.as_mut_ptr(),
                2,
                &mut info,
            )
        },
        DMPC_ERROR_INVALID_ARGUMENT,
        "info.struct_size is 3",
    );
    unsafe {
        dmpc_mpc_free(m);
        dmpc_plant_free(p);
    }
}

/// (1/N) Σ_k ‖y_k − r‖² with r = (0.2, −0.1): the `track` term written as a C callback.
unsafe extern "C" fn track_callback(
    y: *const f64,
    ny: usize,
    _u: *const f64,
    _nu: usize,
    horizon: usize,
    y_bar: *mut f64,
    _u_bar: *mut f64,
    loss: *mut f64,
    _user: *mut c_void,
) -> c_int {
    let (y, y_bar) = unsafe {
        (
            std::slice::from_raw_parts(y, ny),
            std::slice::from_raw_parts_mut(y_bar, ny),
        )
    };
    let reference = [0.2, -0.1];
    let mut total = 0.0;
    for (i, (v, bar)) in y.iter().zip(y_bar.iter_mut()).enumerate() {
        let r = v - reference[i % 2];
        total += r * r / horizon as f64;
        *bar = 2.0 * r / horizon as f64;
    }
    unsafe { *loss = total };
    0
}

#[test]
fn a_custom_c_term_solves_like_the_builtin_term_it_reimplements() {
    let p = plant();
    let options = mpc_options();
    let builtin = CString::new(OBJECTIVE).unwrap();
    let smooth_only = CString::new(r#"{"terms": [{"type": "smooth", "weight": 1e-3}]}"#).unwrap();
    let term = DmpcCustomTerm {
        evaluate: Some(track_callback),
        user_data: null_mut(),
        weight: 1.0,
    };
    let (mut a, mut b) = (null_mut(), null_mut());
    assert_eq!(
        unsafe { dmpc_mpc_create(p, &options, builtin.as_ptr(), &mut a) },
        DMPC_OK
    );
    let status =
        unsafe { dmpc_mpc_create_with_terms(p, &options, smooth_only.as_ptr(), &term, 1, &mut b) };
    assert_eq!(status, DMPC_OK, "{}", last_error());
    let (x_hat, theta, u_prev) = ([0.4, -0.3], [0.9, 0.1], [0.05, -0.02]);
    let (mut ua, mut ub) = ([0.0; 2], [0.0; 2]);
    for (m, u) in [(a, &mut ua), (b, &mut ub)] {
        let status = unsafe {
            dmpc_mpc_solve(
                m,
                x_hat.as_ptr(),
                2,
                theta.as_ptr(),
                2,
                u_prev.as_ptr(),
                2,
                u.as_mut_ptr(),
                2,
                null_mut(),
            )
        };
        assert_eq!(status, DMPC_OK, "{}", last_error());
    }
    // Same math, different summation order: equal to a few ulps of the O(0.1) inputs.
    for (x, y) in ua.iter().zip(&ub) {
        assert!((x - y).abs() <= 1e-12, "builtin {ua:?} vs callback {ub:?}");
    }
    let null_term = DmpcCustomTerm {
        evaluate: None,
        user_data: null_mut(),
        weight: 1.0,
    };
    let mut c = null_mut();
    expect_error(
        unsafe {
            dmpc_mpc_create_with_terms(p, &options, smooth_only.as_ptr(), &null_term, 1, &mut c)
        },
        DMPC_ERROR_NULL_POINTER,
        "terms[0].evaluate",
    );
    unsafe {
        dmpc_mpc_free(a);
        dmpc_mpc_free(b);
        dmpc_plant_free(p);
    }
}

/// A one-step record's y_t = C x_t + D u_t does not see A or B, so the estimator's test plant
/// has its theta in C and D: theta = (C[1][0], D[0][1]).
const LINEAR_ID: &str = r#"{"kind": "linear",
  "A": [[1.0, 0.1], [-0.2, 0.9]], "B": [[0.0, 0.05], [0.1, 0.02]], "C": [[1.0, 0.0], [0.3, 1.0]],
  "D": [[0.0, 0.2], [0.0, 0.0]], "x0": [1.0, -0.5], "parameters": ["C.1.0", "D.0.1"]}"#;

#[test]
fn estimate_through_the_abi_equals_the_rust_estimator() {
    let config = CString::new(LINEAR_ID).unwrap();
    let mut p = null_mut();
    assert_eq!(
        unsafe { dmpc_plant_create(config.as_ptr(), &mut p) },
        DMPC_OK
    );
    let mut options = unsafe { std::mem::zeroed::<DmpcEstimatorOptions>() };
    assert_eq!(
        unsafe { dmpc_estimator_options_default(&mut options) },
        DMPC_OK
    );
    options.solver = DmpcEstimatorSolver::DMPC_ESTIMATOR_LEVENBERG_MARQUARDT as u32;
    options.max_iterations = 20;
    let mut e = null_mut();
    assert_eq!(
        unsafe { dmpc_estimator_create(p, &options, &mut e) },
        DMPC_OK,
        "{}",
        last_error()
    );
    let mut reference = Estimator::new(
        plant_from_json(LINEAR_ID).unwrap(),
        EstimatorOptions {
            solver: EstimatorSolver::LevenbergMarquardt,
            max_iterations: 20,
            ..EstimatorOptions::default()
        },
    )
    .unwrap();
    // Records from the true theta (0.85, 0.14).
    let mut truth = plant_from_json(LINEAR_ID).unwrap();
    let true_theta = [0.45, 0.14];
    let mut x = vec![0.7, -0.4];
    for k in 0..6 {
        let u = values(2, k as f64);
        let (mut x_next, mut y) = (vec![0.0; 2], vec![0.0; 2]);
        truth
            .step(&x, &u, &true_theta, &mut x_next, &mut y)
            .unwrap();
        let status = unsafe { dmpc_estimator_push(e, x.as_ptr(), 2, u.as_ptr(), 2, y.as_ptr(), 2) };
        assert_eq!(status, DMPC_OK, "{}", last_error());
        reference.push(&x, &u, &y).unwrap();
        x = x_next;
    }
    let mut count = 0usize;
    assert_eq!(
        unsafe { dmpc_estimator_record_count(e, &mut count) },
        DMPC_OK
    );
    assert_eq!(count, 6);
    let mut theta = [0.3, 0.2];
    let mut info = DmpcSolveInfo {
        struct_size: std::mem::size_of::<DmpcSolveInfo>(),
        ..unsafe { std::mem::zeroed() }
    };
    assert_eq!(
        unsafe { dmpc_estimate_theta(e, theta.as_mut_ptr(), 2, &mut info) },
        DMPC_OK,
        "{}",
        last_error()
    );
    let mut expected = [0.3, 0.2];
    let expected_info = reference.estimate(&mut expected).unwrap();
    assert_eq!(theta, expected);
    assert_eq!(info.iterations, expected_info.iterations);
    // Noise-free records of an identifiable linear plant: LM recovers theta to round-off.
    for (got, want) in theta.iter().zip(&true_theta) {
        assert!((got - want).abs() < 1e-9, "{theta:?} vs {true_theta:?}");
    }
    let kinds = [DmpcReparameterization::DMPC_REPARAM_LOG as u32, 9];
    expect_error(
        unsafe { dmpc_estimator_set_reparameterization(e, kinds.as_ptr(), 2, null(), 0) },
        DMPC_ERROR_INVALID_ARGUMENT,
        "kinds[1] = 9",
    );
    let kinds = [1u32, 2];
    expect_error(
        unsafe { dmpc_estimator_set_reparameterization(e, kinds.as_ptr(), 2, null(), 0) },
        DMPC_ERROR_LENGTH_MISMATCH,
        "kinds[0] is DMPC_REPARAM_SCALE",
    );
    assert_eq!(
        unsafe {
            dmpc_estimator_set_reparameterization(e, kinds.as_ptr(), 2, [0.5, 1.0].as_ptr(), 2)
        },
        DMPC_OK
    );
    unsafe {
        dmpc_plant_free(p);
        dmpc_estimator_free(e);
    }
}

#[test]
fn estimate_before_any_record_is_a_call_order_error() {
    let p = plant();
    let mut e = null_mut();
    assert_eq!(unsafe { dmpc_estimator_create(p, null(), &mut e) }, DMPC_OK);
    let mut theta = [0.9, 0.1];
    expect_error(
        unsafe { dmpc_estimate_theta(e, theta.as_mut_ptr(), 2, null_mut()) },
        DMPC_ERROR_INVALID_ARGUMENT,
        "push records first",
    );
    unsafe {
        dmpc_estimator_free(e);
        dmpc_plant_free(p);
    }
}

#[test]
fn two_threads_with_their_own_plants_match_the_sequential_results() {
    fn work(seed: f64) -> Vec<f64> {
        let p = plant();
        let u = values(40, seed);
        let theta = [0.88, 0.11];
        let mut y = vec![0.0; 40];
        let status = unsafe {
            dmpc_rollout(
                p,
                null(),
                0,
                u.as_ptr(),
                40,
                theta.as_ptr(),
                2,
                y.as_mut_ptr(),
                40,
                null_mut(),
                0,
            )
        };
        assert_eq!(status, DMPC_OK);
        unsafe { dmpc_plant_free(p) };
        y
    }
    let sequential = (work(0.1), work(0.9));
    let a = std::thread::spawn(|| work(0.1));
    let b = std::thread::spawn(|| work(0.9));
    assert_eq!((a.join().unwrap(), b.join().unwrap()), sequential);
}

/// A const plant handle shared by two threads: calls are serialised, results unchanged.
#[test]
fn a_shared_const_plant_handle_gives_the_same_rollouts_from_two_threads() {
    struct Shared(*const DmpcPlant);
    unsafe impl Send for Shared {}
    unsafe impl Sync for Shared {}
    let p = Arc::new(Shared(plant()));
    let run = |p: Arc<Shared>, seed: f64| {
        move || {
            let u = values(20, seed);
            let mut y = vec![0.0; 20];
            for _ in 0..50 {
                let status = unsafe {
                    dmpc_rollout(
                        p.0,
                        null(),
                        0,
                        u.as_ptr(),
                        20,
                        [0.9, 0.1].as_ptr(),
                        2,
                        y.as_mut_ptr(),
                        20,
                        null_mut(),
                        0,
                    )
                };
                assert_eq!(status, DMPC_OK);
            }
            y
        }
    };
    let expected = (run(p.clone(), 0.2)(), run(p.clone(), 0.5)());
    let a = std::thread::spawn(run(p.clone(), 0.2));
    let b = std::thread::spawn(run(p.clone(), 0.5));
    assert_eq!((a.join().unwrap(), b.join().unwrap()), expected);
    unsafe { dmpc_plant_free(p.0 as *mut DmpcPlant) };
}

#[test]
fn a_panic_inside_a_controller_poisons_the_controller_but_not_its_plant() {
    let p = DmpcPlant::into_raw(Box::new(Hostile { progress: None }));
    let objective =
        CString::new(r#"{"terms": [{"type": "track", "outputs": [0], "reference": [1.0]}]}"#)
            .unwrap();
    let mut m = null_mut();
    assert_eq!(
        unsafe { dmpc_mpc_create(p, null(), objective.as_ptr(), &mut m) },
        DMPC_OK,
        "{}",
        last_error()
    );
    let (theta, mut u) = ([1.0], [0.0]);
    // u_prev = 0.5 > 0: the warm start repeats it, and the plant's step panics on it.
    let status = unsafe {
        dmpc_mpc_solve(
            m,
            null(),
            0,
            theta.as_ptr(),
            1,
            [0.5].as_ptr(),
            1,
            u.as_mut_ptr(),
            1,
            null_mut(),
        )
    };
    expect_error(status, DMPC_ERROR_PANIC, "hostile plant");
    let status = unsafe {
        dmpc_mpc_solve(
            m,
            null(),
            0,
            theta.as_ptr(),
            1,
            [-0.5].as_ptr(),
            1,
            u.as_mut_ptr(),
            1,
            null_mut(),
        )
    };
    expect_error(
        status,
        DMPC_ERROR_POISONED,
        "the mpc handle is poisoned: an earlier call (dmpc_mpc_solve)",
    );
    let mut y = [0.0];
    let status =
        unsafe { dmpc_plant_step(p, [-0.5].as_ptr(), 1, theta.as_ptr(), 1, y.as_mut_ptr(), 1) };
    assert_eq!(status, DMPC_OK, "{}", last_error());
    unsafe {
        dmpc_mpc_free(m);
        dmpc_plant_free(p);
    }
}

struct Reentry {
    plant: *const DmpcPlant,
    inner: Option<DmpcStatus>,
    message: String,
}

unsafe extern "C" fn call_back_into_the_plant(_fraction: f64, user_data: *mut c_void) -> c_int {
    let reentry = unsafe { &mut *(user_data as *mut Reentry) };
    let mut dims = DmpcDims::default();
    reentry.inner = Some(unsafe { dmpc_plant_dims(reentry.plant, &mut dims) });
    reentry.message = last_error();
    1
}

#[test]
fn a_callback_calling_back_into_its_own_handle_is_refused_not_deadlocked() {
    let p = DmpcPlant::into_raw(Box::new(Hostile { progress: None }));
    let mut reentry = Reentry {
        plant: p,
        inner: None,
        message: String::new(),
    };
    let user_data = &mut reentry as *mut Reentry as *mut c_void;
    assert_eq!(
        unsafe { dmpc_plant_set_progress(p, Some(call_back_into_the_plant), user_data) },
        DMPC_OK
    );
    let mut u_bar = [0.0];
    let status = unsafe {
        dmpc_gradient(
            p,
            null(),
            0,
            [-1.0].as_ptr(),
            1,
            [1.0].as_ptr(),
            1,
            [1.0].as_ptr(),
            1,
            null(),
            0,
            u_bar.as_mut_ptr(),
            1,
            null_mut(),
            0,
            null_mut(),
            0,
        )
    };
    assert_eq!(status, DMPC_OK, "{}", last_error());
    assert_eq!(reentry.inner, Some(DMPC_ERROR_INVALID_ARGUMENT));
    assert!(
        reentry
            .message
            .contains("re-entrant call: the plant handle is busy"),
        "{}",
        reentry.message
    );
    // After the outer call the handle is free again, from this thread and others.
    let mut dims = DmpcDims::default();
    assert_eq!(unsafe { dmpc_plant_dims(p, &mut dims) }, DMPC_OK);
    unsafe { dmpc_plant_free(p) };
}

struct Fractions {
    seen: Vec<f64>,
    stop_after: usize,
}

unsafe extern "C" fn record_fraction(fraction: f64, user_data: *mut c_void) -> c_int {
    let fractions = unsafe { &mut *(user_data as *mut Fractions) };
    fractions.seen.push(fraction);
    (fractions.seen.len() < fractions.stop_after) as c_int
}

/// The progress callback reaches a real long-running plant: the swimmer's warm-up reports its
/// progress through the C function pointer, and a 0 return cancels it.
#[test]
fn the_swimmer_warm_up_reports_progress_and_can_be_cancelled_through_the_abi() {
    let name = CString::new("swimmer-small").unwrap();
    let mut p = null_mut();
    let status = unsafe { dmpc_plant_create_default(name.as_ptr(), &mut p) };
    assert_eq!(status, DMPC_OK, "{}", last_error());
    let mut dims = DmpcDims::default();
    assert_eq!(unsafe { dmpc_plant_dims(p, &mut dims) }, DMPC_OK);
    assert!(dims.nx > 0);
    let mut layout_len = 0usize;
    assert_eq!(
        unsafe { dmpc_plant_state_layout(p, null_mut(), 0, &mut layout_len) },
        DMPC_OK
    );
    assert!(layout_len > 0);

    let mut cancel = Fractions {
        seen: vec![],
        stop_after: 1,
    };
    let user_data = &mut cancel as *mut Fractions as *mut c_void;
    assert_eq!(
        unsafe { dmpc_plant_set_progress(p, Some(record_fraction), user_data) },
        DMPC_OK
    );
    let mut x = vec![0.0; dims.nx];
    let status = unsafe { dmpc_plant_get_state(p, x.as_mut_ptr(), dims.nx) };
    expect_error(status, DMPC_ERROR_CANCELLED, "dmpc_plant_get_state");
    assert_eq!(
        cancel.seen.len(),
        1,
        "the plant stopped at the first report"
    );

    let mut run = Fractions {
        seen: vec![],
        stop_after: usize::MAX,
    };
    let user_data = &mut run as *mut Fractions as *mut c_void;
    assert_eq!(
        unsafe { dmpc_plant_set_progress(p, Some(record_fraction), user_data) },
        DMPC_OK
    );
    let status = unsafe { dmpc_plant_get_state(p, x.as_mut_ptr(), dims.nx) };
    assert_eq!(status, DMPC_OK, "{}", last_error());
    assert!(!run.seen.is_empty());
    assert!(
        run.seen.windows(2).all(|w| w[0] <= w[1]),
        "fractions are monotone"
    );
    assert!(run.seen.iter().all(|f| (0.0..=1.0).contains(f)));
    // The state round-trips exactly.
    assert_eq!(
        unsafe { dmpc_plant_set_state(p, x.as_ptr(), dims.nx) },
        DMPC_OK
    );
    let mut back = vec![0.0; dims.nx];
    assert_eq!(
        unsafe { dmpc_plant_get_state(p, back.as_mut_ptr(), dims.nx) },
        DMPC_OK
    );
    assert_eq!(back, x);
    assert_eq!(
        unsafe { dmpc_plant_set_progress(p, None, null_mut()) },
        DMPC_OK
    );
    unsafe { dmpc_plant_free(p) };
}
