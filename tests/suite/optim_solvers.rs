//! The solvers of `optim` on analytic problems with known answers: Rosenbrock (unconstrained and
//! boxed), a convex QP whose solution is built in, least squares for Levenberg–Marquardt, an
//! inequality-constrained problem for the augmented Lagrangian. Each also checks that the reported
//! loss is the loss of the returned iterate, re-evaluated (bit for bit).

use diffmpc::optim::adam::AdamParameters;
use diffmpc::optim::augmented_lagrangian::{
    augmented_lagrangian, AugmentedLagrangianOptions, Constrained,
};
use diffmpc::optim::backtracking::{adam_backtracking, BacktrackingOptions};
use diffmpc::optim::dense::dot;
use diffmpc::optim::first_order::{
    projected_first_order, FirstOrderOptions, ProjectionMode, StepRule,
};
use diffmpc::optim::lbfgsb::{lbfgsb, LbfgsbOptions};
use diffmpc::optim::levenberg_marquardt::{
    levenberg_marquardt, sum_of_squares, LeastSquares, LevenbergMarquardtOptions,
};
use diffmpc::optim::line_search::{armijo, Armijo, LineSearch, SearchPath};
use diffmpc::optim::problem::{BoxBounds, Deadline, Problem, Solution, Termination};
use diffmpc::optim::qp::{solve_qp, Constraint};
use diffmpc::optim::qp_dual::solve_qp_dual;
use diffmpc::optim::sqp::{euclidean_projection, quasi_newton, QuasiNewtonOptions};
use diffmpc::Result;
use faer::Mat;
use nalgebra::DMatrix;

use crate::support::qp_reference;

const ARMIJO: Armijo = Armijo {
    c: 1e-4,
    shrink: 0.5,
    max_backtracks: 40,
};

/// f(x, y) = (1 − x)² + 100 (y − x²)².
struct Rosenbrock;

impl Problem for Rosenbrock {
    fn loss(&mut self, v: &[f64]) -> Result<f64> {
        let (x, y) = (v[0], v[1]);
        Ok((1.0 - x).powi(2) + 100.0 * (y - x * x).powi(2))
    }
    fn loss_and_gradient(&mut self, v: &[f64], g: &mut [f64]) -> Result<f64> {
        let (x, y) = (v[0], v[1]);
        g[0] = -2.0 * (1.0 - x) - 400.0 * x * (y - x * x);
        g[1] = 200.0 * (y - x * x);
        self.loss(v)
    }
}

/// f(x) = ½ xᵀQx + qᵀx with a dense SPD Q (tridiagonal plus a rank-one term), over the box
/// [−1, 1]ⁿ, built so that x* is known: x*_i = 1 with multiplier 1 for i ≡ 0 (mod 3), x*_i = −1
/// with multiplier 2 for i ≡ 1, and free x*_i = 0.3 sin i otherwise; q = −Q x* + g*, where g* is
/// the gradient at x* (−1 where the upper bound holds, +2 at the lower, 0 where free).
struct BoxQp {
    q_matrix: Vec<Vec<f64>>,
    q: Vec<f64>,
    solution: Vec<f64>,
}

impl BoxQp {
    fn new(n: usize) -> BoxQp {
        let mut q_matrix = vec![vec![0.0; n]; n];
        for i in 0..n {
            q_matrix[i][i] = 4.0;
            if i + 1 < n {
                q_matrix[i][i + 1] = -1.0;
                q_matrix[i + 1][i] = -1.0;
            }
        }
        let w: Vec<f64> = (0..n).map(|i| 0.1 * (i as f64 * 0.7).cos()).collect();
        for i in 0..n {
            for j in 0..n {
                q_matrix[i][j] += w[i] * w[j];
            }
        }
        let solution: Vec<f64> = (0..n)
            .map(|i| match i % 3 {
                0 => 1.0,
                1 => -1.0,
                _ => 0.3 * (i as f64).sin(),
            })
            .collect();
        let gradient_at_solution: Vec<f64> = (0..n)
            .map(|i| match i % 3 {
                0 => -1.0,
                1 => 2.0,
                _ => 0.0,
            })
            .collect();
        let q = (0..n)
            .map(|i| {
                let qx: f64 = (0..n).map(|j| q_matrix[i][j] * solution[j]).sum();
                gradient_at_solution[i] - qx
            })
            .collect();
        BoxQp {
            q_matrix,
            q,
            solution,
        }
    }

    fn bounds(&self) -> BoxBounds {
        let n = self.q.len();
        BoxBounds::new(vec![-1.0; n], vec![1.0; n])
    }

    fn constraints(&self) -> Vec<Constraint> {
        (0..self.q.len())
            .flat_map(|i| {
                [
                    Constraint::single(i, 1.0, -1.0),
                    Constraint::single(i, -1.0, -1.0),
                ]
            })
            .collect()
    }
}

