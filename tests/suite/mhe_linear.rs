//! Moving-horizon estimation (paper eq. 8) on the linear plant, where the window problem is a
//! linear least-squares problem with a closed-form solution: the MHE must reproduce it, its error
//! must be consistent with the posterior covariance, masks must remove exactly the masked
//! readings, the arrival prior must move with the window, and the coupled (x, θ) problem must
//! recover both.

#![allow(clippy::needless_range_loop)]

use crate::common;

use common::{rel_err, Rng};
use diffmpc::control::mhe::{Mhe, MheOptions, MheSolver};
use diffmpc::linear::LinearPlant;
use diffmpc::Plant;
use nalgebra::{DMatrix, DVector};

const NX: usize = 3;
const NU: usize = 2;
const NY: usize = 2;
const L: usize = 6;

/// The matrices and the plant built from them (θ = B[0][0], nominal).
struct System {
    a: DMatrix<f64>,
    b: DMatrix<f64>,
    c: DMatrix<f64>,
    d: DMatrix<f64>,
    plant: LinearPlant,
    theta: Vec<f64>,
}

fn system(seed: u64) -> System {
    let mut rng = Rng(seed);
    let [a, b, c, d] = common::random_stable_blocks(&mut rng, NX, NU, NY, 0.95);
    let plant = LinearPlant::new(
        a.clone(),
        b.clone(),
        c.clone(),
        d.clone(),
        NX,
        NU,
        NY,
        &["B.0.0"],
    )
    .unwrap()
    .with_initial_state(rng.vector(NX, -1.0, 1.0));
    System {
        a: DMatrix::from_row_slice(NX, NX, &a),
        b: DMatrix::from_row_slice(NX, NU, &b),
        c: DMatrix::from_row_slice(NY, NX, &c),
        d: DMatrix::from_row_slice(NY, NU, &d),
        theta: vec![b[0]],
        plant,
    }
}

/// Inputs, true window-start state, and noisy readings of a window.
struct Data {
    u: Vec<Vec<f64>>,
    y: Vec<Vec<f64>>,
    z_true: DVector<f64>,
}

fn simulate(s: &System, z_true: DVector<f64>, noise: &[f64], rng: &mut Rng) -> Data {
    let mut x = z_true.clone();
    let (mut us, mut ys) = (Vec::new(), Vec::new());
    for _ in 0..L {
        let u = DVector::from_vec(rng.vector(NU, -1.0, 1.0));
        let y = &s.c * &x + &s.d * &u;
        ys.push(
            (0..NY)
                .map(|j| y[j] + noise[j] * rng.gaussian())
                .collect::<Vec<_>>(),
        );
        x = &s.a * &x + &s.b * &u;
        us.push(u.as_slice().to_vec());
    }
    Data {
        u: us,
        y: ys,
        z_true,
    }
}

/// The window's batch least-squares solution, from the matrices alone: with ŷ_k = C A^k z + c_k,
/// (P + Σ Φ_kᵀ R_k Φ_k) z = P x̄ + Σ Φ_kᵀ R_k (y_k − c_k), Φ_k = C A^k; then x̂_t = A^L z + Σ …
/// Returns (z, x̂_t, the normal matrix = the inverse posterior covariance of z).
fn batch_solution(
    s: &System,
    data: &Data,
    prior: &DVector<f64>,
    p: &[f64],
    r: &[Vec<f64>],
) -> (DVector<f64>, DVector<f64>, DMatrix<f64>) {
    let mut normal = DMatrix::from_diagonal(&DVector::from_column_slice(p));
    let mut rhs = DVector::from_iterator(NX, (0..NX).map(|i| p[i] * prior[i]));
    let mut power = DMatrix::<f64>::identity(NX, NX);
    let mut forced = DVector::<f64>::zeros(NX);
    for k in 0..L {
        let u = DVector::from_column_slice(&data.u[k]);
        let phi = &s.c * &power;
        let offset = &s.c * &forced + &s.d * &u;
        let weights = DMatrix::from_diagonal(&DVector::from_column_slice(&r[k]));
        let y = DVector::from_column_slice(&data.y[k]);
        normal += phi.transpose() * &weights * &phi;
        rhs += phi.transpose() * &weights * (y - offset);
        forced = &s.a * forced + &s.b * &u;
        power = &s.a * power;
    }
    let z = normal
        .clone()
        .cholesky()
        .expect("positive definite")
        .solve(&rhs);
    let x_final = power * &z + forced;
    (z, x_final, normal)
}

