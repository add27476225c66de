//! Parameter estimation on the linear plant: exact recovery from noise-free data, recovery within
//! the standard error from noisy data, and Levenberg–Marquardt's few iterations against Adam's many.

use crate::common;

use common::Rng;
use diffmpc::control::estimation::{
    Estimator, EstimatorOptions, EstimatorSolver, Reparameterization,
};
use diffmpc::control::SolveStatus;
use diffmpc::linear::LinearPlant;
use diffmpc::{Error, Plant};

/// y = C x + D u depends on theta through C and D entries; one record is one step, so those are
/// the parameters one record's measurement can see.
fn plant() -> LinearPlant {
    let a = vec![0.9, 0.1, 0.0, -0.2, 0.8, 0.1, 0.0, 0.3, 0.7];
    let b = vec![1.0, 0.0, 0.5, 1.0, 0.0, 0.3];
    let c = vec![1.0, 0.4, 0.0, 0.0, 1.0, -0.6];
    let d = vec![0.1, 0.0, 0.0, 0.2];
    LinearPlant::new(a, b, c, d, 3, 2, 2, &["C.0.1", "C.1.2", "D.0.0"]).unwrap()
}

const THETA_TRUE: [f64; 3] = [0.55, -0.35, 0.25];

fn estimator(
    solver: EstimatorSolver,
    iterations: usize,
    lr: f64,
    noise: f64,
    records: usize,
    seed: u64,
) -> Estimator {
    let mut truth = plant();
    let mut rng = Rng(seed);
    let mut est = Estimator::new(
        Box::new(plant()),
        EstimatorOptions {
            solver,
            max_iterations: iterations,
            learning_rate: lr,
            window: 0,
            ..EstimatorOptions::default()
        },
    )
    .unwrap();
    let (mut x_next, mut y) = (vec![0.0; 3], vec![0.0; 2]);
    for _ in 0..records {
        let x = rng.vector(3, -1.0, 1.0);
        let u = rng.vector(2, -1.0, 1.0);
        truth
            .step(&x, &u, &THETA_TRUE, &mut x_next, &mut y)
            .unwrap();
        let measured: Vec<f64> = y.iter().map(|v| v + noise * rng.gaussian()).collect();
        est.push(&x, &u, &measured).unwrap();
    }
    est
}

fn max_abs_err(theta: &[f64]) -> f64 {
    theta
        .iter()
        .zip(THETA_TRUE)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max)
}

#[test]
fn levenberg_marquardt_recovers_theta_exactly_from_noise_free_data_in_few_iterations() {
    let mut est = estimator(EstimatorSolver::LevenbergMarquardt, 10, 1e-3, 0.0, 12, 1);
    let mut theta = vec![0.1, 0.1, -0.2];
    let info = est.estimate(&mut theta).unwrap();
    assert!(max_abs_err(&theta) <= 1e-9, "theta {theta:?}, {info:?}");
    assert!(info.iterations <= 10, "{info:?}");
    assert_eq!(info.status, SolveStatus::Converged, "{info:?}");
}

#[test]
fn adam_needs_hundreds_of_iterations_for_what_lm_does_in_a_few() {
    let target = 1e-6;
    let mut est = estimator(EstimatorSolver::Adam, 100, 1e-2, 0.0, 12, 1);
    let mut theta = vec![0.1, 0.1, -0.2];
    est.estimate(&mut theta).unwrap();
    assert!(
        max_abs_err(&theta) > target,
        "Adam after 100 iterations already at {}",
        max_abs_err(&theta)
    );
    // ... and it does get there eventually: the cost really is the one LM minimises.
    let mut est = estimator(EstimatorSolver::Adam, 3000, 1e-2, 0.0, 12, 1);
    let mut theta = vec![0.1, 0.1, -0.2];
    est.estimate(&mut theta).unwrap();
    assert!(
        max_abs_err(&theta) < 1e-3,
        "Adam after 3000 iterations at {}",
        max_abs_err(&theta)
    );
    let history = est.loss_history();
    assert!(
        history.last().unwrap() < &(1e-4 * history[0]),
        "loss {} -> {}",
        history[0],
        history.last().unwrap()
    );
}

