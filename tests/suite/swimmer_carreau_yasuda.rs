//! Issue 12, simultaneous Carreau–Yasuda estimation on the swimmer: θ = (log η0, log λ, n) (and
//! η∞, a) as swimmer parameters at once. Their derivatives through a whole control step (500
//! solver steps on a 32² grid, the smooth central scheme) against central differences and the
//! VJP/JVP dot-product identity, and a three-parameter Levenberg–Marquardt fit to synthetic data
//! from a known truth that recovers it.

#![allow(clippy::needless_range_loop)]

use diffmpc::control::estimation::{Estimator, EstimatorOptions, EstimatorSolver};
use diffmpc::fluid::SwimmerPlant;
use diffmpc::Plant;
use serde_json::{json, Value};

/// The shear-thinning truth of the issue: η0 = 2e-3 m²/s, λ = 1 s, n = 0.6 (η∞ = 5e-4 m²/s,
/// a = 2). The foil's shear rates (≈ 1–20 1/s) put λγ̇ across the transition, so each of the
/// three shapes the powers.
const ETA_0: f64 = 2e-3;
const LAMBDA: f64 = 1.0;
const N: f64 = 0.6;

/// 32² cells of h = 0.1 m, dt = 2 ms, f = 2 Hz: 250 steps per period, 2 periods per control step,
/// the second measured (the reduced swimmer of `tests/suite/fluid_gradients.rs`), in a
/// Carreau–Yasuda fluid.
fn config(advection: &str, parameters: Value, periods: usize) -> Value {
    json!({"kind": "swimmer",
        "grid": {"nx": 32, "ny": 32, "lx": 3.2, "ly": 3.2}, "dt": 2e-3,
        "background_velocity": 1.0,
        "rheology": {"model": "carreau_yasuda", "eta_0": ETA_0, "eta_inf": 5e-4,
                     "lambda": LAMBDA, "n": N, "a": 2.0},
        "body": {"semi_major": 0.5, "semi_minor": 0.06, "center": [1.2, 1.6], "markers": 32},
        "gait": {"frequency": 2.0, "modes": 2, "phase_lag": std::f64::consts::FRAC_PI_2, "pitch_offset": 0.05,
                 "initial": {"pitch_sin": [0.1, 0.02], "pitch_cos": [0.03], "heave_sin": [0.08], "heave_cos": [0.01, 0.005]}},
        "periods_per_step": periods, "measure_periods": 1, "warmup_periods": 1,
        "advection": advection, "parameters": parameters})
}

/// Deterministic pseudo-random numbers in [-1, 1).
fn random(n: usize, seed: u64) -> Vec<f64> {
    let mut s = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
        })
        .collect()
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// A gait away from the nominal one, so no coefficient sits at a symmetric point.
fn gait(plant: &SwimmerPlant, seed: u64, size: f64) -> Vec<f64> {
    let d = plant.dims();
    plant
        .nominal_input()
        .iter()
        .zip(random(d.nu, seed))
        .map(|(u, r)| u + size * r)
        .collect()
}