fn options(solver: MheSolver) -> MheOptions {
    MheOptions {
        window: L,
        solver,
        max_iterations: if solver == MheSolver::Lbfgsb { 500 } else { 20 },
        tolerance: if solver == MheSolver::Lbfgsb {
            1e-13
        } else {
            1e-15
        },
        ..MheOptions::default()
    }
}

fn mhe_for(s: &System, solver: MheSolver, prior: &DVector<f64>, p: &[f64], r: &[f64]) -> Mhe {
    let mut mhe = Mhe::new(Box::new(s.plant.clone()), options(solver)).unwrap();
    mhe.set_arrival_prior(prior.as_slice(), p).unwrap();
    mhe.set_output_weights(r).unwrap();
    mhe
}

#[test]
fn mhe_equals_the_batch_least_squares_solution_with_either_solver() {
    let s = system(1);
    let mut rng = Rng(2);
    let z_true = DVector::from_vec(rng.vector(NX, -1.0, 1.0));
    let data = simulate(&s, z_true, &[0.05, 0.02], &mut rng);
    let prior = DVector::from_vec(rng.vector(NX, -1.0, 1.0));
    let (p, r) = ([0.7, 2.0, 0.3], [400.0, 2500.0]);
    let r_rows = vec![r.to_vec(); L];
    let (z, x_final, _) = batch_solution(&s, &data, &prior, &p, &r_rows);
    for (solver, tolerance) in [
        (MheSolver::LevenbergMarquardt, 1e-9),
        (MheSolver::Lbfgsb, 1e-7),
    ] {
        let mut mhe = mhe_for(&s, solver, &prior, &p, &r);
        for k in 0..L {
            mhe.push(&data.u[k], &data.y[k], None).unwrap();
        }
        let mut theta = s.theta.clone();
        let info = mhe.estimate(&mut theta).unwrap();
        assert_eq!(theta, s.theta, "θ is not estimated in the decoupled mode");
        for i in 0..NX {
            let e_start = rel_err(mhe.window_start_estimate()[i], z[i], 1.0);
            let e_final = rel_err(mhe.state_estimate()[i], x_final[i], 1.0);
            assert!(
                e_start < tolerance && e_final < tolerance,
                "{solver:?}: x[{i}] start {e_start:e} final {e_final:e} ({info:?})"
            );
        }
        assert!(info.final_loss.is_finite() && info.iterations >= 1);
        assert_eq!(
            mhe.loss_history().first().map(|l| l.is_finite()),
            Some(true)
        );
    }
}

