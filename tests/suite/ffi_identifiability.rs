//! The identifiability calls of the C ABI (`dmpc_estimator_information`,
//! `dmpc_estimator_diagnostics`) give exactly what the Rust API gives, report a singular
//! information matrix with DMPC_OK in finite numbers (rank, reciprocal condition 0, standard
//! error −1), and refuse bad pointers, lengths and struct sizes; an MPC created through the ABI with an excitation term gives the Rust MPC's plan, and `dmpc_mpc_plan_information` the Rust
//! `Mpc::plan_information`.

use std::ffi::CString;
use std::ptr::{null, null_mut};

use diffmpc::control::estimation::{Estimator, EstimatorOptions};
use diffmpc::control::mpc::{Mpc, MpcOptions};
use diffmpc::control::objective::Objective;
use diffmpc::ffi::boundary::last_error;
use diffmpc::ffi::estimator::*;
use diffmpc::ffi::mpc::*;
use diffmpc::ffi::plant::*;
use diffmpc::ffi::status::DmpcStatus::{self, *};
use diffmpc::plants::plant_from_json;

/// y_1 = θ_0 x_0 + θ_1 x_1 (C.1.0, C.1.1); x⁺ = 0.5 x + u.
const PLANT: &str = r#"{"kind": "linear", "A": [[0.5, 0.0], [0.0, 0.5]],
  "B": [[1.0, 0.0], [0.0, 1.0]], "C": [[1.0, 1.0], [1.0, 1.0]], "x0": [1.0, 1.0],
  "parameters": ["C.1.0", "C.1.1"]}"#;

fn plant() -> *mut DmpcPlant {
    let config = CString::new(PLANT).unwrap();
    let mut p = null_mut();
    assert_eq!(
        unsafe { dmpc_plant_create(config.as_ptr(), &mut p) },
        DMPC_OK
    );
    p
}

/// Records (x, u, y); `distinct` = false keeps x_0 = x_1 (a rank-one window).
fn records(distinct: bool) -> Vec<[f64; 6]> {
    (0..6)
        .map(|k| {
            let a = 0.3 + 0.1 * k as f64;
            let b = if distinct { (k as f64).sin() } else { a };
            [
                a,
                b,
                0.2,
                -0.1,
                a + b,
                1.5 * a + 0.5 * b + 1e-3 * (k as f64).cos(),
            ]
        })
        .collect()
}

fn both(distinct: bool) -> (*mut DmpcEstimator, Estimator) {
    let p = plant();
    let mut e = null_mut();
    assert_eq!(unsafe { dmpc_estimator_create(p, null(), &mut e) }, DMPC_OK);
    unsafe { dmpc_plant_free(p) };
    let mut rust =
        Estimator::new(plant_from_json(PLANT).unwrap(), EstimatorOptions::default()).unwrap();
    for r in records(distinct) {
        assert_eq!(
            unsafe {
                dmpc_estimator_push(e, r.as_ptr(), 2, r[2..].as_ptr(), 2, r[4..].as_ptr(), 2)
            },
            DMPC_OK
        );
        rust.push(&r[..2], &r[2..4], &r[4..]).unwrap();
    }
    (e, rust)
}

fn empty_info() -> DmpcIdentifiability {
    DmpcIdentifiability {
        struct_size: std::mem::size_of::<DmpcIdentifiability>(),
        ntheta: 0,
        rank: 0,
        residual_count: 0,
        min_eigenvalue: 0.0,
        max_eigenvalue: 0.0,
        reciprocal_condition: 0.0,
        reciprocal_condition_phi: 0.0,
        sigma2: 0.0,
    }
}

fn expect_error(status: DmpcStatus, expected: DmpcStatus, needle: &str) {
    assert_eq!(status, expected, "message: {}", last_error());
    assert!(
        last_error().contains(needle),
        "{:?} lacks {needle:?}",
        last_error()
    );
}

#[test]
fn information_and_diagnostics_equal_the_rust_ones() {
    let (e, mut rust) = both(true);
    let theta = [1.2, 0.7];
    let mut f = [0.0; 4];
    assert_eq!(
        unsafe { dmpc_estimator_information(e, theta.as_ptr(), 2, f.as_mut_ptr(), 4) },
        DMPC_OK
    );
    let want = rust.information(&theta).unwrap();
    assert_eq!(f, [want[(0, 0)], want[(0, 1)], want[(1, 0)], want[(1, 1)]]);
    let (mut info, mut eig, mut se, mut corr) = (empty_info(), [0.0; 2], [0.0; 2], [0.0; 4]);
    let status = unsafe {
        dmpc_estimator_diagnostics(
            e,
            theta.as_ptr(),
            2,
            &mut info,
            eig.as_mut_ptr(),
            2,
            se.as_mut_ptr(),
            2,
            corr.as_mut_ptr(),
            4,
        )
    };
    assert_eq!(status, DMPC_OK, "{}", last_error());
    let d = rust.diagnostics(&theta).unwrap();
    assert_eq!((info.ntheta, info.rank, info.residual_count), (2, 2, 12));
    assert_eq!(info.reciprocal_condition, d.reciprocal_condition);
    assert!(info.reciprocal_condition > 0.0);
    assert_eq!(info.min_eigenvalue, d.min_eigenvalue);
    assert_eq!(info.sigma2, d.sigma2);
    assert_eq!(eig.to_vec(), d.eigenvalues);
    assert_eq!(se.to_vec(), d.standard_errors);
    assert_eq!(corr[1], d.correlation[(0, 1)]);
    // Every array is optional.
    let mut info2 = empty_info();
    let status = unsafe {
        dmpc_estimator_diagnostics(
            e,
            theta.as_ptr(),
            2,
            &mut info2,
            null_mut(),
            0,
            null_mut(),
            0,
            null_mut(),
            0,
        )
    };
    assert_eq!(status, DMPC_OK);
    assert_eq!(info2, info);
    unsafe { dmpc_estimator_free(e) };
}

