//! Identifiability diagnostics of the estimator and the MPC's excitation term (issue 12):
//! the information matrix against its closed form, singular information reported as such, the
//! excitation term's plan gradient against central differences, the linear plant's second-order
//! rule, and a closed loop whose plain MPC leaves θ unidentified while the excitation term
//! identifies it.

use crate::common;

use common::{dot, random_linear, rel_err, Rng};
use diffmpc::control::closed_loop::{ClosedLoop, ClosedLoopOptions};
use diffmpc::control::estimation::{
    Estimator, EstimatorOptions, EstimatorSolver, Reparameterization,
};
use diffmpc::control::mpc::{Mpc, MpcOptions, MpcSolver};
use diffmpc::control::objective::Objective;
use diffmpc::core::plant::{Dims, Plant};
use diffmpc::linear::LinearPlant;
use diffmpc::{Error, Result};

/// y = C x + D u with θ = (C.0.1, D.1.0, C.1.0): the residual Jacobian of a record (x, u) is
/// known in closed form, √w_o s times (x_1 on row 0 | u_0 on row 1 | x_0 on row 1).
fn static_like_plant() -> LinearPlant {
    LinearPlant::new(
        vec![0.3, 0.1, -0.2, 0.4],
        vec![1.0, 0.0, 0.5, 1.0],
        vec![1.0, 0.7, -0.4, 0.2],
        vec![0.0, 0.0, 0.9, 0.0],
        2,
        2,
        2,
        &["C.0.1", "D.1.0", "C.1.0"],
    )
    .unwrap()
}

#[test]
fn information_equals_the_analytic_weighted_jacobian_product() {
    let mut rng = Rng(12);
    let plant = static_like_plant();
    let theta = [0.7, 0.9, -0.4];
    let (weights, s) = ([2.0, 0.5], 3.0);
    let mut est = Estimator::new(
        Box::new(plant.clone()),
        EstimatorOptions {
            output_scale: s,
            ..EstimatorOptions::default()
        },
    )
    .unwrap();
    est.set_output_weights(&weights).unwrap();
    // A prior must not enter the information (it is not data).
    est.set_prior(&[0.0; 3], 5.0).unwrap();
    let mut expected = nalgebra::DMatrix::<f64>::zeros(3, 3);
    for _ in 0..7 {
        let (x, u, y) = (
            rng.vector(2, -1.0, 1.0),
            rng.vector(2, -1.0, 1.0),
            rng.vector(2, -1.0, 1.0),
        );
        est.push(&x, &u, &y).unwrap();
        let (r0, r1) = (weights[0].sqrt() * s, weights[1].sqrt() * s);
        let j = nalgebra::DMatrix::from_row_slice(
            2,
            3,
            &[r0 * x[1], 0.0, 0.0, 0.0, r1 * u[0], r1 * x[0]],
        );
        expected += j.transpose() * j;
    }
    let info = est.information(&theta).unwrap();
    let scale = expected.amax();
    for i in 0..3 {
        for j in 0..3 {
            // Sums of a few dozen products of O(1) numbers: rounding ≈ 1e-15 of the largest.
            assert!(
                (info[(i, j)] - expected[(i, j)]).abs() <= 1e-12 * scale,
                "F[{i}][{j}] = {} vs analytic {}",
                info[(i, j)],
                expected[(i, j)]
            );
        }
    }
    let d = est.diagnostics(&theta).unwrap();
    assert_eq!(d.information, info);
    assert_eq!(d.rank, 3);
    assert!(d.condition_number.is_finite() && d.condition_number >= 1.0);
    assert!((d.reciprocal_condition * d.condition_number - 1.0).abs() < 1e-12);
    // The standard errors are the existing ones (the same σ² (JᵀJ)⁻¹).
    let se = est.standard_errors(&theta).unwrap();
    for (a, b) in d.standard_errors.iter().zip(&se) {
        assert!(rel_err(*a, *b, 0.0) < 1e-9, "{a} vs {b}");
    }
    for i in 0..3 {
        assert!((d.correlation[(i, i)] - 1.0).abs() < 1e-12);
        for j in 0..3 {
            assert!(d.correlation[(i, j)].abs() <= 1.0 + 1e-12);
            assert!((d.correlation[(i, j)] - d.correlation[(j, i)]).abs() < 1e-12);
        }
    }
}

