//! Save/restore and the estimator's masked push through the C ABI: the size query, the blob
//! equal to the Rust object's, a restored handle continuing bit for bit, every bad blob a
//! status with a message that leaves the handle as it was, and NULL/short buffers refused.

#![allow(clippy::needless_range_loop)]

use std::ffi::CString;
use std::ptr::{null, null_mut};

use diffmpc::ffi::boundary::last_error;
use diffmpc::ffi::estimator::*;
use diffmpc::ffi::mhe::*;
use diffmpc::ffi::mpc::*;
use diffmpc::ffi::plant::*;
use diffmpc::ffi::status::*;

use DmpcStatus::*;

const LINEAR: &str = r#"{"kind": "linear", "A": [[0.9, 0.2], [-0.1, 0.8]], "B": [[0.0], [0.5]],
    "C": [[1.0, 0.0], [0.3, 1.0]], "D": [[0.1], [0.0]], "x0": [0.3, -0.2],
    "parameters": ["D.0.0", "C.1.0"]}"#;
const OBJECTIVE: &str = r#"{"terms": [{"type": "track", "outputs": [0], "reference": [0.4]},
    {"type": "smooth", "weight": 0.01}]}"#;

fn ok(status: DmpcStatus) {
    assert_eq!(status, DMPC_OK, "{}", last_error());
}

fn expect_error(status: DmpcStatus, expected: DmpcStatus, needle: &str) {
    assert_eq!(status, expected, "{}", last_error());
    let message = last_error();
    assert!(message.contains(needle), "{message} (expected {needle:?})");
}

struct Handles {
    plant: *mut DmpcPlant,
    mpc: *mut DmpcMpc,
    estimator: *mut DmpcEstimator,
    mhe: *mut DmpcMhe,
}

impl Drop for Handles {
    fn drop(&mut self) {
        unsafe {
            dmpc_mpc_free(self.mpc);
            dmpc_estimator_free(self.estimator);
            dmpc_mhe_free(self.mhe);
            dmpc_plant_free(self.plant);
        }
    }
}

fn create() -> Handles {
    let config = CString::new(LINEAR).unwrap();
    let objective = CString::new(OBJECTIVE).unwrap();
    let mut h = Handles {
        plant: null_mut(),
        mpc: null_mut(),
        estimator: null_mut(),
        mhe: null_mut(),
    };
    unsafe {
        ok(dmpc_plant_create(config.as_ptr(), &mut h.plant));
        ok(dmpc_mpc_create(
            h.plant,
            null(),
            objective.as_ptr(),
            &mut h.mpc,
        ));
        ok(dmpc_estimator_create(h.plant, null(), &mut h.estimator));
        ok(dmpc_mhe_create(h.plant, null(), &mut h.mhe));
    }
    h
}

type Save<H> = unsafe extern "C" fn(*const H, *mut u8, usize, *mut usize) -> DmpcStatus;

fn save<H>(f: Save<H>, handle: *const H) -> Vec<u8> {
    let mut n = 0;
    unsafe {
        ok(f(handle, null_mut(), 0, &mut n));
        let mut buf = vec![0u8; n];
        let mut written = 0;
        ok(f(handle, buf.as_mut_ptr(), n, &mut written));
        assert_eq!(written, n);
        buf
    }
}