#[test]
fn a_rank_one_window_is_reported_in_finite_numbers_with_ok_status() {
    let (e, _) = both(false);
    let theta = [1.0, 1.0];
    let (mut info, mut se, mut corr) = (empty_info(), [0.0; 2], [0.0; 4]);
    let status = unsafe {
        dmpc_estimator_diagnostics(
            e,
            theta.as_ptr(),
            2,
            &mut info,
            null_mut(),
            0,
            se.as_mut_ptr(),
            2,
            corr.as_mut_ptr(),
            4,
        )
    };
    assert_eq!(status, DMPC_OK, "{}", last_error());
    assert_eq!(info.rank, 1);
    assert_eq!(info.reciprocal_condition, 0.0);
    // θ_0 + θ_1 is known, each alone is not: no finite standard error for either.
    assert_eq!(se, [-1.0; 2]);
    assert_eq!(corr, [0.0; 4]);
    unsafe { dmpc_estimator_free(e) };
}

#[test]
fn misuse_is_refused_with_a_message() {
    let (e, _) = both(true);
    let theta = [1.0, 1.0];
    let mut f = [0.0; 3];
    expect_error(
        unsafe { dmpc_estimator_information(e, theta.as_ptr(), 2, f.as_mut_ptr(), 3) },
        DMPC_ERROR_LENGTH_MISMATCH,
        "info has length 3, expected 4",
    );
    expect_error(
        unsafe { dmpc_estimator_information(null_mut(), theta.as_ptr(), 2, f.as_mut_ptr(), 4) },
        DMPC_ERROR_NULL_POINTER,
        "estimator",
    );
    let mut info = empty_info();
    expect_error(
        unsafe {
            dmpc_estimator_diagnostics(
                e,
                theta.as_ptr(),
                2,
                null_mut(),
                null_mut(),
                0,
                null_mut(),
                0,
                null_mut(),
                0,
            )
        },
        DMPC_ERROR_NULL_POINTER,
        "out",
    );
    info.struct_size = 8;
    expect_error(
        unsafe {
            dmpc_estimator_diagnostics(
                e,
                theta.as_ptr(),
                2,
                &mut info,
                null_mut(),
                0,
                null_mut(),
                0,
                null_mut(),
                0,
            )
        },
        DMPC_ERROR_INVALID_ARGUMENT,
        "struct_size is 8",
    );
    let mut info = empty_info();
    let mut eig = [0.0; 3];
    expect_error(
        unsafe {
            dmpc_estimator_diagnostics(
                e,
                theta.as_ptr(),
                2,
                &mut info,
                eig.as_mut_ptr(),
                3,
                null_mut(),
                0,
                null_mut(),
                0,
            )
        },
        DMPC_ERROR_LENGTH_MISMATCH,
        "eigenvalues has length 3",
    );
    let nan = [f64::NAN, 1.0];
    expect_error(
        unsafe {
            dmpc_estimator_diagnostics(
                e,
                nan.as_ptr(),
                2,
                &mut info,
                null_mut(),
                0,
                null_mut(),
                0,
                null_mut(),
                0,
            )
        },
        DMPC_ERROR_NON_FINITE,
        "theta",
    );
    // A failed call writes nothing.
    assert_eq!(info, empty_info());
    unsafe { dmpc_estimator_free(e) };
}

