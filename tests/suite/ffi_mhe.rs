//! The moving-horizon estimator and the run-time objective setters through the C ABI: the same
//! estimate as the Rust object, every misuse a status with a message, outputs written only on
//! success, and older callers' options layouts refused with a clear message.

use std::ffi::CString;
use std::ptr::{null, null_mut};

use diffmpc::control::mhe::{Mhe, MheOptions};
use diffmpc::ffi::boundary::last_error;
use diffmpc::ffi::mhe::*;
use diffmpc::ffi::mpc::*;
use diffmpc::ffi::plant::*;
use diffmpc::ffi::status::*;
use diffmpc::plants::plant_from_json;

use DmpcStatus::*;

const LINEAR: &str = r#"{"kind": "linear", "A": [[0.9, 0.2], [-0.1, 0.8]], "B": [[0.0], [0.5]],
    "C": [[1.0, 0.0]], "x0": [0.3, -0.2], "parameters": ["B.1.0"]}"#;

fn plant() -> *mut DmpcPlant {
    let config = CString::new(LINEAR).unwrap();
    let mut p = null_mut();
    assert_eq!(
        unsafe { dmpc_plant_create(config.as_ptr(), &mut p) },
        DMPC_OK
    );
    p
}

fn expect_error(status: DmpcStatus, expected: DmpcStatus, needle: &str) {
    assert_eq!(status, expected, "{}", last_error());
    let message = last_error();
    assert!(message.contains(needle), "{message} (expected {needle:?})");
}

/// Inputs and noisy readings of the true plant over `steps` steps.
fn records(steps: usize) -> Vec<([f64; 1], [f64; 1])> {
    let (a, b) = ([[0.9, 0.2], [-0.1, 0.8]], [0.0, 0.5]);
    let mut x = [0.5, 0.1];
    (0..steps)
        .map(|t| {
            let u = [(0.7 * t as f64).sin()];
            let y = [x[0] + 1e-3 * (1.3 * t as f64).cos()];
            x = [
                a[0][0] * x[0] + a[0][1] * x[1] + b[0] * u[0],
                a[1][0] * x[0] + a[1][1] * x[1] + b[1] * u[0],
            ];
            (u, y)
        })
        .collect()
}

#[test]
fn the_c_mhe_gives_the_rust_mhe_estimate_bit_for_bit() {
    let p = plant();
    let mut options = DmpcMheOptions {
        struct_size: 0,
        window: 0,
        solver: 0,
        max_iterations: 0,
        tolerance: 0.0,
        arrival_weight: 0.0,
        estimate_theta: 0,
        theta_weight: 0.0,
        checkpoint_states: 0,
        time_limit_s: 0.0,
    };
    unsafe {
        assert_eq!(dmpc_mhe_options_default(&mut options), DMPC_OK);
        options.window = 4;
        let mut m = null_mut();
        assert_eq!(dmpc_mhe_create(p, &options, &mut m), DMPC_OK);
        let prior = [0.0, 0.0];
        assert_eq!(
            dmpc_mhe_set_arrival_prior(m, prior.as_ptr(), 2, [0.01].as_ptr(), 1),
            DMPC_OK
        );
        assert_eq!(dmpc_mhe_set_output_weights(m, [1e4].as_ptr(), 1), DMPC_OK);
        let mut rust = Mhe::new(
            plant_from_json(LINEAR).unwrap(),
            MheOptions {
                window: 4,
                ..MheOptions::default()
            },
        )
        .unwrap();
        rust.set_arrival_prior(&prior, &[0.01]).unwrap();
        rust.set_output_weights(&[1e4]).unwrap();
        for (t, (u, y)) in records(9).into_iter().enumerate() {
            let valid = [u8::from(t != 5)];
            assert_eq!(
                dmpc_mhe_push(m, u.as_ptr(), 1, y.as_ptr(), 1, valid.as_ptr(), 1),
                DMPC_OK
            );
            rust.push(&u, &y, Some(&[t != 5])).unwrap();
            let (mut theta, mut x_hat) = ([0.5], [f64::NAN; 2]);
            let mut info = DmpcSolveInfo {
                struct_size: std::mem::size_of::<DmpcSolveInfo>(),
                ..std::mem::zeroed()
            };
            assert_eq!(
                dmpc_mhe_estimate(m, theta.as_mut_ptr(), 1, x_hat.as_mut_ptr(), 2, &mut info),
                DMPC_OK,
                "{}",
                last_error()
            );
            let mut theta_rust = [0.5];
            let rust_info = rust.estimate(&mut theta_rust).unwrap();
            assert_eq!(x_hat, rust.state_estimate(), "step {t}");
            assert_eq!(info.iterations, rust_info.iterations);
            assert_eq!(info.final_loss, rust_info.final_loss);
        }
        let mut count = 0;
        assert_eq!(dmpc_mhe_record_count(m, &mut count), DMPC_OK);
        assert_eq!(count, 4);
        let mut start = [0.0; 2];
        assert_eq!(dmpc_mhe_window_start(m, start.as_mut_ptr(), 2), DMPC_OK);
        assert_eq!(start, rust.window_start_estimate());
        let mut written = 0;
        assert_eq!(
            dmpc_mhe_loss_history(m, null_mut(), 0, &mut written),
            DMPC_OK
        );
        assert_eq!(written, rust.loss_history().len());
        dmpc_mhe_free(m);
        dmpc_plant_free(p);
    }
}