/// With P = Σ_prior⁻¹ and R = Σ_noise⁻¹, the window-start error e = ẑ − z has covariance
/// (P + HᵀRH)⁻¹: the mean of eᵀ (P + HᵀRH) e over 400 draws is nx = 3 (χ²₃), within 4 standard
/// errors (√(2·3/400) ≈ 0.12).
#[test]
fn with_noise_the_estimate_error_is_consistent_with_its_posterior_covariance() {
    let s = system(3);
    let mut rng = Rng(4);
    let prior = DVector::from_vec(vec![0.2, -0.4, 0.1]);
    let prior_sd = [0.3, 0.5, 0.2];
    let noise = [0.05, 0.1];
    let p: Vec<f64> = prior_sd.iter().map(|s| 1.0 / (s * s)).collect();
    let r: Vec<f64> = noise.iter().map(|s| 1.0 / (s * s)).collect();
    let draws = 400;
    let mut total = 0.0;
    for _ in 0..draws {
        let z_true =
            DVector::from_iterator(NX, (0..NX).map(|i| prior[i] + prior_sd[i] * rng.gaussian()));
        let data = simulate(&s, z_true, &noise, &mut rng);
        let (_, _, information) = batch_solution(&s, &data, &prior, &p, &vec![r.clone(); L]);
        let mut mhe = mhe_for(&s, MheSolver::LevenbergMarquardt, &prior, &p, &r);
        for k in 0..L {
            mhe.push(&data.u[k], &data.y[k], None).unwrap();
        }
        mhe.estimate(&mut s.theta.clone()).unwrap();
        let e = DVector::from_column_slice(mhe.window_start_estimate()) - &data.z_true;
        total += (e.transpose() * &information * &e)[0];
    }
    let mean = total / draws as f64;
    assert!(
        (mean - 3.0).abs() < 4.0 * (6.0f64 / draws as f64).sqrt(),
        "mean χ² {mean}"
    );
}

/// A masked reading is ignored whatever it holds, and the estimate is the batch solution with
/// that reading's weight set to zero (the record set without it).
#[test]
fn masked_readings_contribute_nothing() {
    let s = system(5);
    let mut rng = Rng(6);
    let data = simulate(
        &s,
        DVector::from_vec(rng.vector(NX, -1.0, 1.0)),
        &[0.01, 0.01],
        &mut rng,
    );
    let prior = DVector::from_vec(rng.vector(NX, -1.0, 1.0));
    let (p, r) = ([1.0, 1.0, 1.0], [100.0, 100.0]);
    let masked = (2, 1); // record 2, output 1 (a retracted screen)
    let mut r_rows = vec![r.to_vec(); L];
    r_rows[masked.0][masked.1] = 0.0;
    let (z, _, _) = batch_solution(&s, &data, &prior, &p, &r_rows);
    let mut estimates = Vec::new();
    for garbage in [data.y[masked.0][masked.1], 1e6, f64::NAN] {
        let mut mhe = mhe_for(&s, MheSolver::LevenbergMarquardt, &prior, &p, &r);
        for k in 0..L {
            let mut y = data.y[k].clone();
            let mask = if k == masked.0 {
                y[masked.1] = garbage;
                Some(&[true, false][..])
            } else {
                None
            };
            mhe.push(&data.u[k], &y, mask).unwrap();
        }
        mhe.estimate(&mut s.theta.clone()).unwrap();
        estimates.push(mhe.window_start_estimate().to_vec());
    }
    assert_eq!(estimates[0], estimates[1]);
    assert_eq!(estimates[0], estimates[2]);
    for i in 0..NX {
        assert!(rel_err(estimates[0][i], z[i], 1.0) < 1e-9, "x[{i}]");
    }
}