#[test]
fn information_in_phi_is_scaled_by_the_reparameterization() {
    let mut rng = Rng(3);
    let mut est =
        Estimator::new(Box::new(static_like_plant()), EstimatorOptions::default()).unwrap();
    est.set_reparameterization(&[
        Reparameterization::Log,
        Reparameterization::Scale(4.0),
        Reparameterization::Identity,
    ])
    .unwrap();
    for _ in 0..5 {
        let v = rng.vector(6, -1.0, 1.0);
        est.push(&v[..2], &v[2..4], &v[4..]).unwrap();
    }
    let theta = [0.7, 0.9, -0.4];
    let d = est.diagnostics(&theta).unwrap();
    // dθ/dφ: θ for the log, c for the scale, 1 for the identity.
    let dd = [0.7, 4.0, 1.0];
    for i in 0..3 {
        for j in 0..3 {
            let want = dd[i] * d.information[(i, j)] * dd[j];
            assert!((d.information_phi[(i, j)] - want).abs() <= 1e-14 * want.abs().max(1.0));
        }
    }
}

#[test]
fn a_parameter_without_effect_on_the_outputs_is_reported_unidentified() {
    // θ_1 = w.0 moves x_{t+1} only: the one-step residuals never see it.
    let plant = LinearPlant::new(
        vec![0.5, 0.0, 0.0, 0.5],
        vec![1.0, 0.0, 0.0, 1.0],
        vec![1.0, 0.0, 0.0, 1.0],
        vec![0.0; 4],
        2,
        2,
        2,
        &["C.0.0", "w.0"],
    )
    .unwrap();
    let mut est = Estimator::new(Box::new(plant), EstimatorOptions::default()).unwrap();
    let mut rng = Rng(8);
    for _ in 0..6 {
        let v = rng.vector(6, -1.0, 1.0);
        est.push(&v[..2], &v[2..4], &v[4..]).unwrap();
    }
    let d = est.diagnostics(&[1.0, 0.0]).unwrap();
    assert_eq!(d.rank, 1);
    assert!(
        d.min_eigenvalue.abs() < 1e-14,
        "λ_min = {}",
        d.min_eigenvalue
    );
    assert!(d.max_eigenvalue > 0.1);
    assert_eq!(d.condition_number, f64::INFINITY);
    assert_eq!(d.reciprocal_condition, 0.0);
    assert!(d.standard_errors[0].is_finite() && d.standard_errors[0] > 0.0);
    assert_eq!(d.standard_errors[1], f64::INFINITY);
    assert!(d.correlation[(0, 1)].is_nan() && d.correlation[(1, 1)].is_nan());
    assert_eq!(d.correlation[(0, 0)], 1.0);
    // The existing standard errors refuse the same matrix instead.
    assert!(matches!(
        est.standard_errors(&[1.0, 0.0]),
        Err(Error::Numerical(_))
    ));
}

