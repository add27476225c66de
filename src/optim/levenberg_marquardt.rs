//! Box-projected Levenberg–Marquardt on a least-squares problem min ‖r(x)‖², l ≤ x ≤ u: the
//! Gauss–Newton normal equations (JᵀJ + μ (diag JᵀJ + ε I)) δ = −Jᵀr with Marquardt's scaling,
//! the trial clamped into the box and accepted when it does not raise the cost; μ shrinks threefold
//! after a success and grows fourfold after a failure.
//!
//! A proposed step no larger than the tolerance (or than a few float64 ulps of x, whichever is
//! larger) ends the run as converged before its trial is evaluated, as MINPACK's `lmder` stops
//! when its trust region falls below `xtol`·‖x‖ (or below machine precision). At a fit exact to
//! rounding the residuals are noise: the trial's cost is above or below the current one by
//! chance, and a rejected trial only shrinks the step further. Without this test the swimmer's
//! converged estimator paid for at least one such trial per update (five 4 000-step forward runs
//! at 256²), and for more whenever they were rejected.

use faer::linalg::solvers::Solve;
use faer::{Col, Mat, Side};

use crate::error::{Error, Result};
use crate::optim::dense::norm_inf;
use crate::optim::problem::{Deadline, Solution, Termination};

/// Stacked residuals r(x) and their Jacobian.
pub trait LeastSquares {
    fn residuals(&mut self, x: &[f64]) -> Result<Vec<f64>>;

    /// J = ∂r/∂x at x (residuals × x.len()).
    fn jacobian(&mut self, x: &[f64]) -> Result<Mat<f64>>;

