//! The excitation term's prior information F₀ (issue 12, `Objective::set_excitation_prior`): the
//! term scores F₀ + ε I + Σ_k J_kᵀ R J_k. Checked here: F₀ enters the information and the loss
//! exactly; the plan gradient with F₀ against central differences at random plans, states and
//! priors; a window that already knows θ_0 (F₀ from a real estimator) steers the plan to excite
//! θ_1, and the mirror window the other way; invalid priors are refused and change nothing;
//! snapshots carry F₀ bit for bit; and the C export gives the Rust plan and refuses misuse.

use std::ffi::CString;
use std::ptr::{null, null_mut};

use crate::common;

use common::{dot, random_linear, rel_err, Rng};
use diffmpc::control::estimation::{Estimator, EstimatorOptions};
use diffmpc::control::mpc::{Mpc, MpcOptions, MpcSolver};
use diffmpc::control::objective::Objective;
use diffmpc::core::plant::Plant;
use diffmpc::ffi::boundary::last_error;
use diffmpc::ffi::mpc::*;
use diffmpc::ffi::plant::*;
use diffmpc::ffi::status::DmpcStatus::*;
use diffmpc::linear::LinearPlant;
use diffmpc::plants::plant_from_json;
use diffmpc::Error;
use nalgebra::DMatrix;

/// x⁺ = 0.5 x + u, y_0 = x_0 + x_1 (tracked), y_1 = θ_0 x_0 + θ_1 x_1 (θ = C.1.0, C.1.1): along a
/// plan J_k = ∂y_1,k/∂θ = x_k, so the plan informs θ_i through Σ_k x_i,k².
const PLANT: &str = r#"{"kind": "linear", "A": [[0.5, 0.0], [0.0, 0.5]],
  "B": [[1.0, 0.0], [0.0, 1.0]], "C": [[1.0, 1.0], [1.0, 1.0]], "x0": [1.0, 1.0],
  "parameters": ["C.1.0", "C.1.1"]}"#;

fn plant() -> Box<dyn Plant> {
    plant_from_json(PLANT).unwrap()
}

const TRACK_AND_EXCITE: &str = r#"{"terms":[
  {"type":"track","outputs":[0],"reference":2.0,"weight":10.0},
  {"type":"excitation","variant":"log_det","weight":0.05,"epsilon":1e-3,
   "output_weights":[0.0,1.0]}]}"#;

fn mpc(plant: Box<dyn Plant>, objective: &str, horizon: usize) -> Mpc {
    let d = plant.dims();
    Mpc::new(
        plant,
        MpcOptions {
            horizon,
            solver: MpcSolver::ProjectedQuasiNewton,
            learning_rate: 0.05,
            max_iterations: 100,
            ..MpcOptions::default()
        },
        Objective::from_json(objective, d.ny, d.nu).unwrap(),
    )
    .unwrap()
}

/// A random symmetric positive semidefinite p × p matrix of rank r: B Bᵀ, B p × r.
fn random_prior(rng: &mut Rng, p: usize, r: usize, scale: f64) -> DMatrix<f64> {
    let b = DMatrix::from_vec(p, r, rng.vector(p * r, -1.0, 1.0));
    &b * b.transpose() * scale
}

/// The information and the loss −w log det(F₀ + ε I + Σ_k x_k x_kᵀ) with the states rolled out
/// by hand, F₀ random and rank one (singular: ε keeps F definite).
#[test]
fn the_prior_enters_the_information_and_the_loss_exactly() {
    let mut rng = Rng(31);
    let objective = r#"{"terms":[{"type":"excitation","weight":0.3,"epsilon":0.25,
        "output_weights":[0.0,1.0]}]}"#;
    let mut m = mpc(plant(), objective, 4);
    let f0 = random_prior(&mut rng, 2, 1, 2.0);
    m.objective_mut()
        .set_excitation_prior(0, Some(&f0))
        .unwrap();
    let plan = rng.vector(8, -1.0, 1.0);
    let mut x = [0.8, -0.3];
    let mut want = DMatrix::<f64>::identity(2, 2) * 0.25 + &f0;
    for k in 0..4 {
        let xv = nalgebra::DVector::from_column_slice(&x);
        want += &xv * xv.transpose();
        x = [0.5 * x[0] + plan[2 * k], 0.5 * x[1] + plan[2 * k + 1]];
    }
    let theta = [1.3, 0.2];
    let got = m
        .plan_information(&[0.8, -0.3], &theta, &plan)
        .unwrap()
        .unwrap();
    // Sums of a few O(1) products: rounding ≈ 1e-16 of the largest entry.
    assert!((&got - &want).amax() < 1e-14, "{got} vs {want}");
    let mut g = vec![0.0; 8];
    let loss = m
        .loss_and_gradient(&[0.8, -0.3], &theta, &[0.0; 2], &plan, &mut g)
        .unwrap();
    let expected = -0.3 * want.determinant().ln();
    assert!(
        rel_err(loss, expected, 1e-300) < 1e-13,
        "{loss} vs {expected}"
    );
    // Cleared, the term is the plain one again.
    m.objective_mut().set_excitation_prior(0, None).unwrap();
    assert!(m.objective_mut().excitation_prior(0).unwrap().is_none());
    let plain = m
        .plan_information(&[0.8, -0.3], &theta, &plan)
        .unwrap()
        .unwrap();
    assert!((&plain + &f0 - &want).amax() < 1e-14);
}