impl Problem for BoxQp {
    fn loss(&mut self, x: &[f64]) -> Result<f64> {
        let mut g = vec![0.0; x.len()];
        self.loss_and_gradient(x, &mut g)
    }
    fn loss_and_gradient(&mut self, x: &[f64], g: &mut [f64]) -> Result<f64> {
        let n = x.len();
        let mut f = 0.0;
        for i in 0..n {
            let qx: f64 = (0..n).map(|j| self.q_matrix[i][j] * x[j]).sum();
            g[i] = qx + self.q[i];
            f += x[i] * (0.5 * qx + self.q[i]);
        }
        Ok(f)
    }
}

fn max_error(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .fold(0.0, |m: f64, (x, y)| m.max((x - y).abs()))
}

/// The reported loss is f at the returned iterate, bit for bit.
fn assert_loss_is_own(problem: &mut dyn Problem, solution: &Solution) {
    let again = problem.loss(&solution.x).unwrap();
    assert_eq!(
        solution.loss.to_bits(),
        again.to_bits(),
        "reported {} but f(x) = {again}",
        solution.loss
    );
}

fn sqp_options(max_iterations: usize) -> QuasiNewtonOptions {
    QuasiNewtonOptions {
        rates: vec![1e-3; 2],
        max_iterations,
        tolerance: 1e-12,
        armijo: ARMIJO,
        deadline: Deadline::none(),
    }
}

#[test]
fn quasi_newton_solves_rosenbrock_unconstrained_and_boxed() {
    let start = vec![-1.2, 1.0];
    let free = quasi_newton(&mut Rosenbrock, &[], start.clone(), &sqp_options(200)).unwrap();
    assert_eq!(free.termination, Termination::Converged, "{free:?}");
    assert!(max_error(&free.x, &[1.0, 1.0]) < 1e-8, "{:?}", free.x);
    assert_loss_is_own(&mut Rosenbrock, &free);
    // x ≤ 0.5: on y = x² the loss is (1 − x)², so the solution is (0.5, 0.25) with the bound active.
    let boxed = [
        Constraint::single(0, -1.0, -0.5),
        Constraint::single(0, 1.0, -2.0),
    ];
    let solution = quasi_newton(&mut Rosenbrock, &boxed, start, &sqp_options(200)).unwrap();
    assert_eq!(solution.termination, Termination::Converged, "{solution:?}");
    assert!(
        max_error(&solution.x, &[0.5, 0.25]) < 1e-8,
        "{:?}",
        solution.x
    );
    assert_loss_is_own(&mut Rosenbrock, &solution);
}

#[test]
fn projected_lbfgs_solves_rosenbrock_unconstrained_and_boxed() {
    let options = LbfgsbOptions {
        gradient_tolerance: 1e-10,
        ..LbfgsbOptions::default()
    };
    let mut free = BoxBounds::unbounded(2);
    let solution = lbfgsb(&mut Rosenbrock, &mut free, &[-1.2, 1.0], &options).unwrap();
    assert_eq!(solution.termination, Termination::Converged, "{solution:?}");
    assert!(
        max_error(&solution.x, &[1.0, 1.0]) < 1e-8,
        "{:?}",
        solution.x
    );
    assert!(solution.iterations < 100, "{solution:?}");
    assert_loss_is_own(&mut Rosenbrock, &solution);
    let mut boxed = BoxBounds::new(vec![-2.0, -2.0], vec![0.5, 2.0]);
    let solution = lbfgsb(&mut Rosenbrock, &mut boxed, &[-1.2, 1.0], &options).unwrap();
    assert_eq!(solution.termination, Termination::Converged, "{solution:?}");
    assert!(
        max_error(&solution.x, &[0.5, 0.25]) < 1e-8,
        "{:?}",
        solution.x
    );
    assert_loss_is_own(&mut Rosenbrock, &solution);
}

#[test]
fn projected_lbfgs_finds_the_known_solution_of_a_large_box_qp() {
    // 600 variables, two thirds of them at a bound: the size class of a moving-horizon state.
    let mut qp = BoxQp::new(600);
    let mut bounds = qp.bounds();
    let options = LbfgsbOptions {
        gradient_tolerance: 1e-11,
        ..LbfgsbOptions::default()
    };
    let start = vec![0.0; 600];
    let solution = lbfgsb(&mut qp, &mut bounds, &start, &options).unwrap();
    assert_eq!(solution.termination, Termination::Converged, "{solution:?}");
    assert!(solution.iterations < 60, "{}", solution.iterations);
    // Error ≈ projected gradient / smallest eigenvalue of Q (≈ 2).
    assert!(max_error(&solution.x, &qp.solution) < 1e-8);
    assert_loss_is_own(&mut qp, &solution);
}