/// An MPC over `plant` whose objective is `terms` (a JSON array body).
fn mpc_with(plant: Box<dyn Plant>, terms: &str, horizon: usize) -> Mpc {
    let d = plant.dims();
    let objective = Objective::from_json(&format!(r#"{{"terms":[{terms}]}}"#), d.ny, d.nu).unwrap();
    Mpc::new(
        plant,
        MpcOptions {
            horizon,
            ..MpcOptions::default()
        },
        objective,
    )
    .unwrap()
}

/// The excitation term's plan gradient against central differences of the loss, per component
/// and along random directions, at random plans and states, for every variant.
#[test]
fn excitation_gradient_matches_central_differences() {
    let mut rng = Rng(2026);
    let (nx, nu, ny, n) = (3, 2, 2, 4);
    for variant in ["log_det", "min_eig", "trace"] {
        for trial in 0..3 {
            let plant = random_linear(&mut rng, nx, nu, ny);
            let theta = {
                let nominal = plant.nominal_theta();
                let noise = rng.vector(nominal.len(), -0.2, 0.2);
                nominal
                    .iter()
                    .zip(&noise)
                    .map(|(a, b)| a + b)
                    .collect::<Vec<_>>()
            };
            let terms = format!(
                r#"{{"type":"track","outputs":"all","reference":0.1}},
                   {{"type":"excitation","variant":"{variant}","weight":0.3,"epsilon":1e-2,
                     "output_weights":[1.0,0.5]}}"#
            );
            let mut mpc = mpc_with(Box::new(plant), &terms, n);
            let x0 = rng.vector(nx, -1.0, 1.0);
            let u_prev = vec![0.0; nu];
            let v = rng.vector(n * nu, -1.0, 1.0);
            let mut g = vec![0.0; v.len()];
            mpc.loss_and_gradient(&x0, &theta, &u_prev, &v, &mut g)
                .unwrap();
            let mut scratch = vec![0.0; v.len()];
            let mut loss = |w: &[f64]| {
                mpc.loss_and_gradient(&x0, &theta, &u_prev, w, &mut scratch)
                    .unwrap()
            };
            // h = 1e-5 on O(1) plans: truncation ≈ h² L''' ≈ 1e-10, rounding ≈ 1e-16/h ≈ 1e-11.
            let h = 1e-5;
            let gnorm = g.iter().map(|a| a.abs()).fold(0.0, f64::max);
            for i in 0..v.len() {
                let (mut vp, mut vm) = (v.clone(), v.clone());
                vp[i] += h;
                vm[i] -= h;
                let fd = (loss(&vp) - loss(&vm)) / (2.0 * h);
                assert!(
                    rel_err(g[i], fd, gnorm) < 1e-6,
                    "{variant} trial {trial}: ∂L/∂u[{i}] = {} vs FD {fd}",
                    g[i]
                );
            }
            let d = rng.vector(v.len(), -1.0, 1.0);
            let vp: Vec<f64> = v.iter().zip(&d).map(|(a, b)| a + h * b).collect();
            let vm: Vec<f64> = v.iter().zip(&d).map(|(a, b)| a - h * b).collect();
            let fd = (loss(&vp) - loss(&vm)) / (2.0 * h);
            assert!(
                rel_err(dot(&g, &d), fd, 1e-8) < 1e-6,
                "{variant}: directional"
            );
        }
    }
}

/// Hides the linear plant's second-order rule, so the excitation term falls back to central
/// differences of `step_vjp`; and, with `jvp: false`, its JVP too.
struct Without {
    inner: LinearPlant,
    jvp: bool,
}

impl Plant for Without {
    fn kind(&self) -> &'static str {
        if self.jvp {
            "linear-without-second-order"
        } else {
            "linear-without-jvp"
        }
    }
    fn dims(&self) -> Dims {
        self.inner.dims()
    }
    fn nominal_input(&self) -> Vec<f64> {
        self.inner.nominal_input()
    }
    fn nominal_theta(&self) -> Vec<f64> {
        self.inner.nominal_theta()
    }
    fn initial_state(&mut self) -> Result<Vec<f64>> {
        self.inner.initial_state()
    }
    fn step(
        &mut self,
        x: &[f64],
        u: &[f64],
        t: &[f64],
        xn: &mut [f64],
        y: &mut [f64],
    ) -> Result<()> {
        self.inner.step(x, u, t, xn, y)
    }
    fn step_vjp(
        &mut self,
        x: &[f64],
        u: &[f64],
        t: &[f64],
        xnb: &[f64],
        yb: &[f64],
        xb: &mut [f64],
        ub: &mut [f64],
        tb: &mut [f64],
    ) -> Result<()> {
        self.inner.step_vjp(x, u, t, xnb, yb, xb, ub, tb)
    }
    fn step_jvp(
        &mut self,
        x: &[f64],
        u: &[f64],
        t: &[f64],
        xd: &[f64],
        ud: &[f64],
        td: &[f64],
        xnd: &mut [f64],
        yd: &mut [f64],
    ) -> Result<()> {
        if self.jvp {
            self.inner.step_jvp(x, u, t, xd, ud, td, xnd, yd)
        } else {
            Err(Error::Unsupported("no JVP".into()))
        }
    }
    fn clone_box(&self) -> Box<dyn Plant> {
        Box::new(Without {
            inner: self.inner.clone(),
            jvp: self.jvp,
        })
    }
}

#[test]
fn finite_difference_second_order_fallback_matches_the_exact_rule() {
    let mut rng = Rng(77);
    let plant = random_linear(&mut rng, 3, 2, 2);
    let theta = plant.nominal_theta();
    let terms = r#"{"type":"excitation","weight":1.0,"epsilon":1e-3}"#;
    let mut exact = mpc_with(Box::new(plant.clone()), terms, 5);
    let mut fallback = mpc_with(
        Box::new(Without {
            inner: plant,
            jvp: true,
        }),
        terms,
        5,
    );
    let x0 = rng.vector(3, -1.0, 1.0);
    let v = rng.vector(10, -1.0, 1.0);
    let (mut g1, mut g2) = (vec![0.0; 10], vec![0.0; 10]);
    let l1 = exact
        .loss_and_gradient(&x0, &theta, &[0.0; 2], &v, &mut g1)
        .unwrap();
    let l2 = fallback
        .loss_and_gradient(&x0, &theta, &[0.0; 2], &v, &mut g2)
        .unwrap();
    assert_eq!(l1, l2);
    let gnorm = g1.iter().map(|a| a.abs()).fold(0.0, f64::max);
    for (a, b) in g1.iter().zip(&g2) {
        // The plant is linear in (x, u): the difference quotient is exact up to rounding
        // (ε/h ≈ 1e-11 relative to the cotangents).
        assert!(rel_err(*a, *b, gnorm) < 1e-8, "exact {a} vs fallback {b}");
    }
}

#[test]
fn a_plant_without_jvp_makes_the_excitation_term_a_config_error_naming_it() {
    let mut rng = Rng(1);
    let plant = random_linear(&mut rng, 2, 2, 2);
    let mut mpc = mpc_with(
        Box::new(Without {
            inner: plant,
            jvp: false,
        }),
        r#"{"type":"excitation"}"#,
        3,
    );
    let err = mpc.solve(&[0.0; 2], &[0.1; 6], &[0.0; 2]).unwrap_err();
    assert!(
        matches!(&err, Error::Config(m) if m.contains("linear-without-jvp") && m.contains("step_jvp")),
        "{err}"
    );
}

#[test]
fn excitation_json_is_validated() {
    for (bad, why) in [
        (r#"{"type":"excitation","variant":"max_det"}"#, "variant"),
        (r#"{"type":"excitation","epsilon":0}"#, "epsilon"),
        (
            r#"{"type":"excitation","output_weights":[1,2,3]}"#,
            "output_weights",
        ),
        (
            r#"{"type":"excitation","output_weights":-1}"#,
            "output_weights",
        ),
        (r#"{"type":"excitation","outputs":"all"}"#, "outputs"),
        (
            r#"{"type":"excitation","active_below_min_eig":-1}"#,
            "active_below_min_eig",
        ),
    ] {
        let json = format!(r#"{{"terms":[{bad}]}}"#);
        let err = Objective::from_json(&json, 2, 2)
            .err()
            .expect(bad)
            .to_string();
        assert!(err.contains(why), "{bad}: {err}");
    }
}

/// The linear plant's `step_jvp_vjp` is the derivative of ⟨c, JVP⟩ w.r.t. (x, u, θ): checked
/// against central differences of the JVP at random points.
#[test]
fn linear_second_order_rule_matches_central_differences_of_the_jvp() {
    let mut rng = Rng(99);
    let mut plant = random_linear(&mut rng, 3, 2, 2);
    let Dims { nx, nu, ny, ntheta } = plant.dims();
    let (x, u, th) = (
        rng.vector(nx, -1.0, 1.0),
        rng.vector(nu, -1.0, 1.0),
        rng.vector(ntheta, -1.0, 1.0),
    );
    let (xd, ud, td) = (
        rng.vector(nx, -1.0, 1.0),
        rng.vector(nu, -1.0, 1.0),
        rng.vector(ntheta, -1.0, 1.0),
    );
    let (cx, cy) = (rng.vector(nx, -1.0, 1.0), rng.vector(ny, -1.0, 1.0));
    let (mut xb, mut ub, mut tb) = (vec![0.0; nx], vec![0.0; nu], vec![0.0; ntheta]);
    plant
        .step_jvp_vjp(
            &x, &u, &th, &xd, &ud, &td, &cx, &cy, &mut xb, &mut ub, &mut tb,
        )
        .unwrap();
    let mut pairing = |x: &[f64], u: &[f64], th: &[f64]| {
        let (mut xn, mut y) = (vec![0.0; nx], vec![0.0; ny]);
        plant
            .step_jvp(x, u, th, &xd, &ud, &td, &mut xn, &mut y)
            .unwrap();
        dot(&cx, &xn) + dot(&cy, &y)
    };
    let h = 1e-6;
    let (dx, du, dt) = (
        rng.vector(nx, -1.0, 1.0),
        rng.vector(nu, -1.0, 1.0),
        rng.vector(ntheta, -1.0, 1.0),
    );
    let shift = |a: &[f64], d: &[f64], s: f64| -> Vec<f64> {
        a.iter().zip(d).map(|(p, q)| p + s * q).collect()
    };
    let fd = (pairing(&shift(&x, &dx, h), &shift(&u, &du, h), &shift(&th, &dt, h))
        - pairing(
            &shift(&x, &dx, -h),
            &shift(&u, &du, -h),
            &shift(&th, &dt, -h),
        ))
        / (2.0 * h);
    let analytic = dot(&xb, &dx) + dot(&ub, &du) + dot(&tb, &dt);
    assert!(rel_err(analytic, fd, 1e-8) < 1e-7, "{analytic} vs {fd}");
}

/// x⁺ = 0.5 x + u (two decoupled states, u ∈ [0, 1]²), y_0 = x_0 + x_1 tracked to 2, and
/// y_1 = θ_0 x_0 + θ_1 x_1 the measurement θ enters. At the set point x = (1, 1), u = (0.5, 0.5),
/// every record has x_0 = x_1, so the window only tells θ_0 + θ_1: the information matrix is
/// rank one, and the truth (1.5, 0.5) and the guess (1, 1) predict the same y_1 = 2.
fn set_point_plant() -> LinearPlant {
    LinearPlant::new(
        vec![0.5, 0.0, 0.0, 0.5],
        vec![1.0, 0.0, 0.0, 1.0],
        vec![1.0, 1.0, 1.0, 1.0],
        vec![0.0; 4],
        2,
        2,
        2,
        &["C.1.0", "C.1.1"],
    )
    .unwrap()
    .with_initial_state(vec![1.0, 1.0])
}

const THETA_TRUE: [f64; 2] = [1.5, 0.5];
const THETA_GUESS: [f64; 2] = [1.0, 1.0];

struct LoopResult {
    theta: Vec<f64>,
    min_eigenvalue: f64,
    condition_number: f64,
    worst_tracking: f64,
    /// The first update after which θ̂ stays within 1 % of the truth (None: never).
    within_one_percent_from: Option<usize>,
    /// Per step: whether an excitation term was on for the next solve.
    excitation_on: Vec<bool>,
    /// max |y_0 − r| over the last five steps.
    late_tracking: f64,
}

fn run_loop(excitation_weight: Option<f64>, steps: usize) -> LoopResult {
    run_scheduled(excitation_weight, None, steps)
}

/// The loop, optionally with an excitation term of weight w and an `active_below_min_eig`
/// schedule.
fn run_scheduled(
    excitation_weight: Option<f64>,
    schedule: Option<f64>,
    steps: usize,
) -> LoopResult {
    let schedule = schedule.map_or(String::new(), |v| format!(r#","active_below_min_eig":{v}"#));
    let excitation = match excitation_weight {
        Some(w) => format!(
            r#",{{"type":"excitation","variant":"log_det","weight":{w},"epsilon":1e-3,
                 "output_weights":[0.0,1.0]{schedule}}}"#
        ),
        None => String::new(),
    };
    let objective = Objective::from_json(
        &format!(
            r#"{{"terms":[{{"type":"track","outputs":[0],"reference":2.0,"weight":10.0}}{excitation}]}}"#
        ),
        2,
        2,
    )
    .unwrap();
    let mut mpc = Mpc::new(
        Box::new(set_point_plant()),
        MpcOptions {
            horizon: 5,
            solver: MpcSolver::ProjectedQuasiNewton,
            learning_rate: 0.05,
            max_iterations: 100,
            ..MpcOptions::default()
        },
        objective,
    )
    .unwrap();
    mpc.set_bounds(&[0.0, 0.0], &[1.0, 1.0], &[f64::INFINITY; 2])
        .unwrap();
    let estimator = Estimator::new(
        Box::new(set_point_plant()),
        EstimatorOptions {
            solver: EstimatorSolver::LevenbergMarquardt,
            max_iterations: 30,
            ..EstimatorOptions::default()
        },
    )
    .unwrap();
    let mut lp = ClosedLoop::new(
        Box::new(set_point_plant()),
        &THETA_TRUE,
        mpc,
        estimator,
        &THETA_GUESS,
        &[0.5, 0.5],
        ClosedLoopOptions {
            estimate_every: 1,
            noise_std: vec![1e-3, 1e-3],
            seed: 7,
        },
    )
    .unwrap();
    let mut worst_tracking = 0.0f64;
    let mut within_one_percent_from = None;
    let (mut excitation_on, mut late_tracking) = (Vec::new(), 0.0f64);
    for t in 0..steps {
        let record = lp.step().unwrap();
        worst_tracking = worst_tracking.max((record.y_true[0] - 2.0).abs());
        if t + 5 >= steps {
            late_tracking = late_tracking.max((record.y_true[0] - 2.0).abs());
        }
        excitation_on.push(!lp.mpc_mut().objective_mut().excitation_terms().is_empty());
        let close = record
            .theta_after
            .iter()
            .zip(THETA_TRUE)
            .all(|(a, b)| (a - b).abs() < 0.01 * b);
        match (close, within_one_percent_from) {
            (true, None) => within_one_percent_from = Some(t),
            (false, Some(_)) => within_one_percent_from = None,
            _ => {}
        }
    }
    let theta = lp.theta_hat().to_vec();
    let d = lp.estimator_mut().diagnostics(&theta).unwrap();
    LoopResult {
        theta,
        min_eigenvalue: d.min_eigenvalue,
        condition_number: d.condition_number,
        worst_tracking,
        within_one_percent_from,
        excitation_on,
        late_tracking,
    }
}

/// With `active_below_min_eig`, the term is on until the estimator's information reaches the
/// threshold, then off: θ̂ stays identified and the loop returns to plain tracking.
#[test]
fn the_excitation_schedule_switches_the_term_off_once_theta_is_determined() {
    let steps = 30;
    let run = run_scheduled(Some(0.05), Some(1.0), steps);
    let off_from = run.excitation_on.iter().position(|on| !on);
    eprintln!(
        "scheduled: θ̂ = {:?}, λ_min = {:e}, term on at steps {:?}, off from {off_from:?}, \
         max |y0 − r| over the last 5 steps {:e}",
        run.theta,
        run.min_eigenvalue,
        run.excitation_on
            .iter()
            .enumerate()
            .filter(|(_, on)| **on)
            .map(|(t, _)| t)
            .collect::<Vec<_>>(),
        run.late_tracking
    );
    assert!(run.excitation_on[0], "on while the window is rank one");
    let off_from = off_from.expect("the term must switch off");
    assert!(run.excitation_on[off_from..].iter().all(|on| !on));
    assert!(run.min_eigenvalue >= 1.0);
    for (t, truth) in run.theta.iter().zip(THETA_TRUE) {
        assert!((t - truth).abs() < 0.01 * truth, "θ̂ = {:?}", run.theta);
    }
    // Once off, the loop tracks y_0 exactly again (quasi-Newton solves the plain problem to
    // rounding), where the loop that keeps exciting trades mm-level tracking for information.
    assert!(run.late_tracking < 1e-9, "{}", run.late_tracking);
    let always = run_loop(Some(0.05), steps);
    eprintln!(
        "always on: max |y0 − r| over the last 5 steps {:e}",
        always.late_tracking
    );
    assert!(
        run.late_tracking < always.late_tracking,
        "{} vs {}",
        run.late_tracking,
        always.late_tracking
    );
}

#[test]
fn plain_mpc_leaves_theta_unidentified_and_the_excitation_term_identifies_it() {
    let steps = 30;
    let plain = run_loop(None, steps);
    let excited = run_loop(Some(0.05), steps);
    eprintln!(
        "plain:   θ̂ = {:?}, λ_min = {:e}, cond = {:e}, max |y0 − r| = {:e}",
        plain.theta, plain.min_eigenvalue, plain.condition_number, plain.worst_tracking
    );
    eprintln!(
        "excited: θ̂ = {:?}, λ_min = {:e}, cond = {:e}, max |y0 − r| = {:e}, within 1 % from \
         update {:?}",
        excited.theta,
        excited.min_eigenvalue,
        excited.condition_number,
        excited.worst_tracking,
        excited.within_one_percent_from
    );
    assert_eq!(plain.within_one_percent_from, None);
    // Without excitation: x stays exactly at (1, 1), F is rank one, and θ̂ moves only along
    // (1, 1) by the noise (σ = 1e-3 on y_1): it stays at the guess, 33 % and 100 % off.
    assert_eq!(plain.condition_number, f64::INFINITY);
    assert!(plain.min_eigenvalue.abs() < 1e-10);
    for (t, g) in plain.theta.iter().zip(THETA_GUESS) {
        assert!((t - g).abs() < 1e-2, "plain θ̂ = {:?}", plain.theta);
    }
    // With excitation: F is well conditioned and both parameters are within 1 %.
    assert!(excited.condition_number.is_finite());
    for (t, truth) in excited.theta.iter().zip(THETA_TRUE) {
        assert!(
            (t - truth).abs() < 0.01 * truth,
            "excited θ̂ = {:?}",
            excited.theta
        );
    }
}

/// The plan's information as the MPC reports it is ε I + Σ_k x_k x_kᵀ for the set-point plant
/// (J_k = ∂y_1,k/∂θ = x_k, R = diag(0, 1)), the states rolled out by hand.
#[test]
fn plan_information_is_the_sum_over_the_rolled_out_states() {
    let mut mpc = mpc_with(
        Box::new(set_point_plant()),
        r#"{"type":"excitation","epsilon":0.25,"output_weights":[0.0,1.0]}"#,
        4,
    );
    let plan = [0.1, 0.9, 0.4, 0.3, 1.0, 0.0, 0.6, 0.2];
    let mut x = [0.8, -0.3];
    let mut want = nalgebra::DMatrix::<f64>::identity(2, 2) * 0.25;
    for k in 0..4 {
        let xv = nalgebra::DVector::from_column_slice(&x);
        want += &xv * xv.transpose();
        x = [0.5 * x[0] + plan[2 * k], 0.5 * x[1] + plan[2 * k + 1]];
    }
    let got = mpc
        .plan_information(&[0.8, -0.3], &[1.3, 0.2], &plan)
        .unwrap()
        .unwrap();
    assert!((got - want).amax() < 1e-14);
    let mut plain = mpc_with(Box::new(set_point_plant()), r#"{"type":"smooth"}"#, 4);
    assert!(plain
        .plan_information(&[0.8, -0.3], &[1.3, 0.2], &plan)
        .unwrap()
        .is_none());
}

/// Taylor remainder of the excitation loss along a random plan direction: L(v + h d) − L(v) −
/// h ∇L·d shrinks fourfold per halving of h (second order), which a wrong gradient cannot do.
#[test]
fn excitation_taylor_remainder_is_second_order() {
    let mut rng = Rng(4242);
    let plant = random_linear(&mut rng, 3, 2, 2);
    let theta = plant.nominal_theta();
    let mut mpc = mpc_with(
        Box::new(plant),
        r#"{"type":"excitation","variant":"log_det","weight":1.0,"epsilon":1e-2}"#,
        5,
    );
    let x0 = rng.vector(3, -1.0, 1.0);
    let v = rng.vector(10, -1.0, 1.0);
    let d = rng.vector(10, -1.0, 1.0);
    let mut g = vec![0.0; 10];
    let l0 = mpc
        .loss_and_gradient(&x0, &theta, &[0.0; 2], &v, &mut g)
        .unwrap();
    let slope = dot(&g, &d);
    let mut scratch = vec![0.0; 10];
    let remainders: Vec<f64> = [1e-2, 5e-3, 2.5e-3]
        .iter()
        .map(|&h| {
            let w: Vec<f64> = v.iter().zip(&d).map(|(a, b)| a + h * b).collect();
            let l = mpc
                .loss_and_gradient(&x0, &theta, &[0.0; 2], &w, &mut scratch)
                .unwrap();
            (l - l0 - h * slope).abs()
        })
        .collect();
    for pair in remainders.windows(2) {
        let ratio = pair[0] / pair[1];
        // Second order: 4; a first-order error (wrong gradient) gives 2.
        assert!((3.5..4.5).contains(&ratio), "remainders {remainders:?}");
    }
}

/// The stated cost: N steps and N·p JVPs for the value; the gradient adds N·(p + 1) VJPs and
/// N·p second-order calls, each one `step_jvp_vjp` or (fallback) two VJPs. The sensitivity
/// cotangent at stage 0 is not needed (x̂ is given), which saves p VJPs.
#[test]
fn excitation_plant_calls_are_as_documented() {
    use diffmpc::control::excitation::{
        evaluate_excitation, ExcitationInput, ExcitationSpec, ExcitationVariant,
    };
    let mut rng = Rng(5);
    let plant = random_linear(&mut rng, 3, 2, 2);
    let (n, p) = (6, plant.dims().ntheta);
    let spec = ExcitationSpec {
        variant: ExcitationVariant::LogDet,
        epsilon: 1e-3,
        output_weights: vec![1.0, 1.0],
        active_below_min_eig: None,
        active: true,
        prior: None,
    };
    let (x0, plan, theta) = (
        rng.vector(3, -1.0, 1.0),
        rng.vector(2 * n, -1.0, 1.0),
        plant.nominal_theta(),
    );
    let input = ExcitationInput {
        x0: &x0,
        plan: &plan,
        theta: &theta,
        output_scale: &[1.0, 1.0],
        weight: 1.0,
    };
    let mut exact = plant.clone();
    let mut mode = None;
    let e = evaluate_excitation(&mut exact, &spec, &input, true, &mut mode).unwrap();
    assert_eq!(
        (
            e.calls.steps,
            e.calls.jvps,
            e.calls.vjps,
            e.calls.second_order
        ),
        (n, n * p, n + (n - 1) * p, n * p)
    );
    let value_only = evaluate_excitation(&mut exact, &spec, &input, false, &mut mode).unwrap();
    assert_eq!(
        (value_only.calls.vjps, value_only.calls.second_order),
        (0, 0)
    );
    let mut fallback = Without {
        inner: plant,
        jvp: true,
    };
    let mut mode = None;
    let f = evaluate_excitation(&mut fallback, &spec, &input, true, &mut mode).unwrap();
    assert_eq!(
        (
            f.calls.steps,
            f.calls.jvps,
            f.calls.vjps,
            f.calls.second_order
        ),
        (n, n * p, n + (n - 1) * p + 2 * n * p, 0)
    );
}