/// The plan gradient with a prior against central differences, per component and along a random
/// direction, for every variant, at random plants, states, plans and rank-deficient priors.
#[test]
fn excitation_gradient_with_a_prior_matches_central_differences() {
    let mut rng = Rng(1212);
    let (nx, nu, ny, n) = (3, 2, 2, 4);
    for variant in ["log_det", "min_eig", "trace"] {
        for trial in 0..3 {
            let plant = random_linear(&mut rng, nx, nu, ny);
            let p = plant.dims().ntheta;
            let theta: Vec<f64> = plant
                .nominal_theta()
                .iter()
                .map(|t| t + rng.uniform(-0.2, 0.2))
                .collect();
            let objective = format!(
                r#"{{"terms":[{{"type":"track","outputs":"all","reference":0.1}},
                   {{"type":"excitation","variant":"{variant}","weight":0.3,"epsilon":1e-2,
                     "output_weights":[1.0,0.5]}}]}}"#
            );
            let mut m = mpc(Box::new(plant), &objective, n);
            // Rank p − 2: the prior knows most directions, the plan must supply the rest.
            let f0 = random_prior(&mut rng, p, p - 2, 0.5);
            m.objective_mut()
                .set_excitation_prior(1, Some(&f0))
                .unwrap();
            let x0 = rng.vector(nx, -1.0, 1.0);
            let u_prev = vec![0.0; nu];
            let v = rng.vector(n * nu, -1.0, 1.0);
            let mut g = vec![0.0; v.len()];
            m.loss_and_gradient(&x0, &theta, &u_prev, &v, &mut g)
                .unwrap();
            let mut scratch = vec![0.0; v.len()];
            let mut loss = |w: &[f64]| {
                m.loss_and_gradient(&x0, &theta, &u_prev, w, &mut scratch)
                    .unwrap()
            };
            // h = 1e-5 on O(1) plans: truncation ≈ h² L''' ≈ 1e-10, rounding ≈ 1e-16/h ≈ 1e-11.
            let h = 1e-5;
            let gnorm = g.iter().map(|a| a.abs()).fold(0.0, f64::max);
            let mut worst = 0.0f64;
            for i in 0..v.len() {
                let (mut vp, mut vm) = (v.clone(), v.clone());
                vp[i] += h;
                vm[i] -= h;
                let fd = (loss(&vp) - loss(&vm)) / (2.0 * h);
                worst = worst.max(rel_err(g[i], fd, gnorm));
            }
            assert!(worst < 1e-6, "{variant} trial {trial}: worst {worst:e}");
            let d = rng.vector(v.len(), -1.0, 1.0);
            let vp: Vec<f64> = v.iter().zip(&d).map(|(a, b)| a + h * b).collect();
            let vm: Vec<f64> = v.iter().zip(&d).map(|(a, b)| a - h * b).collect();
            let fd = (loss(&vp) - loss(&vm)) / (2.0 * h);
            let directional = rel_err(dot(&g, &d), fd, 1e-8);
            assert!(directional < 1e-6, "{variant}: directional {directional:e}");
            eprintln!(
                "{variant} trial {trial}: per component {worst:.1e}, directional {directional:.1e}"
            );
        }
    }
}

/// The window's information from a real estimator: records with x_1 = 0 teach θ_0 only (F₀ =
/// diag(Σ x_0², 0)), records with x_0 = 0 teach θ_1 only.
fn window_information(known: usize) -> DMatrix<f64> {
    let mut est = Estimator::new(plant(), EstimatorOptions::default()).unwrap();
    for k in 0..6 {
        let a = 0.4 + 0.1 * k as f64;
        let mut x = [0.0; 2];
        x[known] = a;
        let y = [x[0] + x[1], 1.5 * x[0] + 0.5 * x[1]];
        est.push(&x, &[0.5, 0.5], &y).unwrap();
    }
    est.information(&[1.0, 1.0]).unwrap()
}

