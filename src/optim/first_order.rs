//! Projected first-order loops: Adam steps or plain gradient steps, the feasible set kept by a
//! projection in one of two ways.
//!
//! - [`ProjectionMode::Composite`], the paper's MPC solver: the iterate z is free, the loss is
//!   f(P(z)), and the gradient flows back through P's VJP; the returned plan is P(z).
//! - [`ProjectionMode::Iterate`], the paper's estimators: x ← P(x + Δ), so every iterate is
//!   feasible and the gradient is taken at x itself.
//!
//! The loss is not monotone along these iterations, so the last iterate is returned (re-evaluated
//! once so that the reported loss is its own) except on a deadline, which returns the best
//! evaluated one.
//!
//! [`projected_first_order`] starts Adam afresh; [`projected_adam_continued`] continues the
//! moments of an earlier run (a controller's previous solve) and leaves them where this run
//! ends.

use crate::error::{Error, Result};
use crate::optim::adam::{Adam, AdamParameters};
use crate::optim::dense::{all_finite, norm_inf};
use crate::optim::problem::{Deadline, Problem, Projection, Solution, Termination};

/// The step rule.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum StepRule {
    /// Adam's bias-corrected step with a learning rate per coordinate.
    Adam(AdamParameters),
    /// Δ = −rate ⊙ ∇f.
    Gradient,
}

/// Where the projection acts (see the module documentation).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ProjectionMode {
    Composite,
    Iterate,
}

#[derive(Debug, Clone, PartialEq)]
pub struct FirstOrderOptions {
    pub step: StepRule,
    pub mode: ProjectionMode,
    /// One learning rate per coordinate.
    pub rates: Vec<f64>,
    pub max_iterations: usize,
    /// Stop when the step (Composite) or the projected move (Iterate) is below
    /// `tolerance · (1 + ‖z‖∞)`.
    pub tolerance: f64,
    pub deadline: Deadline,
}

/// Runs the loop from z (feasible in Iterate mode), Adam's moments (if the step rule is Adam)
/// starting at zero.
pub fn projected_first_order(
    problem: &mut dyn Problem,
    projection: &mut dyn Projection,
    z: Vec<f64>,
    options: &FirstOrderOptions,
) -> Result<Solution> {
    let mut adam = match options.step {
        StepRule::Adam(parameters) => Some(Adam::new(z.len(), parameters)),
        StepRule::Gradient => None,
    };
    run(problem, projection, z, options, adam.as_mut())
}

/// Runs the Adam loop from z with the moments of an earlier run, and leaves in `moments` the
/// moments this run ends with. `options.step` must be Adam with `moments`' own parameters, and
/// the moments must cover z.
pub fn projected_adam_continued(
    problem: &mut dyn Problem,
    projection: &mut dyn Projection,
    z: Vec<f64>,
    options: &FirstOrderOptions,
    moments: &mut Adam,
) -> Result<Solution> {
    let StepRule::Adam(parameters) = options.step else {
        return Err(Error::InvalidArgument(
            "continued Adam: the run's step rule is not Adam".into(),
        ));
    };
    moments.check_fits(parameters, z.len())?;
    run(problem, projection, z, options, Some(moments))
}

fn run(
    problem: &mut dyn Problem,
    projection: &mut dyn Projection,
    mut z: Vec<f64>,
    options: &FirstOrderOptions,
    mut adam: Option<&mut Adam>,
) -> Result<Solution> {
    let n = z.len();
    let rates = &options.rates;
    let composite = options.mode == ProjectionMode::Composite;
    let mut x = vec![0.0; n];
    let (mut g_x, mut g_z, mut step, mut next) =
        (vec![0.0; n], vec![0.0; n], vec![0.0; n], vec![0.0; n]);
    let mut termination = Termination::MaxIterations;
    let mut history = Vec::new();
    // The last finite evaluated (x, f(x)), and the best one (for a deadline).
    let mut last: Option<(Vec<f64>, f64)> = None;
    let mut best: Option<(Vec<f64>, f64)> = None;
    let mut iterations = 0;
    let mut optimality = f64::NAN;
    for _ in 0..options.max_iterations {
        if composite {
            projection.project(&z, &mut x);
        } else {
            x.copy_from_slice(&z);
        }
        let loss = match problem.loss_and_gradient(&x, &mut g_x) {
            // An iterate the model cannot evaluate (a simulator that refuses a gait too fast for
            // its time step) ends the run like a non-finite loss: the last evaluated iterate is
            // returned. Without one, the start itself failed and the error is the answer.
            Err(Error::Numerical(_)) if last.is_some() => f64::NAN,
            evaluated => evaluated?,
        };
        iterations += 1;
        history.push(loss);
        if !loss.is_finite() || !all_finite(&g_x) {
            termination = Termination::NonFinite;
            break;
        }
        last = Some((x.clone(), loss));
        if best.as_ref().is_none_or(|(_, b)| loss < *b) {
            best = last.clone();
        }
        if options.deadline.expired() {
            termination = Termination::TimeLimit;
            break;
        }
        let gradient = if composite {
            projection.project_vjp(&g_x, &mut g_z);
            &g_z
        } else {
            &g_x
        };
        match &mut adam {
            Some(adam) => adam.direction(gradient, rates, &mut step),
            None => {
                for i in 0..n {
                    step[i] = -rates[i] * gradient[i];
                }
            }
        }
        if composite {
            for (zi, si) in z.iter_mut().zip(&step) {
                *zi += si;
            }
            optimality = norm_inf(&step);
        } else {
            for i in 0..n {
                next[i] = z[i] + step[i];
            }
            projection.project(&next, &mut x);
            optimality = 0.0;
            for i in 0..n {
                optimality = f64::max(optimality, (x[i] - z[i]).abs());
            }
            z.copy_from_slice(&x);
        }
        if optimality <= options.tolerance * (1.0 + norm_inf(&z)) {
            termination = Termination::Converged;
            break;
        }
    }
    let returned = match termination {
        Termination::TimeLimit => best,
        Termination::NonFinite => last,
        _ => {
            // The step after the last evaluation moved the iterate: evaluate it once more so the
            // reported loss is the returned iterate's own.
            if composite {
                projection.project(&z, &mut x);
            } else {
                x.copy_from_slice(&z);
            }
            match problem.loss(&x) {
                Ok(loss) if loss.is_finite() => Some((x.clone(), loss)),
                Ok(_) | Err(Error::Numerical(_)) => {
                    termination = Termination::NonFinite;
                    last
                }
                Err(e) => return Err(e),
            }
        }
    };
    let (x, loss) = returned.unwrap_or_else(|| {
        // Not even the start had a finite loss: hand back the feasible start.
        if composite {
            projection.project(&z, &mut x);
        } else {
            x.copy_from_slice(&z);
        }
        (x, f64::NAN)
    });
    Ok(Solution {
        x,
        termination,
        iterations,
        loss,
        optimality,
        history,
    })
}
