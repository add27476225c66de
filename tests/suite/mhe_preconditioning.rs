//! The MHE's L-BFGS solve in scaled variables (z = x̄ + σ ⊙ v, σ_i = 1/√P_i; θ = θ̄ + τ v_θ, τ from
//! θ's Gauss–Newton curvature) is a change of variables only: it must reach the same minimiser as the plain solve
//! over (z, θ) and as the closed-form / Gauss–Newton solutions. On a field-like problem (many
//! states with priors spread over decades, few readings) the scaled Hessian is I plus a low-rank
//! term, and L-BFGS needs far fewer iterations; the counts are printed, the minimiser asserted.

#![allow(clippy::needless_range_loop)]

use crate::common;

use common::{rel_err, Rng};
use diffmpc::control::mhe::{Mhe, MheOptions, MheSolver, PriorSquareRoot};
use diffmpc::linear::LinearPlant;
use nalgebra::{DMatrix, DVector};

/// A random linear plant with θ = B[0][0], its matrices, and one window of noisy readings.
struct Window {
    a: DMatrix<f64>,
    b: DMatrix<f64>,
    c: DMatrix<f64>,
    d: DMatrix<f64>,
    plant: LinearPlant,
    theta: Vec<f64>,
    u: Vec<Vec<f64>>,
    y: Vec<Vec<f64>>,
}

fn window(seed: u64, nx: usize, nu: usize, ny: usize, records: usize, noise: f64) -> Window {
    let mut rng = Rng(seed);
    let [a, b, c, d] = common::random_stable_blocks(&mut rng, nx, nu, ny, 0.95);
    let plant = LinearPlant::new(
        a.clone(),
        b.clone(),
        c.clone(),
        d.clone(),
        nx,
        nu,
        ny,
        &["B.0.0"],
    )
    .unwrap();
    let (a, b, c, d) = (
        DMatrix::from_row_slice(nx, nx, &a),
        DMatrix::from_row_slice(nx, nu, &b),
        DMatrix::from_row_slice(ny, nx, &c),
        DMatrix::from_row_slice(ny, nu, &d),
    );
    let mut x = DVector::from_vec(rng.vector(nx, -1.0, 1.0));
    let (mut us, mut ys) = (Vec::new(), Vec::new());
    for _ in 0..records {
        let u = DVector::from_vec(rng.vector(nu, -1.0, 1.0));
        let y = &c * &x + &d * &u;
        ys.push((0..ny).map(|j| y[j] + noise * rng.gaussian()).collect());
        x = &a * &x + &b * &u;
        us.push(u.as_slice().to_vec());
    }
    Window {
        theta: vec![b[(0, 0)]],
        a,
        b,
        c,
        d,
        plant,
        u: us,
        y: ys,
    }
}

/// The batch least-squares solution (P + Σ Φ_kᵀ R Φ_k) z = P x̄ + Σ Φ_kᵀ R (y_k − c_k), Φ_k = C A^k,
/// and x̂ = A^L z + forced.
fn batch_solution(w: &Window, prior: &[f64], p: &[f64], r: &[f64]) -> (DVector<f64>, DVector<f64>) {
    let nx = prior.len();
    let weights = DMatrix::from_diagonal(&DVector::from_column_slice(r));
    let mut normal = DMatrix::from_diagonal(&DVector::from_column_slice(p));
    let mut rhs = DVector::from_iterator(nx, (0..nx).map(|i| p[i] * prior[i]));
    let mut power = DMatrix::<f64>::identity(nx, nx);
    let mut forced = DVector::<f64>::zeros(nx);
    for k in 0..w.u.len() {
        let u = DVector::from_column_slice(&w.u[k]);
        let phi = &w.c * &power;
        let offset = &w.c * &forced + &w.d * &u;
        normal += phi.transpose() * &weights * &phi;
        rhs += phi.transpose() * &weights * (DVector::from_column_slice(&w.y[k]) - offset);
        forced = &w.a * forced + &w.b * &u;
        power = &w.a * power;
    }
    let z = normal.cholesky().expect("positive definite").solve(&rhs);
    let x_final = power * &z + forced;
    (z, x_final)
}

#[allow(clippy::too_many_arguments)]
fn solve(
    w: &Window,
    options: MheOptions,
    precondition: bool,
    prior: &[f64],
    p: &[f64],
    r: &[f64],
    theta: &mut [f64],
    setup: impl FnOnce(&mut Mhe),
) -> (Mhe, usize) {
    let mut mhe = Mhe::new(Box::new(w.plant.clone()), options).unwrap();
    mhe.set_arrival_prior(prior, p).unwrap();
    mhe.set_output_weights(r).unwrap();
    mhe.set_preconditioning(precondition);
    setup(&mut mhe);
    for k in 0..w.u.len() {
        mhe.push(&w.u[k], &w.y[k], None).unwrap();
    }
    let info = mhe.estimate(theta).unwrap();
    (mhe, info.iterations)
}