#[test]
fn quasi_newton_finds_the_known_solution_of_a_box_qp() {
    let mut qp = BoxQp::new(30);
    let constraints = qp.constraints();
    // f ≈ −81: a step below ~1e-9 changes f by less than its rounding, so that is the
    // attainable stopping tolerance here.
    let options = QuasiNewtonOptions {
        rates: vec![0.1; 30],
        tolerance: 1e-8,
        ..sqp_options(200)
    };
    let solution = quasi_newton(&mut qp, &constraints, vec![0.0; 30], &options).unwrap();
    assert_eq!(solution.termination, Termination::Converged, "{solution:?}");
    assert!(solution.iterations < 50, "{solution:?}");
    let error = max_error(&solution.x, &qp.solution);
    assert!(error < 1e-7, "max |x − x*| = {error:e}");
    assert_loss_is_own(&mut qp, &solution);
}

#[test]
fn projected_gradient_descent_and_adam_reach_the_box_qp_solution() {
    let mut qp = BoxQp::new(30);
    // Projected gradient with rate 1/L (L ≤ 6.3 for this Q) converges linearly.
    let gradient = FirstOrderOptions {
        step: StepRule::Gradient,
        mode: ProjectionMode::Iterate,
        rates: vec![0.15; 30],
        max_iterations: 2000,
        tolerance: 1e-14,
        deadline: Deadline::none(),
    };
    let mut bounds = qp.bounds();
    let solution = projected_first_order(&mut qp, &mut bounds, vec![0.0; 30], &gradient).unwrap();
    assert_eq!(solution.termination, Termination::Converged, "{solution:?}");
    assert!(max_error(&solution.x, &qp.solution) < 1e-10);
    assert_loss_is_own(&mut qp, &solution);
    // The paper's composite form: Adam on a free z, f evaluated at P(z). Adam's fixed rate
    // leaves an oscillation of the order of the rate.
    let adam = FirstOrderOptions {
        step: StepRule::Adam(AdamParameters::default()),
        mode: ProjectionMode::Composite,
        rates: vec![1e-3; 30],
        max_iterations: 3000,
        tolerance: 0.0,
        deadline: Deadline::none(),
    };
    let solution = projected_first_order(&mut qp, &mut bounds, vec![0.0; 30], &adam).unwrap();
    assert_eq!(solution.termination, Termination::MaxIterations);
    assert!(
        max_error(&solution.x, &qp.solution) < 1e-2,
        "{:?}",
        solution.x
    );
    assert_loss_is_own(&mut qp, &solution);
}

/// f(x) = (x − 3)², which the "model" refuses to evaluate beyond x = 1.5 (as the swimmer refuses a
/// gait too fast for its time step).
struct RefusesBeyond;

impl Problem for RefusesBeyond {
    fn loss(&mut self, v: &[f64]) -> Result<f64> {
        if v[0] > 1.5 {
            return Err(diffmpc::Error::Numerical(format!(
                "x = {} is too far",
                v[0]
            )));
        }
        Ok((v[0] - 3.0).powi(2))
    }

    fn loss_and_gradient(&mut self, v: &[f64], g: &mut [f64]) -> Result<f64> {
        let loss = self.loss(v)?;
        g[0] = 2.0 * (v[0] - 3.0);
        Ok(loss)
    }
}

#[test]
fn a_first_order_iterate_the_model_refuses_ends_the_run_with_the_last_evaluated_one() {
    let mut bounds = diffmpc::optim::problem::BoxBounds::unbounded(1);
    for step in [
        StepRule::Gradient,
        StepRule::Adam(AdamParameters::default()),
    ] {
        let options = FirstOrderOptions {
            step,
            mode: ProjectionMode::Iterate,
            rates: vec![if step == StepRule::Gradient { 0.1 } else { 0.4 }],
            max_iterations: 50,
            tolerance: 0.0,
            deadline: Deadline::none(),
        };
        let solution =
            projected_first_order(&mut RefusesBeyond, &mut bounds, vec![0.0], &options).unwrap();
        assert_eq!(solution.termination, Termination::NonFinite, "{solution:?}");
        // Gradient steps of 0.1: 0 → 0.6 → 1.08 → 1.464 → 1.7712 (refused). Adam moves by about
        // the rate: 0 → 0.4 → 0.79 → 1.19 → ≈ 1.58 (refused).
        if step == StepRule::Gradient {
            assert!((solution.x[0] - 1.464).abs() < 1e-12, "{solution:?}");
        }
        assert!(solution.x[0] <= 1.5 && solution.loss == solution.history[3]);
        assert_eq!(solution.iterations, 5);
        assert_loss_is_own(&mut RefusesBeyond, &solution);
        assert!(solution.history[..4].iter().all(|l| l.is_finite()));
        assert!(solution.history[4].is_nan());
        // A start the model refuses has nothing to return: the error is the answer.
        let error = projected_first_order(&mut RefusesBeyond, &mut bounds, vec![2.0], &options)
            .unwrap_err();
        assert!(error.to_string().contains("too far"), "{error}");
    }
}