#[test]
fn mhe_misuse_returns_a_status_with_a_message_and_writes_nothing() {
    let p = plant();
    unsafe {
        let mut m = null_mut();
        expect_error(
            dmpc_mhe_create(null(), null(), &mut m),
            DMPC_ERROR_NULL_POINTER,
            "plant",
        );
        assert!(m.is_null());
        let mut bad = std::mem::zeroed::<DmpcMheOptions>();
        dmpc_mhe_options_default(&mut bad);
        bad.struct_size -= 8;
        expect_error(
            dmpc_mhe_create(p, &bad, &mut m),
            DMPC_ERROR_INVALID_ARGUMENT,
            "struct_size",
        );
        dmpc_mhe_options_default(&mut bad);
        bad.window = usize::MAX;
        expect_error(
            dmpc_mhe_create(p, &bad, &mut m),
            DMPC_ERROR_INVALID_ARGUMENT,
            "window",
        );
        dmpc_mhe_options_default(&mut bad);
        bad.time_limit_s = f64::NAN;
        expect_error(
            dmpc_mhe_create(p, &bad, &mut m),
            DMPC_ERROR_INVALID_ARGUMENT,
            "time_limit_s",
        );
        assert_eq!(dmpc_mhe_create(p, null(), &mut m), DMPC_OK);
        let mut x_hat = [7.0; 2];
        let mut theta = [0.5];
        expect_error(
            dmpc_mhe_estimate(m, theta.as_mut_ptr(), 1, x_hat.as_mut_ptr(), 2, null_mut()),
            DMPC_ERROR_INVALID_ARGUMENT,
            "no records",
        );
        assert_eq!(x_hat, [7.0; 2]);
        expect_error(
            dmpc_mhe_push(m, [0.0].as_ptr(), 1, [f64::NAN].as_ptr(), 1, null(), 0),
            DMPC_ERROR_NON_FINITE,
            "y[0] is NaN",
        );
        expect_error(
            dmpc_mhe_push(
                m,
                [0.0].as_ptr(),
                1,
                [0.0].as_ptr(),
                1,
                [1u8, 1].as_ptr(),
                2,
            ),
            DMPC_ERROR_LENGTH_MISMATCH,
            "mask has 2 flags",
        );
        expect_error(
            dmpc_mhe_push(m, null(), 1, [0.0].as_ptr(), 1, null(), 0),
            DMPC_ERROR_NULL_POINTER,
            "u",
        );
        assert_eq!(
            dmpc_mhe_push(m, [0.1].as_ptr(), 1, [0.3].as_ptr(), 1, null(), 0),
            DMPC_OK
        );
        expect_error(
            dmpc_mhe_estimate(m, theta.as_mut_ptr(), 1, x_hat.as_mut_ptr(), 3, null_mut()),
            DMPC_ERROR_LENGTH_MISMATCH,
            "x_hat",
        );
        expect_error(
            dmpc_mhe_set_output_weights(m, [-1.0].as_ptr(), 1),
            DMPC_ERROR_INVALID_ARGUMENT,
            "finite and ≥ 0",
        );
        dmpc_mhe_free(m);
        dmpc_mhe_free(null_mut());
        // A static plant has no state to estimate.
        let ipf = CString::new("ipf").unwrap();
        let mut beam = null_mut();
        assert_eq!(dmpc_plant_create_default(ipf.as_ptr(), &mut beam), DMPC_OK);
        expect_error(
            dmpc_mhe_create(beam, null(), &mut m),
            DMPC_ERROR_INVALID_ARGUMENT,
            "static",
        );
        dmpc_plant_free(beam);
        dmpc_plant_free(p);
    }
}

#[test]
fn run_time_reference_bound_and_weight_changes_are_checked() {
    let p = plant();
    let objective = CString::new(
        r#"{"terms": [{"type": "track", "outputs": [0], "reference": [0.0]},
                      {"type": "soft_upper", "outputs": [0], "bound": 1.0},
                      {"type": "hard_lower", "outputs": [0], "bound": -1.0}]}"#,
    )
    .unwrap();
    unsafe {
        let mut m = null_mut();
        assert_eq!(
            dmpc_mpc_create(p, null(), objective.as_ptr(), &mut m),
            DMPC_OK
        );
        assert_eq!(dmpc_mpc_set_reference(m, 0, [0.4].as_ptr(), 1), DMPC_OK);
        let horizon = 5; // the default horizon
        let trajectory = vec![0.3; horizon];
        assert_eq!(
            dmpc_mpc_set_reference(m, 0, trajectory.as_ptr(), horizon),
            DMPC_OK,
            "{}",
            last_error()
        );
        expect_error(
            dmpc_mpc_set_reference(m, 0, trajectory.as_ptr(), 3),
            DMPC_ERROR_LENGTH_MISMATCH,
            "expected 1 (one per output) or 5",
        );
        expect_error(
            dmpc_mpc_set_reference(m, 1, [0.4].as_ptr(), 1),
            DMPC_ERROR_INVALID_ARGUMENT,
            "not a track or terminal",
        );
        expect_error(
            dmpc_mpc_set_reference(m, 7, [0.4].as_ptr(), 1),
            DMPC_ERROR_INVALID_ARGUMENT,
            "does not exist",
        );
        assert_eq!(dmpc_mpc_set_bound(m, 2, [-0.5].as_ptr(), 1), DMPC_OK);
        assert_eq!(dmpc_mpc_set_term_weight(m, 1, 3.0), DMPC_OK);
        expect_error(
            dmpc_mpc_set_term_weight(m, 2, 1.0),
            DMPC_ERROR_INVALID_ARGUMENT,
            "takes no weight",
        );
        expect_error(
            dmpc_mpc_set_term_weight(m, 0, f64::NAN),
            DMPC_ERROR_INVALID_ARGUMENT,
            "finite",
        );
        dmpc_mpc_free(m);
        dmpc_plant_free(p);
    }
}