#[test]
fn every_carreau_yasuda_parameter_derivative_matches_central_differences_and_the_jvp() {
    // All five parameters at once, three of them in log coordinates.
    let paths = json!([
        "rheology.log_eta_0",
        "rheology.log_lambda",
        "rheology.n",
        "rheology.log_eta_inf",
        "rheology.a"
    ]);
    let mut plant = SwimmerPlant::from_config(&config("central", paths, 2)).unwrap();
    let d = plant.dims();
    assert_eq!((d.ny, d.ntheta), (2, 5));
    let x = plant.initial_state().unwrap();
    let u = gait(&plant, 7, 0.01);
    // θ off the configured point too, so the check is not at the values the warm-up used.
    let theta: Vec<f64> = plant
        .nominal_theta()
        .iter()
        .zip(random(d.ntheta, 5))
        .map(|(t, r)| t + 0.05 * r)
        .collect();
    let (mut x_next, mut y) = (vec![0.0; d.nx], vec![0.0; d.ny]);
    let mut outputs = |plant: &mut SwimmerPlant, th: &[f64]| {
        plant.step(&x, &u, th, &mut x_next, &mut y).unwrap();
        [y[0], y[1]]
    };

    // The 2 × 5 Jacobian ∂y/∂θ by rows (one VJP per output) and by columns (one JVP per θ).
    let mut rows = [[0.0; 5]; 2];
    let (zeros_x, mut x_bar, mut u_bar) = (vec![0.0; d.nx], vec![0.0; d.nx], vec![0.0; d.nu]);
    for o in 0..2 {
        let mut y_bar = [0.0; 2];
        y_bar[o] = 1.0;
        plant
            .step_vjp(
                &x,
                &u,
                &theta,
                &zeros_x,
                &y_bar,
                &mut x_bar,
                &mut u_bar,
                &mut rows[o],
            )
            .unwrap();
    }
    let (zeros_u, mut x_dot, mut y_dot) = (vec![0.0; d.nu], vec![0.0; d.nx], vec![0.0; 2]);
    let eps = 1e-5;
    for k in 0..d.ntheta {
        let mut theta_dot = vec![0.0; d.ntheta];
        theta_dot[k] = 1.0;
        plant
            .step_jvp(
                &x, &u, &theta, &zeros_x, &zeros_u, &theta_dot, &mut x_dot, &mut y_dot,
            )
            .unwrap();
        let shifted = |e: f64| {
            let mut t = theta.clone();
            t[k] += e;
            t
        };
        let (yp, ym) = (
            outputs(&mut plant, &shifted(eps)),
            outputs(&mut plant, &shifted(-eps)),
        );
        for o in 0..2 {
            let fd = (yp[o] - ym[o]) / (2.0 * eps);
            let adjoint = rows[o][k];
            // Relative to the output's largest sensitivity, so a parameter the output barely
            // feels is not held to a relative error of its own tiny derivative.
            let scale = rows[o].iter().fold(0.0f64, |m, v| m.max(v.abs()));
            let rel_fd = (fd - adjoint).abs() / scale;
            let rel_jvp = (y_dot[o] - adjoint).abs() / scale;
            eprintln!(
                "dy{o}/dtheta{k}: adjoint {adjoint:.9e}, jvp {:.9e}, fd {fd:.9e}: \
                 fd rel {rel_fd:.2e}, jvp rel {rel_jvp:.2e}",
                y_dot[o]
            );
            assert!(adjoint != 0.0, "dy{o}/dtheta{k} is exactly zero");
            assert!(rel_fd <= 1e-6, "dy{o}/dtheta{k}: fd {fd} vs {adjoint}");
            assert!(
                rel_jvp <= 1e-12,
                "dy{o}/dtheta{k}: jvp {} vs {adjoint}",
                y_dot[o]
            );
        }
    }

    // The dot-product identity in a random direction of (x, u, θ) with a random cotangent of
    // (x_next, y): ⟨ȳ, J v⟩ = ⟨Jᵀ ȳ, v⟩.
    let n = (d.nx - 4) / 3;
    let mut dx = random(d.nx, 22);
    for v in &mut dx[..3 * n] {
        *v *= 0.05;
    }
    let (du, dth) = (random(d.nu, 21), random(d.ntheta, 23));
    plant
        .step_jvp(&x, &u, &theta, &dx, &du, &dth, &mut x_dot, &mut y_dot)
        .unwrap();
    let y_bar = [0.9, -0.6];
    let mut x_next_bar = random(d.nx, 24);
    for v in &mut x_next_bar[..3 * n] {
        *v *= 0.05;
    }
    let mut theta_bar = vec![0.0; d.ntheta];
    plant
        .step_vjp(
            &x,
            &u,
            &theta,
            &x_next_bar,
            &y_bar,
            &mut x_bar,
            &mut u_bar,
            &mut theta_bar,
        )
        .unwrap();
    let lhs = dot(&y_bar, &y_dot) + dot(&x_next_bar, &x_dot);
    let rhs = dot(&x_bar, &dx) + dot(&u_bar, &du) + dot(&theta_bar, &dth);
    let rel = (lhs - rhs).abs() / lhs.abs().max(rhs.abs());
    eprintln!("dot product: {lhs:.15e} vs {rhs:.15e}, rel {rel:.2e}");
    assert!(rel <= 1e-12, "{lhs} vs {rhs} ({rel:e})");
}