#[test]
fn adam_backtracking_decreases_monotonically_to_the_box_qp_solution() {
    let mut qp = BoxQp::new(30);
    let options = BacktrackingOptions {
        adam: AdamParameters::default(),
        rates: vec![0.05; 30],
        max_iterations: 3000,
        tolerance: 1e-13,
        armijo: ARMIJO,
        deadline: Deadline::none(),
    };
    let mut bounds = qp.bounds();
    let solution = adam_backtracking(&mut qp, &mut bounds, &[0.0; 30], &options).unwrap();
    assert!(
        solution.history.windows(2).all(|w| w[1] < w[0]),
        "loss rose"
    );
    assert!(solution.x.iter().all(|v| v.abs() <= 1.0), "infeasible");
    // Adam's momentum eventually points off the descent cone of the arc and the search stalls
    // near the minimum (the method is a heuristic; the paper uses it for a few iterations).
    let best = qp.loss(&qp.solution.clone()).unwrap();
    assert!(
        solution.loss >= best && solution.loss - best < 1e-3 * best.abs(),
        "{} vs f* = {best}",
        solution.loss
    );
    assert_loss_is_own(&mut qp, &solution);
}

/// y_k = a e^{b t_k} sampled without noise at t = 0, 0.1, …, 1.9.
struct ExponentialFit {
    t: Vec<f64>,
    y: Vec<f64>,
}

impl LeastSquares for ExponentialFit {
    fn residuals(&mut self, x: &[f64]) -> Result<Vec<f64>> {
        Ok(self
            .t
            .iter()
            .zip(&self.y)
            .map(|(t, y)| x[0] * (x[1] * t).exp() - y)
            .collect())
    }
    fn jacobian(&mut self, x: &[f64]) -> Result<Mat<f64>> {
        Ok(Mat::from_fn(self.t.len(), 2, |k, j| {
            let e = (x[1] * self.t[k]).exp();
            if j == 0 {
                e
            } else {
                x[0] * self.t[k] * e
            }
        }))
    }
}

#[test]
fn levenberg_marquardt_recovers_an_exponential_exactly_and_respects_a_box() {
    let t: Vec<f64> = (0..20).map(|k| 0.1 * k as f64).collect();
    let y = t.iter().map(|t| 2.5 * (-1.3 * t).exp()).collect();
    let mut fit = ExponentialFit { t, y };
    let mut options = LevenbergMarquardtOptions {
        lower: vec![f64::NEG_INFINITY; 2],
        upper: vec![f64::INFINITY; 2],
        max_iterations: 100,
        tolerance: 1e-15,
        deadline: Deadline::none(),
    };
    let solution = levenberg_marquardt(&mut fit, &[1.0, 0.0], &options).unwrap();
    assert_eq!(solution.termination, Termination::Converged, "{solution:?}");
    assert!(
        max_error(&solution.x, &[2.5, -1.3]) < 1e-10,
        "{:?}",
        solution.x
    );
    assert!(solution.iterations < 30, "{solution:?}");
    let again = sum_of_squares(&fit.residuals(&solution.x).unwrap());
    assert_eq!(solution.loss.to_bits(), again.to_bits());
    // With a ≤ 2 the fit ends on the bound.
    options.upper[0] = 2.0;
    let solution = levenberg_marquardt(&mut fit, &[1.0, 0.0], &options).unwrap();
    assert_eq!(solution.x[0], 2.0, "{solution:?}");
    let again = sum_of_squares(&fit.residuals(&solution.x).unwrap());
    assert_eq!(solution.loss.to_bits(), again.to_bits());
}

/// r_k = a_k (x − 0.7) + noise_k(x): a fit exact up to rounding-sized noise that depends on the
/// bits of x, as a simulator's outputs do. Counts the residual evaluations.
struct NoisyFloor {
    slopes: Vec<f64>,
    evaluations: usize,
}

impl NoisyFloor {
    const MINIMUM: f64 = 0.7;

