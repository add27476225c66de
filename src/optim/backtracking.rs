//! Adam with backtracking (the paper's fluid variant): Adam's step as a direction, the projection
//! arc P(x + α Δ) searched by the shared Armijo rule, so every iterate is feasible and the loss
//! never rises.

use crate::error::Result;
use crate::optim::adam::{Adam, AdamParameters};
use crate::optim::dense::{all_finite, norm_inf};
use crate::optim::line_search::{armijo, Armijo, LineSearch, SearchPath};
use crate::optim::problem::{Deadline, Problem, Projection, Solution, Termination};

#[derive(Debug, Clone, PartialEq)]
pub struct BacktrackingOptions {
    pub adam: AdamParameters,
    /// One learning rate per coordinate.
    pub rates: Vec<f64>,
    /// Counts the first evaluation as an iteration.
    pub max_iterations: usize,
    /// Stop when an accepted move is below `tolerance · (1 + ‖x‖∞)`.
    pub tolerance: f64,
    pub armijo: Armijo,
    pub deadline: Deadline,
}

/// Runs from P(start), Adam's moments starting at zero.
pub fn adam_backtracking(
    problem: &mut dyn Problem,
    projection: &mut dyn Projection,
    start: &[f64],
    options: &BacktrackingOptions,
) -> Result<Solution> {
    let mut adam = Adam::new(start.len(), options.adam);
    adam_backtracking_continued(problem, projection, start, options, &mut adam)
}

/// Runs from P(start) with the moments of an earlier run (a controller's previous solve), and
/// leaves in `moments` the moments this run ends with. They must cover `start` and have
/// `options.adam` as their parameters.
pub fn adam_backtracking_continued(
    problem: &mut dyn Problem,
    projection: &mut dyn Projection,
    start: &[f64],
    options: &BacktrackingOptions,
    adam: &mut Adam,
) -> Result<Solution> {
    let len = start.len();
    adam.check_fits(options.adam, len)?;
    let mut x = vec![0.0; len];
    projection.project(start, &mut x);
    let mut g = vec![0.0; len];
    let mut loss = problem.loss_and_gradient(&x, &mut g)?;
    let mut history = vec![loss];
    if !loss.is_finite() || !all_finite(&g) {
        return Ok(Solution {
            x,
            termination: Termination::NonFinite,
            iterations: 1,
            loss,
            optimality: f64::NAN,
            history,
        });
    }
    let mut step = vec![0.0; len];
    let mut termination = Termination::MaxIterations;
    let mut iterations = 1;
    let mut last_move = f64::NAN;
    while iterations < options.max_iterations {
        if options.deadline.expired() {
            termination = Termination::TimeLimit;
            break;
        }
        iterations += 1;
        adam.direction(&g, &options.rates, &mut step);
        let path = SearchPath::ProjectedArc {
            direction: &step,
            gradient: &g,
            projection: &mut *projection,
        };
        match armijo(problem, &x, loss, path, options.armijo, options.deadline)? {
            LineSearch::Accepted { point, moved, .. } => {
                last_move = moved;
                x = point;
            }
            LineSearch::Failed => {
                termination = Termination::Stalled;
                break;
            }
            LineSearch::TimeLimit => {
                termination = Termination::TimeLimit;
                break;
            }
        }
        // The gradient at the accepted point (the loss is recomputed with it: the plant's memo
        // makes that the reverse sweep only).
        let new_loss = problem.loss_and_gradient(&x, &mut g)?;
        loss = new_loss;
        history.push(loss);
        if !all_finite(&g) {
            termination = Termination::NonFinite;
            break;
        }
        if last_move <= options.tolerance * (1.0 + norm_inf(&x)) {
            termination = Termination::Converged;
            break;
        }
    }
    Ok(Solution {
        x,
        termination,
        iterations,
        loss,
        optimality: last_move,
        history,
    })
}