    /// r(x) and J(x) together: a problem whose Jacobian's evaluation carries the residuals
    /// (forward mode) overrides it and saves their separate evaluation. The first iteration
    /// takes its residuals from here.
    fn residuals_and_jacobian(&mut self, x: &[f64]) -> Result<(Vec<f64>, Mat<f64>)> {
        let r = self.residuals(x)?;
        Ok((r, self.jacobian(x)?))
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct LevenbergMarquardtOptions {
    pub lower: Vec<f64>,
    pub upper: Vec<f64>,
    pub max_iterations: usize,
    /// Stop when the relative cost decrease or the step (relative to 1 + ‖x‖∞) is below this.
    pub tolerance: f64,
    pub deadline: Deadline,
}

/// Steps of at most this many ulps of (1 + ‖x‖∞) are below what the cost can resolve: the
/// outputs of a simulator move by rounding for them.
const STEP_FLOOR_ULPS: f64 = 4.0;

/// The step below which no trial is evaluated: the tolerance's, or the float64 floor.
fn smallest_step(tolerance: f64, x: &[f64]) -> f64 {
    tolerance.max(STEP_FLOOR_ULPS * f64::EPSILON) * (1.0 + norm_inf(x))
}

/// ‖r‖², the cost LM minimises (and reports).
pub fn sum_of_squares(r: &[f64]) -> f64 {
    r.iter().map(|v| v * v).sum()
}

/// Solves the damped normal equations for δ; None when the Cholesky factorisation fails.
pub fn damped_step(jtj: &Mat<f64>, jtr: &Col<f64>, mu: f64) -> Option<Col<f64>> {
    let n = jtj.nrows();
    let largest = (0..n).fold(0.0f64, |m, i| m.max(jtj[(i, i)].abs()));
    let mut a = jtj.clone();
    for i in 0..n {
        // Marquardt's scaling, with a floor so a flat direction stays solvable.
        a[(i, i)] += mu * (jtj[(i, i)] + 1e-12 * (1.0 + largest));
    }
    let factor = a.llt(Side::Lower).ok()?;
    Some(-factor.solve(jtr))
}

/// JᵀJ and Jᵀr.
pub fn normal_equations(jac: &Mat<f64>, r: &[f64]) -> (Mat<f64>, Col<f64>) {
    let rv = Col::from_fn(r.len(), |i| r[i]);
    let jtj = jac.transpose() * jac;
    let jtr = jac.transpose() * rv;
    (jtj, jtr)
}

/// Runs from x (inside the box).
pub fn levenberg_marquardt(
    problem: &mut dyn LeastSquares,
    x: &[f64],
    options: &LevenbergMarquardtOptions,
) -> Result<Solution> {
    let n = x.len();
    let mut x = x.to_vec();
    // The first Jacobian comes with the first residuals where it can (and is then not evaluated
    // again at the top of the first iteration). A joint evaluation that fails on the numbers is
    // redone as the residuals alone, so a start that is not finite is reported as without it; any
    // other failure (a cancellation, a callback's error) ends the run at once, as it would have
    // at the first Jacobian.
    let mut first_jacobian = None;
    let mut r = if options.max_iterations > 0 && !options.deadline.expired() {
        match problem.residuals_and_jacobian(&x) {
            Ok((r, jac)) => {
                first_jacobian = Some(jac);
                r
            }
            Err(Error::Numerical(_) | Error::NonFinite(_)) => problem.residuals(&x)?,
            Err(e) => return Err(e),
        }
    } else {
        problem.residuals(&x)?
    };
    let mut cost = sum_of_squares(&r);
    let mut history = vec![cost];
    let finish = |x, termination, iterations, loss, optimality, history| {
        Ok(Solution {
            x,
            termination,
            iterations,
            loss,
            optimality,
            history,
        })
    };
    if !cost.is_finite() {
        return finish(x, Termination::NonFinite, 0, cost, f64::NAN, history);
    }
    let mut mu = 1e-3;
    let mut termination = Termination::MaxIterations;
    let mut iterations = 0;
    let mut last_step = f64::NAN;
    'outer: while iterations < options.max_iterations {
        if options.deadline.expired() {
            termination = Termination::TimeLimit;
            break;
        }
        iterations += 1;
        let jac = match first_jacobian.take() {
            Some(jac) => jac,
            None => problem.jacobian(&x)?,
        };
        let (jtj, jtr) = normal_equations(&jac, &r);
        if jtr.iter().all(|v| *v == 0.0) {
            termination = Termination::Converged;
            break;
        }
        let mut accepted = false;
        for _ in 0..30 {
            if options.deadline.expired() {
                termination = Termination::TimeLimit;
                break 'outer;
            }
            let Some(delta) = damped_step(&jtj, &jtr, mu) else {
                mu *= 4.0;
                continue;
            };
            let trial: Vec<f64> = (0..n)
                .map(|i| (x[i] + delta[i]).clamp(options.lower[i], options.upper[i]))
                .collect();
            let step = (0..n).fold(0.0, |m, i| f64::max(m, (trial[i] - x[i]).abs()));
            if step <= smallest_step(options.tolerance, &x) {
                // Converged by the step test without paying for a trial that cannot change x
                // by more than the tolerance (nor, at the floor, be told from rounding).
                last_step = step;
                termination = Termination::Converged;
                break 'outer;
            }
            let trial_r = match problem.residuals(&trial) {
                Ok(r) => r,
                Err(Error::Numerical(_)) => {
                    mu *= 4.0;
                    continue;
                }
                Err(e) => return Err(e),
            };
            let trial_cost = sum_of_squares(&trial_r);
            if trial_cost.is_finite() && trial_cost <= cost {
                last_step = step;
                let decrease = cost - trial_cost;
                x = trial;
                r = trial_r;
                let previous = cost;
                cost = trial_cost;
                mu = (mu / 3.0).max(1e-15);
                accepted = true;
                history.push(cost);
                if decrease <= options.tolerance * previous
                    || last_step <= options.tolerance * (1.0 + norm_inf(&x))
                {
                    termination = Termination::Converged;
                }
                break;
            }
            mu *= 4.0;
        }
        if !accepted {
            // No damping decreases the cost: at the float64 floor of a minimum.
            termination = if cost == 0.0 || mu > 1e10 {
                Termination::Converged
            } else {
                Termination::Stalled
            };
            break;
        }
        if termination == Termination::Converged {
            break;
        }
    }
    finish(x, termination, iterations, cost, last_step, history)
}