#[test]
fn noisy_estimate_lies_within_its_standard_errors() {
    let noise = 0.01;
    let mut est = estimator(EstimatorSolver::LevenbergMarquardt, 20, 1e-3, noise, 200, 2);
    let mut theta = vec![0.1, 0.1, -0.2];
    est.estimate(&mut theta).unwrap();
    let se = est.standard_errors(&theta).unwrap();
    for i in 0..3 {
        // 200 records × 2 outputs, σ = 0.01: SE ≈ σ/√(Σ regressor²) ~ 1e-3; 4 SE is a 6e-5 event.
        assert!(se[i] > 1e-4 && se[i] < 1e-2, "se {se:?}");
        assert!(
            (theta[i] - THETA_TRUE[i]).abs() < 4.0 * se[i],
            "theta {theta:?} se {se:?}"
        );
    }
    assert!(
        max_abs_err(&theta) > 1e-6,
        "noise should move the estimate: {theta:?}"
    );
}

#[test]
fn log_and_scale_reparameterisations_reach_the_same_estimate() {
    for kinds in [
        vec![
            Reparameterization::Log,
            Reparameterization::Identity,
            Reparameterization::Scale(0.3),
        ],
        vec![
            Reparameterization::Scale(2.0),
            Reparameterization::Scale(0.5),
            Reparameterization::Log,
        ],
    ] {
        let mut est = estimator(EstimatorSolver::LevenbergMarquardt, 30, 1e-3, 0.0, 12, 3);
        est.set_reparameterization(&kinds).unwrap();
        let mut theta = vec![0.3, -0.1, 0.4];
        if kinds[1] == Reparameterization::Scale(0.5) {
            // θ1 < 0 is reached through a positive scale of a negative φ.
            theta[1] = -0.9;
        }
        est.estimate(&mut theta).unwrap();
        assert!(max_abs_err(&theta) < 1e-9, "{kinds:?}: {theta:?}");
    }
}

#[test]
fn box_bounds_and_window_and_prior_are_respected() {
    let mut est = estimator(EstimatorSolver::LevenbergMarquardt, 30, 1e-3, 0.0, 12, 4);
    est.set_bounds(&[0.0, -1.0, 0.3], &[0.5, 1.0, 1.0]).unwrap();
    let mut theta = vec![0.1, 0.1, 0.5];
    est.estimate(&mut theta).unwrap();
    // θ0 = 0.55 and θ2 = 0.25 lie outside the box: the estimate sits on its faces.
    assert!(
        (theta[0] - 0.5).abs() < 1e-12 && (theta[2] - 0.3).abs() < 1e-12,
        "{theta:?}"
    );
    // A huge prior pins theta to theta_bar.
    let mut est = estimator(EstimatorSolver::LevenbergMarquardt, 30, 1e-3, 0.0, 12, 4);
    est.set_prior(&[0.0, 0.0, 0.0], 1e12).unwrap();
    let mut theta = vec![0.1, 0.1, 0.1];
    est.estimate(&mut theta).unwrap();
    assert!(theta.iter().all(|t| t.abs() < 1e-6), "{theta:?}");
    // Window 3 of a capacity-5 buffer fits only the last three records: the first four come from
    // another theta and would bias any larger window.
    let mut small = Estimator::new(
        Box::new(plant()),
        EstimatorOptions {
            window: 3,
            capacity: 5,
            solver: EstimatorSolver::LevenbergMarquardt,
            ..EstimatorOptions::default()
        },
    )
    .unwrap();
    let mut truth = plant();
    let mut rng = Rng(9);
    let (mut x_next, mut y) = (vec![0.0; 3], vec![0.0; 2]);
    for k in 0..7 {
        let (x, u) = (rng.vector(3, -1.0, 1.0), rng.vector(2, -1.0, 1.0));
        let theta = if k < 4 { [0.0, 0.0, 0.0] } else { THETA_TRUE };
        truth.step(&x, &u, &theta, &mut x_next, &mut y).unwrap();
        small.push(&x, &u, &y).unwrap();
    }
    assert_eq!(small.len(), 5);
    let mut theta = vec![0.1, 0.1, 0.1];
    small.estimate(&mut theta).unwrap();
    assert!(max_abs_err(&theta) < 1e-9, "{theta:?}");
}