/// Σ_k x_i,k² of the rolled-out plan (k = 0..N−1, x_0 = x̂): what it teaches about θ_i.
fn plan_information_per_parameter(x_hat: [f64; 2], plan: &[f64]) -> [f64; 2] {
    let (mut x, mut info) = (x_hat, [0.0; 2]);
    for u in plan.chunks(2) {
        info[0] += x[0] * x[0];
        info[1] += x[1] * x[1];
        x = [0.5 * x[0] + u[0], 0.5 * x[1] + u[1]];
    }
    info
}

/// At the set point x = (1, 1), u = (0.5, 0.5) the plain term sees a symmetric problem. With the
/// window's information as its prior it must steer the plan towards the parameter the window
/// lacks: more Σ x_1² when the window knows θ_0, more Σ x_0² when it knows θ_1 (the tracking of
/// y_0 = x_0 + x_1 makes the two a trade-off).
#[test]
fn the_prior_steers_the_plan_to_the_parameter_the_window_lacks() {
    let (x, theta, u_prev) = ([1.0, 1.0], [1.0, 1.0], [0.5, 0.5]);
    let solve = |prior: Option<&DMatrix<f64>>| {
        let mut m = mpc(plant(), TRACK_AND_EXCITE, 5);
        m.set_bounds(&[0.0, 0.0], &[1.0, 1.0], &[f64::INFINITY; 2])
            .unwrap();
        m.objective_mut().set_excitation_prior(1, prior).unwrap();
        m.solve(&x, &theta, &u_prev).unwrap();
        let plan = m.plan().to_vec();
        (plan_information_per_parameter(x, &plan), plan)
    };
    let knows_0 = window_information(0);
    let knows_1 = window_information(1);
    assert_eq!(knows_0[(1, 1)], 0.0);
    assert_eq!(knows_1[(0, 0)], 0.0);
    assert!(knows_0[(0, 0)] > 1.0 && knows_1[(1, 1)] > 1.0);
    let (none, plan_none) = solve(None);
    let (lacks_1, plan_lacks_1) = solve(Some(&knows_0));
    let (lacks_0, plan_lacks_0) = solve(Some(&knows_1));
    eprintln!(
        "no prior:    Σx0² = {:.4}, Σx1² = {:.4}, plan {plan_none:.3?}",
        none[0], none[1]
    );
    eprintln!(
        "knows θ_0:   Σx0² = {:.4}, Σx1² = {:.4}, plan {plan_lacks_1:.3?}",
        lacks_1[0], lacks_1[1]
    );
    eprintln!(
        "knows θ_1:   Σx0² = {:.4}, Σx1² = {:.4}, plan {plan_lacks_0:.3?}",
        lacks_0[0], lacks_0[1]
    );
    // Each prior tilts the plan towards its missing parameter, clearly (not by rounding) ...
    assert!(lacks_1[1] > 1.2 * lacks_1[0], "knows θ_0: {lacks_1:?}");
    assert!(lacks_0[0] > 1.2 * lacks_0[1], "knows θ_1: {lacks_0:?}");
    // ... and the missing parameter gets more than the plain term gives it.
    assert!(lacks_1[1] > none[1], "{lacks_1:?} vs no prior {none:?}");
    assert!(lacks_0[0] > none[0], "{lacks_0:?} vs no prior {none:?}");
    // The problem is symmetric under swapping the two states: the two plans mirror each other.
    for (a, b) in plan_lacks_1.chunks(2).zip(plan_lacks_0.chunks(2)) {
        assert!((a[0] - b[1]).abs() < 1e-6 && (a[1] - b[0]).abs() < 1e-6);
    }
}