/// After the window slides past a record, the prior of the new first state is the last solve's
/// trajectory through the dropped record: x̄ = f(ẑ, u_dropped; θ), bit for bit.
#[test]
fn the_arrival_prior_moves_with_the_window() {
    let s = system(7);
    let mut rng = Rng(8);
    let mut plant = s.plant.clone();
    let mut x = plant.initial_state().unwrap();
    let mut mhe = Mhe::new(
        Box::new(s.plant.clone()),
        MheOptions {
            window: 3,
            ..options(MheSolver::LevenbergMarquardt)
        },
    )
    .unwrap();
    let (mut x_next, mut y) = (vec![0.0; NX], vec![0.0; NY]);
    let mut inputs = Vec::new();
    let mut previous_start: Option<Vec<f64>> = None;
    for t in 0..7 {
        let u = rng.vector(NU, -1.0, 1.0);
        plant.step(&x, &u, &s.theta, &mut x_next, &mut y).unwrap();
        let noisy: Vec<f64> = y.iter().map(|v| v + 0.01 * rng.gaussian()).collect();
        mhe.push(&u, &noisy, None).unwrap();
        inputs.push(u);
        std::mem::swap(&mut x, &mut x_next);
        mhe.estimate(&mut s.theta.clone()).unwrap();
        if t >= 3 {
            let dropped = &inputs[t - 3];
            let start = previous_start.as_ref().unwrap();
            let (mut moved, mut y_scratch) = (vec![0.0; NX], vec![0.0; NY]);
            let mut model = s.plant.clone();
            model
                .step(start, dropped, &s.theta, &mut moved, &mut y_scratch)
                .unwrap();
            assert_eq!(mhe.arrival_prior(), &moved[..], "t = {t}");
        }
        assert!(mhe.record_count() <= 3);
        previous_start = Some(mhe.window_start_estimate().to_vec());
        // The estimate tracks the true state (noise 1 %, observable pair).
        if t >= 5 {
            let error = mhe
                .state_estimate()
                .iter()
                .zip(&x)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            assert!(error < 0.1, "t = {t}: state error {error}");
        }
    }
}

/// Fully coupled (§III-F): (z, θ) from noise-free readings with no arrival cost are recovered
/// exactly, from a θ guess 30 % off.
#[test]
fn coupled_estimation_recovers_state_and_theta() {
    let s = system(9);
    let mut rng = Rng(10);
    let z_true = DVector::from_vec(rng.vector(NX, -1.0, 1.0));
    let data = simulate(&s, z_true.clone(), &[0.0, 0.0], &mut rng);
    for solver in [MheSolver::LevenbergMarquardt, MheSolver::Lbfgsb] {
        let mut mhe = Mhe::new(
            Box::new(s.plant.clone()),
            MheOptions {
                estimate_theta: true,
                arrival_weight: 0.0,
                ..options(solver)
            },
        )
        .unwrap();
        for k in 0..L {
            mhe.push(&data.u[k], &data.y[k], None).unwrap();
        }
        let mut theta = vec![s.theta[0] * 1.3];
        let info = mhe.estimate(&mut theta).unwrap();
        let tolerance = if solver == MheSolver::Lbfgsb {
            1e-6
        } else {
            1e-9
        };
        assert!(
            rel_err(theta[0], s.theta[0], 1e-3) < tolerance,
            "{solver:?}: θ {} vs {} ({info:?})",
            theta[0],
            s.theta[0]
        );
        for i in 0..NX {
            assert!(
                rel_err(mhe.window_start_estimate()[i], z_true[i], 1.0) < tolerance,
                "{solver:?}: x[{i}]"
            );
        }
        assert_eq!(mhe.theta_estimate(), &theta[..]);
    }
}

#[test]
fn mhe_misuse_is_an_error_with_a_message() {
    let s = system(11);
    let mut mhe = Mhe::new(
        Box::new(s.plant.clone()),
        options(MheSolver::LevenbergMarquardt),
    )
    .unwrap();
    let err = mhe.estimate(&mut s.theta.clone()).unwrap_err().to_string();
    assert!(err.contains("no records yet"), "{err}");
    let cases = [
        (
            mhe.push(&[0.0; NU], &[f64::NAN, 0.0], None)
                .unwrap_err()
                .to_string(),
            "y[0] is NaN",
        ),
        (
            mhe.push(&[0.0; NU], &[0.0, 0.0], Some(&[true]))
                .unwrap_err()
                .to_string(),
            "mask has 1 flags",
        ),
        (
            mhe.push(&[0.0; 1], &[0.0, 0.0], None)
                .unwrap_err()
                .to_string(),
            "u",
        ),
        (
            mhe.set_output_weights(&[1.0, -1.0])
                .unwrap_err()
                .to_string(),
            "finite and ≥ 0",
        ),
        (
            mhe.set_arrival_prior(&[0.0; NX], &[1.0, 1.0])
                .unwrap_err()
                .to_string(),
            "expected 1 or 3",
        ),
        (
            mhe.set_state_bounds(&[1.0; NX], &[0.0; NX])
                .unwrap_err()
                .to_string(),
            "lower 1 > upper 0",
        ),
    ];
    for (message, needle) in cases {
        assert!(message.contains(needle), "{message} (expected {needle:?})");
    }
    for window in [0, usize::MAX] {
        let err = Mhe::new(
            Box::new(s.plant.clone()),
            MheOptions {
                window,
                ..MheOptions::default()
            },
        )
        .err()
        .expect("window out of range")
        .to_string();
        assert!(err.contains("window must be between 1 and"), "{err}");
    }
    let static_plant = LinearPlant::new(vec![], vec![], vec![], vec![1.0], 0, 1, 1, &[]).unwrap();
    let err = Mhe::new(Box::new(static_plant), MheOptions::default())
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("static"), "{err}");
}