#[test]
fn an_excitation_objective_through_the_abi_plans_as_the_rust_mpc() {
    let objective = r#"{"terms":[{"type":"track","outputs":[0],"reference":2.0,"weight":10.0},
        {"type":"excitation","variant":"log_det","weight":0.05,"epsilon":1e-3,
         "output_weights":[0.0,1.0]}]}"#;
    let p = plant();
    let json = CString::new(objective).unwrap();
    let mut m = null_mut();
    assert_eq!(
        unsafe { dmpc_mpc_create(p, null(), json.as_ptr(), &mut m) },
        DMPC_OK,
        "{}",
        last_error()
    );
    let mut rust = Mpc::new(
        plant_from_json(PLANT).unwrap(),
        MpcOptions::default(),
        Objective::from_json(objective, 2, 2).unwrap(),
    )
    .unwrap();
    let (x, theta, u_prev) = ([1.0, 1.0], [1.0, 1.0], [0.5, 0.5]);
    let mut u = [0.0; 2];
    let status = unsafe {
        dmpc_mpc_solve(
            m,
            x.as_ptr(),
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
    let want = rust.solve(&x, &theta, &u_prev).unwrap().u_apply;
    assert_eq!(u.to_vec(), want);
    // The term moved the plan off the set point (0.5, 0.5), where plain MPC stays.
    assert!((u[0] - u[1]).abs() > 1e-3, "u = {u:?}");
    unsafe {
        dmpc_mpc_free(m);
        dmpc_plant_free(p);
    }
}

#[test]
fn plan_information_through_the_abi_is_the_rust_one_and_refuses_bad_calls() {
    let objective = r#"{"terms":[{"type":"track","outputs":[0],"reference":2.0,"weight":10.0},
        {"type":"excitation","variant":"log_det","weight":0.05,"epsilon":1e-3,
         "output_weights":[0.5,1.0]}]}"#;
    let p = plant();
    let json = CString::new(objective).unwrap();
    let mut m = null_mut();
    assert_eq!(
        unsafe { dmpc_mpc_create(p, null(), json.as_ptr(), &mut m) },
        DMPC_OK,
        "{}",
        last_error()
    );
    let mut rust = Mpc::new(
        plant_from_json(PLANT).unwrap(),
        MpcOptions::default(),
        Objective::from_json(objective, 2, 2).unwrap(),
    )
    .unwrap();
    let horizon = MpcOptions::default().horizon;
    let plan: Vec<f64> = (0..2 * horizon).map(|i| (0.7 * i as f64).sin()).collect();
    let (x, theta) = ([1.0, -0.5], [1.2, 0.8]);
    let call = |plan: &[f64], f: &mut [f64]| unsafe {
        dmpc_mpc_plan_information(
            m,
            x.as_ptr(),
            2,
            theta.as_ptr(),
            2,
            plan.as_ptr(),
            plan.len(),
            f.as_mut_ptr(),
            f.len(),
        )
    };
    let mut f = [0.0; 4];
    assert_eq!(call(&plan, &mut f), DMPC_OK, "{}", last_error());
    let want = rust.plan_information(&x, &theta, &plan).unwrap().unwrap();
    for i in 0..2 {
        for j in 0..2 {
            assert_eq!(f[2 * i + j], want[(i, j)]);
        }
    }
    // ε I is there and the plan adds to it: the information is above ε in both directions.
    assert!(f[0] > 1e-3 && f[3] > 1e-3 && f[1] == f[2], "{f:?}");
    // Wrong lengths, NULLs and a non-finite plan are refused, naming the argument; nothing
    // is written.
    let mut untouched = [7.0; 4];
    assert_eq!(call(&plan, &mut untouched[..3]), DMPC_ERROR_LENGTH_MISMATCH);
    assert!(last_error().contains("info"), "{}", last_error());
    assert_eq!(call(&plan[1..], &mut untouched), DMPC_ERROR_LENGTH_MISMATCH);
    assert!(last_error().contains("plan"), "{}", last_error());
    let mut bad = plan.clone();
    bad[3] = f64::NAN;
    assert_ne!(call(&bad, &mut untouched), DMPC_OK);
    assert_eq!(untouched, [7.0; 4]);
    assert_eq!(
        unsafe {
            dmpc_mpc_plan_information(
                null_mut(),
                x.as_ptr(),
                2,
                theta.as_ptr(),
                2,
                plan.as_ptr(),
                plan.len(),
                untouched.as_mut_ptr(),
                4,
            )
        },
        DMPC_ERROR_NULL_POINTER
    );
    unsafe { dmpc_mpc_free(m) };
    // Without an excitation term there is no information to report.
    let plain =
        CString::new(r#"{"terms":[{"type":"track","outputs":[0],"reference":2.0}]}"#).unwrap();
    let mut m = null_mut();
    assert_eq!(
        unsafe { dmpc_mpc_create(p, null(), plain.as_ptr(), &mut m) },
        DMPC_OK
    );
    let status = unsafe {
        dmpc_mpc_plan_information(
            m,
            x.as_ptr(),
            2,
            theta.as_ptr(),
            2,
            plan.as_ptr(),
            plan.len(),
            untouched.as_mut_ptr(),
            4,
        )
    };
    assert_eq!(status, DMPC_ERROR_INVALID_ARGUMENT);
    assert!(last_error().contains("excitation"), "{}", last_error());
    assert_eq!(untouched, [7.0; 4]);
    unsafe {
        dmpc_mpc_free(m);
        dmpc_plant_free(p);
    }
}