#[test]
fn invalid_priors_are_refused_and_change_nothing() {
    let mut m = mpc(plant(), TRACK_AND_EXCITE, 3);
    let good = DMatrix::from_row_slice(2, 2, &[2.0, 0.5, 0.5, 1.0]);
    m.objective_mut()
        .set_excitation_prior(1, Some(&good))
        .unwrap();
    let cases: [(usize, DMatrix<f64>, &str); 6] = [
        (
            1,
            DMatrix::from_row_slice(2, 2, &[1.0, 0.5, 0.4, 1.0]),
            "symmetric",
        ),
        (
            1,
            DMatrix::from_row_slice(2, 2, &[1.0, 2.0, 2.0, 1.0]),
            "semidefinite",
        ),
        (
            1,
            DMatrix::from_row_slice(2, 2, &[f64::NAN, 0.0, 0.0, 1.0]),
            "finite",
        ),
        (1, DMatrix::from_row_slice(1, 2, &[1.0, 0.0]), "square"),
        (0, good.clone(), "not an excitation term"),
        (7, good.clone(), "does not exist"),
    ];
    for (term, prior, needle) in cases {
        let err = m
            .objective_mut()
            .set_excitation_prior(term, Some(&prior))
            .unwrap_err();
        assert!(err.to_string().contains(needle), "{needle}: {err}");
        assert_eq!(m.objective_mut().excitation_prior(1).unwrap(), Some(&good));
    }
    // Near-symmetric and near-semidefinite within rounding are accepted, stored symmetrised.
    let rounded = DMatrix::from_row_slice(2, 2, &[1.0, 1.0 + 1e-14, 1.0, 1.0 - 1e-14]);
    m.objective_mut()
        .set_excitation_prior(1, Some(&rounded))
        .unwrap();
    let stored = m.objective_mut().excitation_prior(1).unwrap().unwrap();
    assert_eq!(stored[(0, 1)], stored[(1, 0)]);
    // A square prior of the wrong size is refused when the term meets the plant (ntheta = 2).
    let three = DMatrix::<f64>::identity(3, 3);
    m.objective_mut()
        .set_excitation_prior(1, Some(&three))
        .unwrap();
    let err = m.solve(&[1.0, 1.0], &[1.0, 1.0], &[0.5, 0.5]).unwrap_err();
    assert!(
        matches!(&err, Error::LengthMismatch(msg) if msg.contains("3×3") && msg.contains("ntheta = 2")),
        "{err}"
    );
}

/// F₀ is run-time state: a snapshot carries it bit for bit (and its absence), so a restored
/// controller plans exactly as the saved one.
#[test]
fn snapshots_carry_the_prior() {
    let mut rng = Rng(5150);
    let plant: LinearPlant = random_linear(&mut rng, 3, 2, 2);
    let p = plant.dims().ntheta;
    let objective = r#"{"terms":[{"type":"track","outputs":"all","reference":0.1},
        {"type":"excitation","weight":0.3,"epsilon":1e-2}]}"#;
    let mut saved = mpc(Box::new(plant.clone()), objective, 4);
    let f0 = random_prior(&mut rng, p, p - 1, 0.7);
    saved
        .objective_mut()
        .set_excitation_prior(1, Some(&f0))
        .unwrap();
    let blob = saved.save();
    let mut restored = mpc(Box::new(plant.clone()), objective, 4);
    restored.restore(&blob).unwrap();
    let stored = saved.objective_mut().excitation_prior(1).unwrap().cloned();
    let back = restored
        .objective_mut()
        .excitation_prior(1)
        .unwrap()
        .cloned();
    let bits = |m: &DMatrix<f64>| m.iter().map(|a| a.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&back.unwrap()), bits(&stored.unwrap()));
    let (x0, theta) = (rng.vector(3, -1.0, 1.0), plant.nominal_theta());
    let v = rng.vector(8, -1.0, 1.0);
    let (mut g1, mut g2) = (vec![0.0; 8], vec![0.0; 8]);
    let l1 = saved
        .loss_and_gradient(&x0, &theta, &[0.0; 2], &v, &mut g1)
        .unwrap();
    let l2 = restored
        .loss_and_gradient(&x0, &theta, &[0.0; 2], &v, &mut g2)
        .unwrap();
    assert_eq!(l1.to_bits(), l2.to_bits());
    assert_eq!(g1, g2);
    // A blob saved without a prior clears one.
    let plain = mpc(Box::new(plant), objective, 4).save();
    restored.restore(&plain).unwrap();
    assert!(restored
        .objective_mut()
        .excitation_prior(1)
        .unwrap()
        .is_none());
    // A payload whose prior is not square is refused, and the restore changes nothing.
    restored.restore(&blob).unwrap();
    let mut bad = blob.clone();
    // The payload ends with the prior (a length prefix then p² doubles) and the one-byte flag
    // "no carried Adam moments". Shorten the prior by one double (length p² − 1), fix the
    // payload length and the checksum.
    assert_eq!(bad[bad.len() - 9], 0, "the moments flag");
    let body = bad.len() - 8 - 1;
    let prefix = body - 8 * p * p - 8;
    let n = u64::from_le_bytes(bad[prefix..prefix + 8].try_into().unwrap());
    assert_eq!(n as usize, p * p);
    bad[prefix..prefix + 8].copy_from_slice(&(n - 1).to_le_bytes());
    bad.drain(body - 8..body);
    let payload_len = u64::from_le_bytes(bad[32..40].try_into().unwrap()) - 8;
    bad[32..40].copy_from_slice(&payload_len.to_le_bytes());
    let end = bad.len() - 8;
    let sum = diffmpc::core::snapshot::checksum(&bad[..end]);
    bad[end..].copy_from_slice(&sum.to_le_bytes());
    let err = restored.restore(&bad).unwrap_err().to_string();
    assert!(err.contains("not a square"), "{err}");
    assert!(restored
        .objective_mut()
        .excitation_prior(1)
        .unwrap()
        .is_some());
}