/// S as a dense n × m matrix, applied row-major (the test's correlated prior).
struct DenseSquareRoot {
    s: DMatrix<f64>,
}

impl diffmpc::control::mhe::PriorSquareRoot for DenseSquareRoot {
    fn whitened_len(&self) -> usize {
        self.s.ncols()
    }
    fn apply(&self, w: &[f64], dz: &mut [f64]) {
        let v = &self.s * DVector::from_column_slice(w);
        dz.copy_from_slice(v.as_slice());
    }
    fn apply_transpose(&self, z_bar: &[f64], w_bar: &mut [f64]) {
        let v = self.s.transpose() * DVector::from_column_slice(z_bar);
        w_bar.copy_from_slice(v.as_slice());
    }
}

/// The window's solution in the whitened variable, from the matrices: z = x̄ + S w with
/// (I + Σ (Φ_k S)ᵀ R (Φ_k S)) w = Σ (Φ_k S)ᵀ R (y_k − c_k − Φ_k x̄), Φ_k = C A^k; returns (z, x̂_t).
fn whitened_batch_solution(
    s: &System,
    data: &Data,
    prior: &DVector<f64>,
    root: &DMatrix<f64>,
    r: &[f64],
) -> (DVector<f64>, DVector<f64>) {
    let m = root.ncols();
    let weights = DMatrix::from_diagonal(&DVector::from_column_slice(r));
    let mut normal = DMatrix::<f64>::identity(m, m);
    let mut rhs = DVector::<f64>::zeros(m);
    let mut power = DMatrix::<f64>::identity(NX, NX);
    let mut forced = DVector::<f64>::zeros(NX);
    for k in 0..L {
        let u = DVector::from_column_slice(&data.u[k]);
        let phi = &s.c * &power;
        let offset = &s.c * &forced + &s.d * &u;
        let y = DVector::from_column_slice(&data.y[k]);
        let phi_s = &phi * root;
        normal += phi_s.transpose() * &weights * &phi_s;
        rhs += phi_s.transpose() * &weights * (y - offset - &phi * prior);
        forced = &s.a * forced + &s.b * &u;
        power = &s.a * power;
    }
    let w = normal.cholesky().expect("positive definite").solve(&rhs);
    let z = prior + root * w;
    let x_final = power * &z + forced;
    (z, x_final)
}