    /// ±4e-16: a few ulps of the residuals' scale, so that GN steps at the minimum are a few ulps.
    fn noise(x: f64, k: usize) -> f64 {
        let mut h = x.to_bits() ^ (k as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
        h ^= h >> 33;
        h = h.wrapping_mul(0xFF51_AFD7_ED55_8CCD);
        h ^= h >> 33;
        4e-16 * ((h >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0)
    }
}

impl LeastSquares for NoisyFloor {
    fn residuals(&mut self, x: &[f64]) -> Result<Vec<f64>> {
        self.evaluations += 1;
        Ok(self
            .slopes
            .iter()
            .enumerate()
            .map(|(k, a)| a * (x[0] - Self::MINIMUM) + Self::noise(x[0], k))
            .collect())
    }
    fn jacobian(&mut self, _x: &[f64]) -> Result<Mat<f64>> {
        Ok(Mat::from_fn(self.slopes.len(), 1, |k, _| self.slopes[k]))
    }
}

#[test]
fn levenberg_marquardt_stops_at_the_rounding_floor_without_paying_for_trials() {
    let options = LevenbergMarquardtOptions {
        lower: vec![f64::NEG_INFINITY],
        upper: vec![f64::INFINITY],
        max_iterations: 100,
        // No tolerance: only the float64 floor of the step can end the run before its
        // iterations do, as in the swimmer's estimator.
        tolerance: 0.0,
        deadline: Deadline::none(),
    };
    let slopes = vec![1.3, 2.9, 0.6, 1.7, 2.2];
    // Started at the minimum, the Gauss–Newton step is noise over the slopes (< 1e-15): converged
    // on the first residuals, with no trial evaluated and x unchanged.
    let mut fit = NoisyFloor {
        slopes: slopes.clone(),
        evaluations: 0,
    };
    let solution = levenberg_marquardt(&mut fit, &[NoisyFloor::MINIMUM], &options).unwrap();
    assert_eq!(solution.termination, Termination::Converged, "{solution:?}");
    assert_eq!(fit.evaluations, 1, "{solution:?}");
    assert_eq!(solution.x[0].to_bits(), NoisyFloor::MINIMUM.to_bits());
    assert_eq!(solution.iterations, 1);
    assert!(solution.optimality < 1e-15, "{solution:?}");
    // From afar: to the minimum within a few ulps in a few iterations, each one trial, instead of
    // up to 30 rejected trials per iteration at the floor.
    let mut fit = NoisyFloor {
        slopes,
        evaluations: 0,
    };
    let solution = levenberg_marquardt(&mut fit, &[-2.0], &options).unwrap();
    assert_eq!(solution.termination, Termination::Converged, "{solution:?}");
    assert!(
        (solution.x[0] - NoisyFloor::MINIMUM).abs() < 1e-15,
        "{solution:?}"
    );
    assert!(solution.iterations <= 8, "{solution:?}");
    assert_eq!(fit.evaluations, solution.iterations, "{solution:?}");
    let again = sum_of_squares(&fit.residuals(&solution.x).unwrap());
    assert_eq!(solution.loss.to_bits(), again.to_bits());
}

/// min (x − 2)² + (y − 1)² subject to x + y ≤ 1: the projection of (2, 1) onto the half-plane,
/// (1, 0), with multiplier 2.
struct HalfPlane {
    multipliers: Vec<f64>,
    penalty: f64,
}

impl HalfPlane {
    fn objective(v: &[f64]) -> f64 {
        (v[0] - 2.0).powi(2) + (v[1] - 1.0).powi(2)
    }
}

impl Problem for HalfPlane {
    fn loss(&mut self, v: &[f64]) -> Result<f64> {
        let mut g = [0.0; 2];
        self.loss_and_gradient(v, &mut g)
    }
    fn loss_and_gradient(&mut self, v: &[f64], g: &mut [f64]) -> Result<f64> {
        g[0] = 2.0 * (v[0] - 2.0);
        g[1] = 2.0 * (v[1] - 1.0);
        let mut f = HalfPlane::objective(v);
        if self.penalty > 0.0 {
            let (lambda, rho) = (self.multipliers[0], self.penalty);
            let c = v[0] + v[1] - 1.0;
            let shifted = (c + lambda / rho).max(0.0);
            f += 0.5 * rho * (shifted * shifted - (lambda / rho).powi(2));
            g[0] += rho * shifted;
            g[1] += rho * shifted;
        }
        Ok(f)
    }
}

impl Constrained for HalfPlane {
    fn constraint_count(&self) -> usize {
        1
    }
    fn set_augmented_lagrangian(&mut self, multipliers: &[f64], penalty: f64) {
        self.multipliers = multipliers.to_vec();
        self.penalty = penalty;
    }
    fn constraint_values(&mut self, v: &[f64]) -> Result<Vec<f64>> {
        Ok(vec![v[0] + v[1] - 1.0])
    }
}

#[test]
fn augmented_lagrangian_around_lbfgs_meets_the_constraint_and_reports_the_plain_loss() {
    let mut problem = HalfPlane {
        multipliers: vec![],
        penalty: 0.0,
    };
    let options = AugmentedLagrangianOptions {
        max_outer_iterations: 30,
        penalty: 10.0,
        constraint_tolerance: 1e-9,
        deadline: Deadline::none(),
    };
    let inner = LbfgsbOptions {
        gradient_tolerance: 1e-12,
        ..LbfgsbOptions::default()
    };
    let solution = augmented_lagrangian(&mut problem, vec![0.0, 0.0], &options, |p, x| {
        lbfgsb(p, &mut BoxBounds::unbounded(2), &x, &inner)
    })
    .unwrap();
    assert_eq!(solution.termination, Termination::Converged, "{solution:?}");
    assert!(
        max_error(&solution.x, &[1.0, 0.0]) < 1e-8,
        "{:?}",
        solution.x
    );
    assert!(solution.optimality <= 1e-9);
    assert_eq!(problem.multipliers, Vec::<f64>::new(), "terms removed");
    assert_eq!(
        solution.loss.to_bits(),
        HalfPlane::objective(&solution.x).to_bits()
    );
}

#[test]
fn an_expired_deadline_returns_the_start_as_time_limit() {
    let past = Deadline::after(std::time::Instant::now(), Some(1e-9));
    std::thread::sleep(std::time::Duration::from_millis(2));
    let options = LbfgsbOptions {
        deadline: past,
        ..LbfgsbOptions::default()
    };
    let solution = lbfgsb(
        &mut Rosenbrock,
        &mut BoxBounds::unbounded(2),
        &[-1.2, 1.0],
        &options,
    )
    .unwrap();
    assert_eq!(solution.termination, Termination::TimeLimit);
    assert_eq!(solution.x, vec![-1.2, 1.0]);
    assert_loss_is_own(&mut Rosenbrock, &solution);
    let sqp = QuasiNewtonOptions {
        deadline: past,
        ..sqp_options(100)
    };
    let solution = quasi_newton(&mut Rosenbrock, &[], vec![-1.2, 1.0], &sqp).unwrap();
    assert_eq!(solution.termination, Termination::TimeLimit);
    assert_eq!(solution.iterations, 1);
}

/// f(x) = ½‖x‖², counting evaluations.
struct Bowl(usize);

impl Problem for Bowl {
    fn loss(&mut self, x: &[f64]) -> Result<f64> {
        self.0 += 1;
        Ok(0.5 * dot(x, x))
    }
    fn loss_and_gradient(&mut self, x: &[f64], g: &mut [f64]) -> Result<f64> {
        g.copy_from_slice(x);
        self.loss(x)
    }
}

#[test]
fn a_too_long_step_is_halved_until_the_armijo_test_holds() {
    // From x = 1 along d = −4 (slope −4): α = 1 gives f = 4.5 > 0.5, α = ½ gives f = 0.5 (not
    // below 0.5 − 2c), α = ¼ gives f = 0, accepted on the third trial.
    let mut bowl = Bowl(0);
    let armijo_rule = Armijo {
        c: 1e-4,
        shrink: 0.5,
        max_backtracks: 10,
    };
    let path = SearchPath::Segment {
        direction: &[-4.0],
        slope: -4.0,
    };
    let outcome = armijo(&mut bowl, &[1.0], 0.5, path, armijo_rule, Deadline::none()).unwrap();
    assert_eq!(
        outcome,
        LineSearch::Accepted {
            point: vec![0.0],
            loss: 0.0,
            moved: 1.0
        }
    );
    assert_eq!(bowl.0, 3);
}

#[test]
fn an_ascent_direction_fails_and_an_expired_deadline_evaluates_nothing() {
    let mut bowl = Bowl(0);
    let rule = Armijo {
        c: 1e-4,
        shrink: 0.5,
        max_backtracks: 3,
    };
    let up = SearchPath::Segment {
        direction: &[1.0],
        slope: 1.0,
    };
    let outcome = armijo(&mut bowl, &[1.0], 0.5, up, rule, Deadline::none()).unwrap();
    assert_eq!(outcome, LineSearch::Failed);
    assert_eq!(bowl.0, 4);
    let past = Deadline::after(std::time::Instant::now(), Some(1e-9));
    std::thread::sleep(std::time::Duration::from_millis(1));
    let down = SearchPath::Segment {
        direction: &[-1.0],
        slope: -1.0,
    };
    let outcome = armijo(&mut bowl, &[1.0], 0.5, down, rule, past).unwrap();
    assert_eq!(outcome, LineSearch::TimeLimit);
    assert_eq!(bowl.0, 4);
}

/// splitmix64: a small deterministic generator for random test problems (no `rand` dependency).
struct SplitMix(u64);

impl SplitMix {
    fn uniform(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    }
    fn symmetric(&mut self) -> f64 {
        2.0 * self.uniform() - 1.0
    }
}

/// A plan-shaped QP: a random SPD inverse Hessian (dense, condition up to ~1e3), a random gradient
/// large enough to push about half the box and rate limits of a stages × inputs plan active, and a
/// feasible random start (every limit contains it).
fn random_plan_qp(
    rng: &mut SplitMix,
    stages: usize,
    inputs: usize,
) -> (DMatrix<f64>, Vec<f64>, Vec<Constraint>, Vec<f64>) {
    let n = stages * inputs;
    let w = DMatrix::from_fn(n, n, |_, _| rng.symmetric());
    let mut h = &w * w.transpose() / n as f64;
    for i in 0..n {
        h[(i, i)] += 1e-3 + rng.uniform();
    }
    let start: Vec<f64> = (0..n).map(|_| 0.05 * rng.symmetric()).collect();
    let mut constraints = Vec::new();
    for k in 0..stages {
        for j in 0..inputs {
            let i = k * inputs + j;
            let bound = 0.2 + rng.uniform();
            constraints.push(Constraint::single(i, 1.0, -bound));
            constraints.push(Constraint::single(i, -1.0, -bound));
            if k > 0 {
                let rate = 0.1 + 0.5 * rng.uniform();
                constraints.push(Constraint::pair(i, 1.0, i - inputs, -1.0, -rate));
                constraints.push(Constraint::pair(i, -1.0, i - inputs, 1.0, -rate));
            }
        }
    }
    let g = (0..n).map(|_| 20.0 * rng.symmetric()).collect();
    (h, g, constraints, start)
}

#[test]
fn the_active_set_qp_matches_the_implementation_it_replaced() {
    // The rewrite keeps the Gram–Schmidt basis of the working set instead of rebuilding it (the
    // same arithmetic in the same order) and moved from nalgebra to faer (another Cholesky and
    // matrix-product summation order): solutions agree to round-off of the KKT solves (1e-12
    // relative to the bounds, which are O(1)), active sets and iteration counts exactly.
    let mut rng = SplitMix(0x5eed_0013);
    let mut worst = 0.0f64;
    let mut active_total = 0;
    for (trial, (stages, inputs)) in [(5, 7), (3, 2), (10, 4), (6, 7), (1, 9)]
        .into_iter()
        .cycle()
        .take(20)
        .enumerate()
    {
        let (h, g, constraints, start) = random_plan_qp(&mut rng, stages, inputs);
        let mut p_new = start.clone();
        let mut w_new = Vec::new();
        let h_faer = Mat::from_fn(h.nrows(), h.ncols(), |i, j| h[(i, j)]);
        let it_new = solve_qp(&h_faer, &g, &constraints, &mut p_new, &mut w_new).unwrap();
        let mut p_old = start.clone();
        let mut w_old = Vec::new();
        let it_old =
            qp_reference::reference_solve_qp(&h, &g, &constraints, &mut p_old, &mut w_old).unwrap();
        worst = worst.max(max_error(&p_new, &p_old));
        assert_eq!(w_new, w_old, "trial {trial}: active sets differ");
        assert_eq!(it_new, it_old, "trial {trial}: iteration counts differ");
        for (i, c) in constraints.iter().enumerate() {
            assert!(
                c.slack(&p_new) >= -1e-12,
                "trial {trial}: constraint {i} violated"
            );
        }
        // A warm start from the final active set is optimal at once.
        let mut p_warm = p_new.clone();
        let mut w_warm = w_new.clone();
        let mut p_warm_old = p_new.clone();
        let mut w_warm_old = w_new.clone();
        solve_qp(&h_faer, &g, &constraints, &mut p_warm, &mut w_warm).unwrap();
        qp_reference::reference_solve_qp(&h, &g, &constraints, &mut p_warm_old, &mut w_warm_old)
            .unwrap();
        worst = worst.max(max_error(&p_warm, &p_warm_old));
        assert_eq!(w_warm, w_warm_old, "trial {trial}: warm active sets differ");
        active_total += w_new.len();
    }
    assert!(worst <= 1e-12, "largest difference {worst:e}");
    // Not a vacuous comparison: the problems do bind (about half the limits of each plan).
    assert!(
        active_total > 100,
        "only {active_total} constraints active in all"
    );
}

/// [`random_plan_qp`] plus general rows: per stage, two random rows over all of its inputs
/// (a linear constraint coupling a stage's inputs, as the MPC's input-only JSON constraints give),
/// with right-hand sides the start satisfies with a small random margin, so about half of them
/// bind at the solution.
fn random_plan_qp_with_rows(
    rng: &mut SplitMix,
    stages: usize,
    inputs: usize,
) -> (DMatrix<f64>, Vec<f64>, Vec<Constraint>, Vec<f64>) {
    let (h, g, mut constraints, start) = random_plan_qp(rng, stages, inputs);
    for k in 0..stages {
        for _ in 0..2 {
            let terms: Vec<(usize, f64)> = (0..inputs)
                .map(|j| (k * inputs + j, rng.symmetric()))
                .collect();
            let row = Constraint::row(terms, 0.0);
            let rhs = row.dot(&start) - 0.1 * rng.uniform();
            constraints.push(Constraint::row(row.terms().to_vec(), rhs));
        }
    }
    (h, g, constraints, start)
}

#[test]
fn the_active_set_qp_with_general_rows_matches_the_reference_implementation() {
    // General rows go through the same range-space arithmetic as box and rate rows (only the
    // number of terms differs), so the primal method and the reference agree to round-off of the
    // KKT solves with the same active sets and iteration counts, as on the sparse problems.
    let mut rng = SplitMix(0x5eed_0021);
    let mut worst = 0.0f64;
    let mut rows_active = 0;
    for (trial, (stages, inputs)) in [(5, 7), (3, 2), (10, 4), (6, 3), (1, 9)]
        .into_iter()
        .cycle()
        .take(20)
        .enumerate()
    {
        let (h, g, constraints, start) = random_plan_qp_with_rows(&mut rng, stages, inputs);
        let h_faer = Mat::from_fn(h.nrows(), h.ncols(), |i, j| h[(i, j)]);
        let (mut p_new, mut w_new) = (start.clone(), Vec::new());
        let it_new = solve_qp(&h_faer, &g, &constraints, &mut p_new, &mut w_new).unwrap();
        let (mut p_old, mut w_old) = (start.clone(), Vec::new());
        let it_old =
            qp_reference::reference_solve_qp(&h, &g, &constraints, &mut p_old, &mut w_old).unwrap();
        worst = worst.max(max_error(&p_new, &p_old));
        assert_eq!(w_new, w_old, "trial {trial}: active sets differ");
        assert_eq!(it_new, it_old, "trial {trial}: iteration counts differ");
        for (i, c) in constraints.iter().enumerate() {
            assert!(c.slack(&p_new) >= -1e-12, "trial {trial}: {i} violated");
        }
        rows_active += w_new
            .iter()
            .filter(|&&i| constraints[i].terms().len() > 2)
            .count();
    }
    eprintln!("general rows vs reference: {worst:e}, {rows_active} rows active");
    assert!(worst <= 1e-12, "largest difference {worst:e}");
    assert!(
        rows_active > 20,
        "only {rows_active} general rows active in all"
    );
}

#[test]
fn the_dual_qp_needs_no_feasible_start_and_matches_the_primal_solution() {
    // The dual method starts at the unconstrained minimiser (infeasible here: the gradient pushes
    // half the limits active) and reaches the unique minimiser the primal method finds from a
    // feasible start, on sparse-only and on general-row problems, with H the random SPD model and
    // with H = I (the Euclidean projection the MPC starts from).
    let mut rng = SplitMix(0x5eed_0022);
    let mut worst = 0.0f64;
    let mut worst_violation = 0.0f64;
    for (trial, (stages, inputs)) in [(5, 7), (3, 2), (10, 4), (6, 3), (1, 9)]
        .into_iter()
        .cycle()
        .take(20)
        .enumerate()
    {
        let (h, g, constraints, start) = if trial % 2 == 0 {
            random_plan_qp(&mut rng, stages, inputs)
        } else {
            random_plan_qp_with_rows(&mut rng, stages, inputs)
        };
        let n = start.len();
        for identity in [false, true] {
            let h_faer = if identity {
                Mat::<f64>::identity(n, n)
            } else {
                Mat::from_fn(n, n, |i, j| h[(i, j)])
            };
            let mut primal = start.clone();
            solve_qp(&h_faer, &g, &constraints, &mut primal, &mut Vec::new()).unwrap();
            let (dual, active) = solve_qp_dual(&h_faer, &g, &constraints).unwrap();
            worst = worst.max(max_error(&primal, &dual));
            for c in &constraints {
                worst_violation = worst_violation.max(-c.slack(&dual));
            }
            for &i in &active {
                assert!(constraints[i].slack(&dual).abs() <= 1e-12, "trial {trial}");
            }
        }
    }
    eprintln!("dual vs primal: {worst:e}, violation {worst_violation:e}");
    assert!(worst <= 1e-10, "largest difference {worst:e}");
    assert!(
        worst_violation <= 1e-12,
        "largest violation {worst_violation:e}"
    );
}

#[test]
fn an_empty_polytope_is_an_error_naming_a_constraint_not_a_hang() {
    // Three entries each in [−1, 0.5] whose sum must reach 2 (at most 1.5 is possible), and a
    // pair of parallel rows that exclude each other; the projection from an infeasible start
    // reports it too.
    let mut constraints: Vec<Constraint> = (0..3)
        .flat_map(|i| {
            [
                Constraint::single(i, 1.0, -1.0),
                Constraint::single(i, -1.0, -0.5),
            ]
        })
        .collect();
    constraints.push(Constraint::row(vec![(0, 1.0), (1, 1.0), (2, 1.0)], 2.0));
    let h = Mat::<f64>::identity(3, 3);
    let message = solve_qp_dual(&h, &[0.3, -0.2, 0.1], &constraints)
        .unwrap_err()
        .to_string();
    assert!(message.contains("admit no point"), "{message}");
    let message = euclidean_projection(&[0.0; 3], vec![0.0; 3], &constraints)
        .unwrap_err()
        .to_string();
    assert!(message.contains("admit no point"), "{message}");
    let parallel = [
        Constraint::row(vec![(0, 1.0), (1, 2.0)], 1.0),
        Constraint::row(vec![(0, -2.0), (1, -4.0)], 0.0),
    ];
    let message = solve_qp_dual(&h, &[0.0; 3], &parallel)
        .unwrap_err()
        .to_string();
    assert!(message.contains("admit no point"), "{message}");
    // Feasible but tight: the sum must reach 1.5 exactly, the only point is (0.5, 0.5, 0.5).
    constraints.last_mut().unwrap().rhs = 1.5;
    let (p, _) = solve_qp_dual(&h, &[0.3, -0.2, 0.1], &constraints).unwrap();
    assert!(max_error(&p, &[0.5; 3]) <= 1e-15, "{p:?}");
}