#[test]
fn bad_estimator_inputs_are_typed_errors() {
    let mut est = Estimator::new(Box::new(plant()), EstimatorOptions::default()).unwrap();
    let e = est.estimate(&mut [0.1, 0.1, 0.1]).unwrap_err();
    assert!(e.to_string().contains("window is empty"), "{e}");
    let e = est.push(&[0.0; 2], &[0.0; 2], &[0.0; 2]).unwrap_err();
    assert!(
        matches!(e, Error::LengthMismatch(_))
            && e.to_string().contains("x_start has 2 values, expected 3"),
        "{e}"
    );
    let e = est
        .push(&[0.0; 3], &[f64::INFINITY, 0.0], &[0.0; 2])
        .unwrap_err();
    assert!(matches!(e, Error::NonFinite(_)), "{e}");
    let e = est
        .set_bounds(&[1.0, 0.0, 0.0], &[0.0, 1.0, 1.0])
        .unwrap_err();
    assert!(e.to_string().contains("inverted"), "{e}");
    let e = est.set_prior(&[0.0; 3], -1.0).unwrap_err();
    assert!(e.to_string().contains("lambda"), "{e}");
    let e = Estimator::new(
        Box::new(plant()),
        EstimatorOptions {
            window: 20,
            capacity: 10,
            ..EstimatorOptions::default()
        },
    )
    .err()
    .unwrap();
    assert!(
        e.to_string().contains("window 20 exceeds capacity 10"),
        "{e}"
    );
    est.set_reparameterization(&[
        Reparameterization::Log,
        Reparameterization::Identity,
        Reparameterization::Identity,
    ])
    .unwrap();
    est.push(&[0.0; 3], &[0.0; 2], &[0.0; 2]).unwrap();
    let e = est.estimate(&mut [-0.1, 0.1, 0.1]).unwrap_err();
    assert!(e.to_string().contains("must be > 0 under a log"), "{e}");
}

#[test]
fn gradient_descent_takes_plain_gradient_steps() {
    // One step of rate r from θ0 moves by exactly −r ∇L(θ0): compare with the gradient read off
    // two LM-free evaluations by central differences of the cost.
    let mut est = estimator(EstimatorSolver::GradientDescent, 1, 1e-2, 0.0, 12, 1);
    let theta0 = vec![0.1, 0.1, -0.2];
    let mut theta = theta0.clone();
    est.estimate(&mut theta).unwrap();
    let cost = |th: &[f64]| {
        let mut e = estimator(EstimatorSolver::GradientDescent, 1, 1e-12, 0.0, 12, 1);
        let mut t = th.to_vec();
        e.estimate(&mut t).unwrap();
        e.loss_history()[0]
    };
    for i in 0..3 {
        let (mut p, mut m) = (theta0.clone(), theta0.clone());
        p[i] += 1e-6;
        m[i] -= 1e-6;
        let g = (cost(&p) - cost(&m)) / 2e-6;
        let expected = theta0[i] - 1e-2 * g;
        assert!(
            (theta[i] - expected).abs() < 1e-9,
            "θ{i}: {} vs {expected}",
            theta[i]
        );
    }
}

/// The linear plant with one parameter (ntheta < ny, so the estimator's Jacobian is assembled by
/// JVPs), tallying its forward runs, JVPs and VJPs. Without `has_jvp` its forward mode is
/// unsupported, as a user plant's without a JVP callback; with `joint` it answers
/// `step_jvp_with_value` in one call (one tallied JVP), as the swimmer's dual run gives its values
/// with it, and without it as the trait's default does (a JVP, then a tallied forward run).
#[derive(Clone)]
struct Tally {
    inner: LinearPlant,
    has_jvp: bool,
    joint: bool,
    counts: std::sync::Arc<[std::sync::atomic::AtomicUsize; 3]>,
}

impl Tally {
    fn count(&self, what: usize) {
        self.counts[what].fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    }
    /// (forward runs, JVPs, VJPs).
    fn read(&self) -> [usize; 3] {
        std::array::from_fn(|k| self.counts[k].load(std::sync::atomic::Ordering::Relaxed))
    }
}