/// The coupled problem's options (θ estimated, a weak θ prior) and its Levenberg–Marquardt
/// solution from θ = `theta0`: the Gauss–Newton reference the L-BFGS solves must reach.
fn coupled_gauss_newton(
    w: &Window,
    records: usize,
    prior: &[f64],
    p: &[f64],
    r: &[f64],
    theta0: f64,
) -> (MheOptions, Mhe, Vec<f64>) {
    let base = MheOptions {
        window: records,
        estimate_theta: true,
        theta_weight: 1e-4,
        ..MheOptions::default()
    };
    let mut reference = vec![theta0];
    let (lm, _) = solve(
        w,
        MheOptions {
            solver: MheSolver::LevenbergMarquardt,
            max_iterations: 50,
            tolerance: 1e-15,
            ..base.clone()
        },
        true,
        prior,
        p,
        r,
        &mut reference,
        |_| {},
    );
    (base, lm, reference)
}

/// 40 states with P_i log-uniform over 1e-2 … 1e4, 6 readings: the scaled L-BFGS reaches the
/// batch solution to 1e-9, the plain one to 1e-5 only (thousands of iterations in, it ends at
/// the float floor of its badly scaled problem), and the scaled one in a fraction of the
/// iterations.
#[test]
fn the_prior_scaled_solve_reaches_the_batch_solution_in_fewer_iterations() {
    let (nx, records) = (40, 3);
    let w = window(21, nx, 2, 2, records, 0.02);
    let mut rng = Rng(22);
    let prior = rng.vector(nx, -1.0, 1.0);
    let p: Vec<f64> = (0..nx)
        .map(|_| 10f64.powf(rng.uniform(-2.0, 4.0)))
        .collect();
    let r = [400.0, 2500.0];
    let (z, x_final) = batch_solution(&w, &prior, &p, &r);
    let options = MheOptions {
        window: records,
        solver: MheSolver::Lbfgsb,
        max_iterations: 20_000,
        tolerance: 1e-11,
        ..MheOptions::default()
    };
    let mut counts = Vec::new();
    // (prior-scaled, L-BFGS memory): the default 10 pairs, then enough for the 6 readings' rank.
    for (precondition, memory) in [(true, 10), (false, 10), (true, 40)] {
        let mut theta = w.theta.clone();
        let (mhe, iterations) = solve(
            &w,
            options.clone(),
            precondition,
            &prior,
            &p,
            &r,
            &mut theta,
            |mhe| mhe.set_lbfgs_memory(memory).unwrap(),
        );
        let info = mhe.last_info().unwrap();
        let tolerance = if precondition { 1e-9 } else { 1e-5 };
        let mut worst: f64 = 0.0;
        for i in 0..nx {
            let e_start = rel_err(mhe.window_start_estimate()[i], z[i], 1.0);
            let e_final = rel_err(mhe.state_estimate()[i], x_final[i], 1.0);
            worst = worst.max(e_start).max(e_final);
            assert!(
                e_start < tolerance && e_final < tolerance,
                "precondition {precondition}: x[{i}] start {e_start:e} final {e_final:e} \
                 ({info:?})"
            );
        }
        println!(
            "precondition {precondition}, memory {memory}: {iterations} iterations, worst error \
             {worst:.2e}"
        );
        counts.push(iterations);
    }
    println!(
        "L-BFGS iterations to |∇|∞ ≤ 1e-11: {} prior-scaled, {} plain, {} prior-scaled with 40 pairs",
        counts[0], counts[1], counts[2]
    );
    assert!(counts[0] < counts[1], "{counts:?}");
    let mut mhe = Mhe::new(Box::new(w.plant.clone()), options).unwrap();
    let err = mhe.set_lbfgs_memory(0).unwrap_err().to_string();
    assert!(err.contains("memory"), "{err}");
}

/// Coupled (z, θ) over 30 states with P log-uniform over 1e-2 … 1e3, 8 readings and a weak θ
/// prior (λ = 1e-4, σ = 100, which the readings override): the scaled L-BFGS equals
/// Levenberg–Marquardt (unscaled, its own damping) on (ẑ, θ̂) to 1e-7, in about a tenth of the
/// plain L-BFGS's iterations (which reaches 1e-5 only, at its float floor).
#[test]
fn the_prior_scaled_coupled_solve_equals_gauss_newton() {
    let (nx, records) = (30, 4);
    let w = window(31, nx, 2, 2, records, 0.02);
    let mut rng = Rng(32);
    let prior = rng.vector(nx, -1.0, 1.0);
    let p: Vec<f64> = (0..nx)
        .map(|_| 10f64.powf(rng.uniform(-2.0, 3.0)))
        .collect();
    let r = [400.0, 2500.0];
    let (base, lm, reference) = coupled_gauss_newton(&w, records, &prior, &p, &r, w.theta[0] * 1.4);
    let lbfgs = MheOptions {
        solver: MheSolver::Lbfgsb,
        max_iterations: 5_000,
        tolerance: 1e-11,
        ..base
    };
    let mut counts = Vec::new();
    for precondition in [true, false] {
        let mut theta = vec![w.theta[0] * 1.4];
        let (mhe, iterations) = solve(
            &w,
            lbfgs.clone(),
            precondition,
            &prior,
            &p,
            &r,
            &mut theta,
            |_| {},
        );
        println!("coupled, precondition {precondition}: {iterations} L-BFGS iterations");
        let tolerance = if precondition { 1e-7 } else { 1e-5 };
        assert!(
            rel_err(theta[0], reference[0], 1e-3) < tolerance,
            "precondition {precondition}: θ {} vs LM {}",
            theta[0],
            reference[0]
        );
        for i in 0..nx {
            let e = rel_err(
                mhe.window_start_estimate()[i],
                lm.window_start_estimate()[i],
                1.0,
            );
            assert!(e < tolerance, "precondition {precondition}: z[{i}] {e:e}");
        }
        counts.push(iterations);
    }
    assert!(counts[0] < counts[1], "{counts:?}");
    // The estimate is not the guess: the readings moved θ.
    assert!(rel_err(reference[0], w.theta[0] * 1.4, 1e-3) > 1e-3);
}