/// `dmpc_mpc_set_excitation_prior` (row-major ntheta² values) plans as the Rust setter does;
/// (NULL, 0) clears; wrong lengths, NaN, other terms and NULL handles are refused.
#[test]
fn the_c_export_sets_the_prior_as_the_rust_api_and_refuses_misuse() {
    let config = CString::new(PLANT).unwrap();
    let mut p = null_mut();
    assert_eq!(
        unsafe { dmpc_plant_create(config.as_ptr(), &mut p) },
        DMPC_OK
    );
    let json = CString::new(TRACK_AND_EXCITE).unwrap();
    let mut m = null_mut();
    assert_eq!(
        unsafe { dmpc_mpc_create(p, null(), json.as_ptr(), &mut m) },
        DMPC_OK,
        "{}",
        last_error()
    );
    // Row-major [[4, 1], [1, 0.5]].
    let prior = [4.0, 1.0, 1.0, 0.5];
    assert_eq!(
        unsafe { dmpc_mpc_set_excitation_prior(m, 1, prior.as_ptr(), 4) },
        DMPC_OK,
        "{}",
        last_error()
    );
    let mut rust = Mpc::new(
        plant(),
        MpcOptions::default(),
        Objective::from_json(TRACK_AND_EXCITE, 2, 2).unwrap(),
    )
    .unwrap();
    let f0 = DMatrix::from_row_slice(2, 2, &prior);
    rust.objective_mut()
        .set_excitation_prior(1, Some(&f0))
        .unwrap();
    let (x, theta, u_prev) = ([1.0, 1.0], [1.0, 1.0], [0.5, 0.5]);
    let solve = |m: *mut DmpcMpc| {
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
        u
    };
    assert_eq!(
        solve(m).to_vec(),
        rust.solve(&x, &theta, &u_prev).unwrap().u_apply
    );
    let refuse = |status, expected, needle: &str| {
        assert_eq!(status, expected, "{needle}: {}", last_error());
        assert!(last_error().contains(needle), "{needle}: {}", last_error());
    };
    let (nan, indefinite) = ([f64::NAN, 0.0, 0.0, 1.0], [1.0, 2.0, 2.0, 1.0]);
    unsafe {
        let status = dmpc_mpc_set_excitation_prior(m, 1, prior.as_ptr(), 3);
        refuse(status, DMPC_ERROR_LENGTH_MISMATCH, "expected 4");
        let status = dmpc_mpc_set_excitation_prior(m, 1, nan.as_ptr(), 4);
        refuse(status, DMPC_ERROR_NON_FINITE, "prior[0]");
        let status = dmpc_mpc_set_excitation_prior(m, 1, indefinite.as_ptr(), 4);
        refuse(status, DMPC_ERROR_INVALID_ARGUMENT, "semidefinite");
        let status = dmpc_mpc_set_excitation_prior(m, 0, prior.as_ptr(), 4);
        refuse(
            status,
            DMPC_ERROR_INVALID_ARGUMENT,
            "not an excitation term",
        );
        let status = dmpc_mpc_set_excitation_prior(m, 1, null(), 4);
        refuse(status, DMPC_ERROR_NULL_POINTER, "prior");
        let status = dmpc_mpc_set_excitation_prior(null_mut(), 1, prior.as_ptr(), 4);
        refuse(status, DMPC_ERROR_NULL_POINTER, "mpc");
    }
    // The refusals changed nothing: the next solve is still the prior's plan.
    assert_eq!(
        solve(m).to_vec(),
        rust.solve(&x, &theta, &u_prev).unwrap().u_apply
    );
    // (NULL, 0) clears it: the plan is the plain term's.
    assert_eq!(
        unsafe { dmpc_mpc_set_excitation_prior(m, 1, null(), 0) },
        DMPC_OK
    );
    rust.objective_mut().set_excitation_prior(1, None).unwrap();
    assert_eq!(
        solve(m).to_vec(),
        rust.solve(&x, &theta, &u_prev).unwrap().u_apply
    );
    unsafe {
        dmpc_mpc_free(m);
        dmpc_plant_free(p);
    }
}