impl Plant for Tally {
    fn kind(&self) -> &'static str {
        "linear"
    }
    fn dims(&self) -> diffmpc::Dims {
        self.inner.dims()
    }
    fn nominal_input(&self) -> Vec<f64> {
        self.inner.nominal_input()
    }
    fn nominal_theta(&self) -> Vec<f64> {
        self.inner.nominal_theta()
    }
    fn initial_state(&mut self) -> diffmpc::Result<Vec<f64>> {
        self.inner.initial_state()
    }
    fn step(
        &mut self,
        x: &[f64],
        u: &[f64],
        theta: &[f64],
        x_next: &mut [f64],
        y: &mut [f64],
    ) -> diffmpc::Result<()> {
        self.count(0);
        self.inner.step(x, u, theta, x_next, y)
    }
    fn step_vjp(
        &mut self,
        x: &[f64],
        u: &[f64],
        theta: &[f64],
        x_next_bar: &[f64],
        y_bar: &[f64],
        x_bar: &mut [f64],
        u_bar: &mut [f64],
        theta_bar: &mut [f64],
    ) -> diffmpc::Result<()> {
        self.count(2);
        self.inner
            .step_vjp(x, u, theta, x_next_bar, y_bar, x_bar, u_bar, theta_bar)
    }
    fn step_jvp(
        &mut self,
        x: &[f64],
        u: &[f64],
        theta: &[f64],
        x_dot: &[f64],
        u_dot: &[f64],
        theta_dot: &[f64],
        x_next_dot: &mut [f64],
        y_dot: &mut [f64],
    ) -> diffmpc::Result<()> {
        if !self.has_jvp {
            return Err(Error::Unsupported("no forward mode here".into()));
        }
        self.count(1);
        self.inner
            .step_jvp(x, u, theta, x_dot, u_dot, theta_dot, x_next_dot, y_dot)
    }
    fn step_jvp_with_value(
        &mut self,
        x: &[f64],
        u: &[f64],
        theta: &[f64],
        x_dot: &[f64],
        u_dot: &[f64],
        theta_dot: &[f64],
        x_next: &mut [f64],
        y: &mut [f64],
        x_next_dot: &mut [f64],
        y_dot: &mut [f64],
    ) -> diffmpc::Result<()> {
        self.step_jvp(x, u, theta, x_dot, u_dot, theta_dot, x_next_dot, y_dot)?;
        if self.joint {
            self.inner.step(x, u, theta, x_next, y)
        } else {
            self.step(x, u, theta, x_next, y)
        }
    }
    fn clone_box(&self) -> Box<dyn Plant> {
        Box::new(self.clone())
    }
}

#[test]
fn levenberg_marquardt_takes_its_first_residuals_from_the_jvps_values() {
    let one_parameter = || {
        let a = vec![0.9, 0.1, 0.0, -0.2, 0.8, 0.1, 0.0, 0.3, 0.7];
        let b = vec![1.0, 0.0, 0.5, 1.0, 0.0, 0.3];
        let c = vec![1.0, 0.4, 0.0, 0.0, 1.0, -0.6];
        let d = vec![0.1, 0.0, 0.0, 0.2];
        LinearPlant::new(a, b, c, d, 3, 2, 2, &["C.0.1"]).unwrap()
    };
    let (records, iterations) = (7, 4);
    let run = |joint: bool| {
        let plant = Tally {
            inner: one_parameter(),
            has_jvp: true,
            joint,
            counts: Default::default(),
        };
        let tally = plant.clone();
        let mut est = Estimator::new(
            Box::new(plant),
            EstimatorOptions {
                solver: EstimatorSolver::LevenbergMarquardt,
                max_iterations: iterations,
                window: 0,
                ..EstimatorOptions::default()
            },
        )
        .unwrap();
        let (mut truth, mut rng) = (one_parameter(), Rng(11));
        let (mut x_next, mut y) = (vec![0.0; 3], vec![0.0; 2]);
        for _ in 0..records {
            let (x, u) = (rng.vector(3, -1.0, 1.0), rng.vector(2, -1.0, 1.0));
            truth.step(&x, &u, &[0.55], &mut x_next, &mut y).unwrap();
            // Noise, so that LM does not converge before its last iteration.
            let measured: Vec<f64> = y.iter().map(|v| v + 0.05 * rng.gaussian()).collect();
            est.push(&x, &u, &measured).unwrap();
        }
        let mut theta = vec![-0.4];
        let info = est.estimate(&mut theta).unwrap();
        let history = est.loss_history().to_vec();
        (theta, info, history, tally.read()[0])
    };
    let (theta_default, info_default, history_default, steps_default) = run(false);
    let (theta_joint, info_joint, history_joint, steps_joint) = run(true);
    // The same iterates to the bit: the joint values are the forward run's.
    assert_eq!(theta_default[0].to_bits(), theta_joint[0].to_bits());
    assert_eq!(history_default, history_joint);
    assert_eq!(info_default.iterations, info_joint.iterations);
    assert!(
        (theta_joint[0] - 0.55).abs() < 0.2,
        "theta {theta_joint:?}, {info_joint:?}"
    );
    // One forward run per record fewer: the start's residuals came with the first Jacobian.
    assert!(info_joint.iterations >= 2, "{info_joint:?}");
    assert_eq!(
        steps_default - steps_joint,
        records,
        "{steps_default} vs {steps_joint}"
    );
}