/// S = diag(s), applied matrix-free.
struct DiagonalRoot(Vec<f64>);

impl PriorSquareRoot for DiagonalRoot {
    fn whitened_len(&self) -> usize {
        self.0.len()
    }
    fn apply(&self, w: &[f64], dz: &mut [f64]) {
        for i in 0..dz.len() {
            dz[i] = self.0[i] * w[i];
        }
    }
    fn apply_transpose(&self, z_bar: &[f64], w_bar: &mut [f64]) {
        self.apply(z_bar, w_bar);
    }
}

/// A square-root prior with the coupled θ scaled by τ: with S = diag(1/√P) it is the diagonal
/// prior P again, so Levenberg–Marquardt with P gives the same (ẑ, θ̂), to 1e-7.
#[test]
fn a_square_root_prior_with_a_scaled_theta_equals_gauss_newton_with_its_diagonal() {
    let (nx, records) = (4, 6);
    let w = window(41, nx, 2, 2, records, 0.02);
    let mut rng = Rng(42);
    let prior = rng.vector(nx, -1.0, 1.0);
    let p = [2e2, 3.0, 5e-2, 10.0];
    let r = [400.0, 2500.0];
    let (base, lm, reference) = coupled_gauss_newton(&w, records, &prior, &p, &r, w.theta[0] * 0.7);
    let root: Vec<f64> = p.iter().map(|v| 1.0 / v.sqrt()).collect();
    for precondition in [true, false] {
        let mut theta = vec![w.theta[0] * 0.7];
        let (mhe, iterations) = solve(
            &w,
            MheOptions {
                solver: MheSolver::Lbfgsb,
                max_iterations: 5_000,
                tolerance: 1e-11,
                ..base.clone()
            },
            precondition,
            &prior,
            &[1.0],
            &r,
            &mut theta,
            |mhe| {
                mhe.set_arrival_square_root(Some(Box::new(DiagonalRoot(root.clone()))))
                    .unwrap()
            },
        );
        println!("square root, precondition {precondition}: {iterations} L-BFGS iterations");
        assert!(
            rel_err(theta[0], reference[0], 1e-3) < 1e-7,
            "precondition {precondition}: θ {} vs LM {}",
            theta[0],
            reference[0]
        );
        for i in 0..nx {
            let e = rel_err(
                mhe.window_start_estimate()[i],
                lm.window_start_estimate()[i],
                1.0,
            );
            assert!(e < 1e-7, "precondition {precondition}: z[{i}] {e:e}");
        }
    }
}

/// The swimmer's regime: a field-like state under a weak prior (σ = 10 on each of 60 states)
/// seen by precise readings (σ = 0.01), θ started 40 % off. The readings dominate the state's
/// curvature (γ of L-BFGS follows it), so θ scaled to curvature 1 hardly moved within a budget
/// of iterations (η̂ 2.0 → 1.9993 in 20 on the reduced swimmer); scaled to the state's curvature
/// along its steepest descent, 20 iterations close most of the gap to the Gauss–Newton θ̂.
#[test]
fn a_budget_of_iterations_moves_a_scaled_theta_against_a_data_dominated_field() {
    let (nx, records) = (60, 4);
    let w = window(41, nx, 2, 3, records, 0.01);
    let prior = Rng(42).vector(nx, -1.0, 1.0);
    let p = vec![1e-2; nx];
    let r = [1e4, 1e4, 1e4];
    let theta0 = w.theta[0] * 1.4;
    let (base, _, reference) = coupled_gauss_newton(&w, records, &prior, &p, &r, theta0);
    let mut theta = vec![theta0];
    let options = MheOptions {
        solver: MheSolver::Lbfgsb,
        max_iterations: 20,
        tolerance: 0.0,
        ..base
    };
    let (_, iterations) = solve(&w, options, true, &prior, &p, &r, &mut theta, |_| {});
    let closed = 1.0 - (theta[0] - reference[0]).abs() / (theta0 - reference[0]).abs();
    println!(
        "θ̂ after {iterations} iterations {} (start {theta0}, Gauss–Newton {}): {:.1} % of the \
         gap closed",
        theta[0],
        reference[0],
        100.0 * closed
    );
    assert!(
        closed > 0.9,
        "only {:.1} % of the gap closed",
        100.0 * closed
    );
}