#[test]
fn three_carreau_yasuda_parameters_are_recovered_from_synthetic_powers() {
    // θ = (log η0, log λ, n) on the default van Leer scheme, one period per control step. The
    // truth generates four control steps of varied gaits (8 powers for 3 parameters); the
    // estimator starts 30 % off in η0 and λ and at n = 0.7, inside the shear-thinning box
    // n ∈ [0.05, 1].
    let paths = json!(["rheology.log_eta_0", "rheology.log_lambda", "rheology.n"]);
    let mut truth = SwimmerPlant::from_config(&config("van_leer", paths, 1)).unwrap();
    let d = truth.dims();
    let theta_true = [ETA_0.ln(), LAMBDA.ln(), N];
    assert_eq!(truth.nominal_theta(), theta_true.to_vec());
    let mut estimator = Estimator::new(
        truth.clone_box(),
        EstimatorOptions {
            window: 0,
            solver: EstimatorSolver::LevenbergMarquardt,
            max_iterations: 10,
            tolerance: 1e-14,
            // Powers are O(1e-2) W/kg: scale the residuals to O(1).
            output_scale: 1e2,
            ..EstimatorOptions::default()
        },
    )
    .unwrap();
    estimator
        .set_bounds(
            &[1e-4f64.ln(), 1e-2f64.ln(), 0.05],
            &[1e-2f64.ln(), 1e2f64.ln(), 1.0],
        )
        .unwrap();
    let mut x = truth.initial_state().unwrap();
    let (mut x_next, mut y) = (vec![0.0; d.nx], vec![0.0; d.ny]);
    for j in 0..4 {
        let u = gait(&truth, 100 + j, 0.04);
        truth
            .step(&x, &u, &theta_true, &mut x_next, &mut y)
            .unwrap();
        estimator.push(&x, &u, &y).unwrap();
        std::mem::swap(&mut x, &mut x_next);
    }
    let mut theta = [(1.3 * ETA_0).ln(), (0.7 * LAMBDA).ln(), 0.7];
    let diagnostics = estimator.diagnostics(&theta_true).unwrap();
    eprintln!(
        "information at the truth: eigenvalues {:?}, condition {:.3e}",
        diagnostics.eigenvalues, diagnostics.condition_number
    );
    assert_eq!(
        diagnostics.rank, 3,
        "the records do not determine all three"
    );
    let info = estimator.estimate(&mut theta).unwrap();
    let estimates = [theta[0].exp(), theta[1].exp(), theta[2]];
    let truths = [ETA_0, LAMBDA, N];
    eprintln!("loss history {:?}", estimator.loss_history());
    eprintln!(
        "after {} LM iterations (loss {:.3e}): eta_0 {:.12e}, lambda {:.12}, n {:.12}",
        info.iterations, info.final_loss, estimates[0], estimates[1], estimates[2]
    );
    for (k, name) in ["eta_0", "lambda", "n"].iter().enumerate() {
        let rel = (estimates[k] / truths[k] - 1.0).abs();
        assert!(
            rel < 1e-6,
            "{name}: {} vs truth {} (rel {rel:.2e})",
            estimates[k],
            truths[k]
        );
    }
}