/// One loop step through the C ABI; returns (u, θ̂, x̂) bits.
fn step(h: &Handles, t: usize, x_hat: &mut [f64; 2], theta: &mut [f64; 2]) -> Vec<u64> {
    let mut u = [0.0];
    let u_prev = [0.1 * t as f64];
    let mut info = DmpcSolveInfo {
        struct_size: std::mem::size_of::<DmpcSolveInfo>(),
        status: DmpcSolveStatus::DMPC_SOLVE_CONVERGED,
        iterations: 0,
        loss_evaluations: 0,
        gradient_evaluations: 0,
        final_loss: 0.0,
        optimality: 0.0,
        solve_time_s: 0.0,
        max_constraint_violation: 0.0,
    };
    unsafe {
        ok(dmpc_mpc_solve(
            h.mpc,
            x_hat.as_ptr(),
            2,
            theta.as_ptr(),
            2,
            u_prev.as_ptr(),
            1,
            u.as_mut_ptr(),
            1,
            &mut info,
        ));
        let y = [0.2 + 0.05 * (t as f64).sin(), f64::NAN];
        let valid = [1u8, 0];
        ok(dmpc_estimator_push_masked(
            h.estimator,
            x_hat.as_ptr(),
            2,
            u.as_ptr(),
            1,
            y.as_ptr(),
            2,
            valid.as_ptr(),
            2,
        ));
        ok(dmpc_estimate_theta(
            h.estimator,
            theta.as_mut_ptr(),
            2,
            &mut info,
        ));
        ok(dmpc_mhe_push(
            h.mhe,
            u.as_ptr(),
            1,
            y.as_ptr(),
            2,
            valid.as_ptr(),
            2,
        ));
        let mut theta_mhe = *theta;
        ok(dmpc_mhe_estimate(
            h.mhe,
            theta_mhe.as_mut_ptr(),
            2,
            x_hat.as_mut_ptr(),
            2,
            &mut info,
        ));
    }
    u.iter()
        .chain(theta.iter())
        .chain(x_hat.iter())
        .map(|v| v.to_bits())
        .collect()
}

#[test]
fn restored_c_handles_continue_bit_for_bit() {
    let a = create();
    let (mut xa, mut ta) = ([0.0; 2], [0.1, 0.3]);
    let uninterrupted: Vec<_> = (0..8).map(|t| step(&a, t, &mut xa, &mut ta)).collect();
    let b = create();
    let (mut xb, mut tb) = ([0.0; 2], [0.1, 0.3]);
    for t in 0..4 {
        assert_eq!(step(&b, t, &mut xb, &mut tb), uninterrupted[t]);
    }
    let blobs = (
        save(dmpc_mpc_save, b.mpc),
        save(dmpc_estimator_save, b.estimator),
        save(dmpc_mhe_save, b.mhe),
    );
    drop(b);
    let c = create();
    unsafe {
        ok(dmpc_mpc_restore(c.mpc, blobs.0.as_ptr(), blobs.0.len()));
        ok(dmpc_estimator_restore(
            c.estimator,
            blobs.1.as_ptr(),
            blobs.1.len(),
        ));
        ok(dmpc_mhe_restore(c.mhe, blobs.2.as_ptr(), blobs.2.len()));
        // The restored controller has a plan to report, as the saved one had.
        let mut plan = [0.0; 5];
        ok(dmpc_mpc_plan(c.mpc, plan.as_mut_ptr(), 5));
    }
    for t in 4..8 {
        assert_eq!(step(&c, t, &mut xb, &mut tb), uninterrupted[t], "step {t}");
    }
}