/// A correlated arrival prior Σ = S Sᵀ (dense S, full Σ) solved in the whitened variable equals
/// the batch least-squares solution with P = Σ⁻¹ (a square S) and the closed form in w (an
/// n × 2 S: the direction S leaves out is held at the prior); LM is refused, and so are finite
/// state bounds, with a message.
#[test]
fn a_correlated_arrival_prior_equals_the_batch_solution_with_the_full_covariance() {
    let s = system(5);
    let mut rng = Rng(6);
    let z_true = DVector::from_vec(rng.vector(NX, -1.0, 1.0));
    let data = simulate(&s, z_true, &[0.05, 0.02], &mut rng);
    let prior = DVector::from_vec(rng.vector(NX, -1.0, 1.0));
    let r = [400.0, 2500.0];
    // Square S with strong correlations: the P-form batch solution with P = (S Sᵀ)⁻¹.
    let square = DMatrix::from_row_slice(NX, NX, &[0.8, 0.0, 0.0, 0.5, 0.4, 0.0, -0.3, 0.6, 0.2]);
    let p_full = (&square * square.transpose()).try_inverse().unwrap();
    let mut normal = p_full.clone();
    let mut rhs = &p_full * &prior;
    let (mut power, mut forced) = (DMatrix::<f64>::identity(NX, NX), DVector::zeros(NX));
    let weights = DMatrix::from_diagonal(&DVector::from_column_slice(&r));
    for k in 0..L {
        let u = DVector::from_column_slice(&data.u[k]);
        let phi = &s.c * &power;
        let offset = &s.c * &forced + &s.d * &u;
        normal += phi.transpose() * &weights * &phi;
        rhs += phi.transpose() * &weights * (DVector::from_column_slice(&data.y[k]) - offset);
        forced = &s.a * forced + &s.b * &u;
        power = &s.a * power;
    }
    let z_p = normal.cholesky().unwrap().solve(&rhs);
    let (z_w, _) = whitened_batch_solution(&s, &data, &prior, &square, &r);
    for i in 0..NX {
        assert!(
            rel_err(z_w[i], z_p[i], 1.0) < 1e-12,
            "closed forms disagree"
        );
    }
    let thin = DMatrix::from_row_slice(NX, 2, &[0.9, 0.1, -0.4, 0.7, 0.3, -0.5]);
    for root in [square, thin] {
        let (z, x_final) = whitened_batch_solution(&s, &data, &prior, &root, &r);
        let mut mhe = mhe_for(&s, MheSolver::Lbfgsb, &prior, &[1.0], &r);
        mhe.set_arrival_square_root(Some(Box::new(DenseSquareRoot { s: root.clone() })))
            .unwrap();
        for k in 0..L {
            mhe.push(&data.u[k], &data.y[k], None).unwrap();
        }
        let mut theta = s.theta.clone();
        let info = mhe.estimate(&mut theta).unwrap();
        for i in 0..NX {
            let e_start = rel_err(mhe.window_start_estimate()[i], z[i], 1.0);
            let e_final = rel_err(mhe.state_estimate()[i], x_final[i], 1.0);
            assert!(
                e_start < 1e-7 && e_final < 1e-7,
                "{}×{}: x[{i}] start {e_start:e} final {e_final:e} ({info:?})",
                root.nrows(),
                root.ncols()
            );
        }
        // J at the optimum is ‖ŵ‖² + the readings' misfit, and the history starts at w = 0.
        assert!(mhe.loss_history()[0] >= info.final_loss);
    }
    let mut lm = mhe_for(&s, MheSolver::LevenbergMarquardt, &prior, &[1.0], &r);
    let root = DMatrix::<f64>::identity(NX, NX);
    let err = lm
        .set_arrival_square_root(Some(Box::new(DenseSquareRoot { s: root.clone() })))
        .unwrap_err();
    assert!(err.to_string().contains("L-BFGS"), "{err}");
    let mut bounded = mhe_for(&s, MheSolver::Lbfgsb, &prior, &[1.0], &r);
    bounded
        .set_arrival_square_root(Some(Box::new(DenseSquareRoot { s: root })))
        .unwrap();
    bounded
        .set_state_bounds(
            &[-1.0, f64::NEG_INFINITY, f64::NEG_INFINITY],
            &[f64::INFINITY; NX],
        )
        .unwrap();
    bounded.push(&data.u[0], &data.y[0], None).unwrap();
    let err = bounded.estimate(&mut s.theta.clone()).unwrap_err();
    assert!(err.to_string().contains("state bounds"), "{err}");
}