#[test]
fn a_one_parameter_gradient_comes_from_jvps_and_equals_the_vjp_gradient() {
    let one_parameter = || {
        let a = vec![0.9, 0.1, 0.0, -0.2, 0.8, 0.1, 0.0, 0.3, 0.7];
        let b = vec![1.0, 0.0, 0.5, 1.0, 0.0, 0.3];
        let c = vec![1.0, 0.4, 0.0, 0.0, 1.0, -0.6];
        let d = vec![0.1, 0.0, 0.0, 0.2];
        LinearPlant::new(a, b, c, d, 3, 2, 2, &["C.1.2"]).unwrap()
    };
    let records = 9;
    // Weights, an output scale, masked outputs, a prior and a scaled parameterisation: every
    // term of the loss the first-order solvers see.
    let run = |solver: EstimatorSolver, by_jvp: bool, has_jvp: bool| {
        let plant = Tally {
            inner: one_parameter(),
            has_jvp,
            joint: true,
            counts: Default::default(),
        };
        let tally = plant.clone();
        let mut est = Estimator::new(
            Box::new(plant),
            EstimatorOptions {
                solver,
                max_iterations: 6,
                learning_rate: 5e-3,
                output_scale: 3.0,
                window: 7,
                ..EstimatorOptions::default()
            },
        )
        .unwrap();
        est.set_output_weights(&[1.0, 2.5]).unwrap();
        est.set_prior(&[-0.4], 0.3).unwrap();
        est.set_reparameterization(&[Reparameterization::Scale(0.7)])
            .unwrap();
        est.set_gradient_by_jvp(by_jvp);
        let (mut truth, mut rng) = (one_parameter(), Rng(23));
        let (mut x_next, mut y) = (vec![0.0; 3], vec![0.0; 2]);
        for k in 0..records {
            let (x, u) = (rng.vector(3, -1.0, 1.0), rng.vector(2, -1.0, 1.0));
            truth.step(&x, &u, &[-0.6], &mut x_next, &mut y).unwrap();
            let measured: Vec<f64> = y.iter().map(|v| v + 0.05 * rng.gaussian()).collect();
            let valid = [k % 3 != 1, k % 4 != 2];
            est.push_masked(&x, &u, &measured, Some(&valid)).unwrap();
        }
        let mut theta = vec![0.35];
        let info = est.estimate(&mut theta).unwrap();
        (theta[0], info, est.loss_history().to_vec(), tally.read())
    };
    for solver in [EstimatorSolver::GradientDescent, EstimatorSolver::Adam] {
        let (theta_jvp, info_jvp, history_jvp, counts_jvp) = run(solver, true, true);
        let (theta_vjp, info_vjp, history_vjp, counts_vjp) = run(solver, false, true);
        let (theta_none, _, history_none, counts_none) = run(solver, true, false);
        // The loss before the first step is the same to the bit (the JVPs' values are the
        // forward runs'), every later one and the estimate the same to rounding.
        assert_eq!(
            history_jvp[0].to_bits(),
            history_vjp[0].to_bits(),
            "{solver:?}"
        );
        assert_eq!(history_jvp.len(), history_vjp.len(), "{solver:?}");
        for (a, b) in history_jvp.iter().zip(&history_vjp) {
            assert!((a - b).abs() <= 1e-13 * b.abs(), "{solver:?}: {a} vs {b}");
        }
        assert!(
            (theta_jvp - theta_vjp).abs() <= 1e-13 * theta_vjp.abs(),
            "{solver:?}: {theta_jvp} vs {theta_vjp}"
        );
        assert!(
            (theta_jvp - 0.35).abs() > 1e-3,
            "{solver:?}: the estimate moved"
        );
        assert_eq!(info_jvp.loss_evaluations, info_vjp.loss_evaluations);
        assert_eq!(info_jvp.gradient_evaluations, info_vjp.gradient_evaluations);
        // Each gradient is one JVP per record (its values give the loss) and no VJP; the only
        // forward runs are of the evaluations without a gradient (the final loss).
        let (loss_runs, gradients) = (info_jvp.loss_evaluations, info_jvp.gradient_evaluations);
        assert_eq!(gradients, 7 * 6, "{solver:?}: {info_jvp:?}");
        assert_eq!(
            counts_jvp,
            [loss_runs - gradients, gradients, 0],
            "{solver:?}"
        );
        assert_eq!(counts_vjp, [loss_runs, 0, gradients], "{solver:?}");
        // A plant without a JVP: the first attempt is declined, then VJPs, the same bits as off.
        assert_eq!(counts_none, [loss_runs, 0, gradients], "{solver:?}");
        assert_eq!(theta_none.to_bits(), theta_vjp.to_bits(), "{solver:?}");
        assert_eq!(history_none, history_vjp, "{solver:?}");
    }
}