#[test]
fn bad_blobs_and_buffers_are_statuses_that_change_nothing() {
    let h = create();
    let (mut x, mut theta) = ([0.0; 2], [0.1, 0.3]);
    for t in 0..3 {
        step(&h, t, &mut x, &mut theta);
    }
    let blob = save(dmpc_mpc_save, h.mpc);
    let fresh = create();
    let before = save(dmpc_mpc_save, fresh.mpc);
    unsafe {
        let mut short = vec![0u8; blob.len() - 1];
        let mut written = 7;
        expect_error(
            dmpc_mpc_save(h.mpc, short.as_mut_ptr(), short.len(), &mut written),
            DMPC_ERROR_LENGTH_MISMATCH,
            &format!("needs {}", blob.len()),
        );
        assert_eq!(written, 7, "a failed save must not write");
        expect_error(
            dmpc_mpc_save(h.mpc, null_mut(), 0, null_mut()),
            DMPC_ERROR_NULL_POINTER,
            "written",
        );
        expect_error(
            dmpc_mpc_save(h.mpc, null_mut(), 10, &mut written),
            DMPC_ERROR_NULL_POINTER,
            "buf",
        );
        expect_error(
            dmpc_mpc_save(null(), null_mut(), 0, &mut written),
            DMPC_ERROR_NULL_POINTER,
            "mpc",
        );
        expect_error(
            dmpc_mpc_restore(fresh.mpc, null(), 3),
            DMPC_ERROR_NULL_POINTER,
            "buf",
        );
        expect_error(
            dmpc_mpc_restore(fresh.mpc, blob.as_ptr(), blob.len() - 3),
            DMPC_ERROR_INVALID_ARGUMENT,
            "dmpc_mpc_restore: invalid argument: snapshot: truncated",
        );
        let mut corrupted = blob.clone();
        corrupted[50] ^= 1;
        expect_error(
            dmpc_mpc_restore(fresh.mpc, corrupted.as_ptr(), corrupted.len()),
            DMPC_ERROR_INVALID_ARGUMENT,
            "corrupted",
        );
        let estimator_blob = save(dmpc_estimator_save, h.estimator);
        expect_error(
            dmpc_mpc_restore(fresh.mpc, estimator_blob.as_ptr(), estimator_blob.len()),
            DMPC_ERROR_INVALID_ARGUMENT,
            "foreign",
        );
        expect_error(
            dmpc_mhe_restore(fresh.mhe, blob.as_ptr(), blob.len()),
            DMPC_ERROR_INVALID_ARGUMENT,
            "foreign",
        );
        expect_error(
            dmpc_estimator_restore(fresh.estimator, null(), 0),
            DMPC_ERROR_INVALID_ARGUMENT,
            "not a diffmpc snapshot",
        );
        // Before any solve the fresh controller has no plan; the failed restores gave it none.
        let mut plan = [0.0; 5];
        expect_error(
            dmpc_mpc_plan(fresh.mpc, plan.as_mut_ptr(), 5),
            DMPC_ERROR_INVALID_ARGUMENT,
            "",
        );
    }
    assert_eq!(save(dmpc_mpc_save, fresh.mpc), before);
}

#[test]
fn the_c_masked_push_follows_the_mhe_s_mask_contract() {
    let h = create();
    let (x, u) = ([0.1, 0.2], [0.3]);
    unsafe {
        expect_error(
            dmpc_estimator_push_masked(
                h.estimator,
                x.as_ptr(),
                2,
                u.as_ptr(),
                1,
                [f64::NAN, 0.0].as_ptr(),
                2,
                [1u8, 0].as_ptr(),
                2,
            ),
            DMPC_ERROR_NON_FINITE,
            "y[0]",
        );
        expect_error(
            dmpc_estimator_push_masked(
                h.estimator,
                x.as_ptr(),
                2,
                u.as_ptr(),
                1,
                [0.0, 0.0].as_ptr(),
                2,
                [1u8].as_ptr(),
                1,
            ),
            DMPC_ERROR_LENGTH_MISMATCH,
            "mask",
        );
        expect_error(
            dmpc_estimator_push_masked(
                h.estimator,
                x.as_ptr(),
                2,
                u.as_ptr(),
                1,
                [0.0, 0.0].as_ptr(),
                2,
                null(),
                2,
            ),
            DMPC_ERROR_NULL_POINTER,
            "valid",
        );
        // (NULL, 0): all valid, as dmpc_estimator_push.
        ok(dmpc_estimator_push_masked(
            h.estimator,
            x.as_ptr(),
            2,
            u.as_ptr(),
            1,
            [0.0, 0.5].as_ptr(),
            2,
            null(),
            0,
        ));
        let mut n = 0;
        ok(dmpc_estimator_record_count(h.estimator, &mut n));
        assert_eq!(n, 1);
    }
}
