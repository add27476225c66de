//! Inequality constraints g(x) ≤ 0 by the method of multipliers, around any inner solver: each
//! outer iteration minimises
//!
//!     f(x) + Σ (ρ/2)[max(0, g + λ/ρ)² − (λ/ρ)²]
//!
//! from the previous iterate, then λ ← max(0, λ + ρ g), and ρ grows tenfold whenever the violation
//! did not shrink fourfold (capped at 10⁶ times its start: an infeasible problem would otherwise
//! grow it without bound; the multipliers still push the violation down). Constraints the inner
//! solver keeps (a box, a polytope) stay exact throughout.

use crate::error::Result;
use crate::optim::problem::{Deadline, Problem, Solution, Termination};

/// A problem with inequality constraints that can add the augmented-Lagrangian terms to its loss.
pub trait Constrained: Problem {
    fn constraint_count(&self) -> usize;

    /// From now on `loss` is the augmented one with these λ and ρ; no λ and ρ = 0 restore f.
    fn set_augmented_lagrangian(&mut self, multipliers: &[f64], penalty: f64);

    /// g(x), one value per constraint (≤ 0 where satisfied).
    fn constraint_values(&mut self, x: &[f64]) -> Result<Vec<f64>>;
}

#[derive(Debug, Clone, PartialEq)]
pub struct AugmentedLagrangianOptions {
    pub max_outer_iterations: usize,
    /// The first ρ.
    pub penalty: f64,
    /// The largest violation max g accepted as feasible.
    pub constraint_tolerance: f64,
    pub deadline: Deadline,
}

/// Runs the outer loop from `start` with `inner` as the solver of each subproblem. The returned
/// loss is f itself at the returned iterate (not the augmented value), the optimality measure is
/// the final violation, the iteration count sums the inner ones.
pub fn augmented_lagrangian<P: Constrained + ?Sized>(
    problem: &mut P,
    start: Vec<f64>,
    options: &AugmentedLagrangianOptions,
    mut inner: impl FnMut(&mut P, Vec<f64>) -> Result<Solution>,
) -> Result<Solution> {
    let mut multipliers = vec![0.0; problem.constraint_count()];
    let mut penalty = options.penalty;
    let mut x = start;
    let mut iterations = 0;
    let mut history = Vec::new();
    let mut previous_violation = f64::INFINITY;
    let mut termination = Termination::MaxIterations;
    let mut loss = f64::NAN;
    let mut violation = f64::INFINITY;
    for _ in 0..options.max_outer_iterations {
        problem.set_augmented_lagrangian(&multipliers, penalty);
        let solution = inner(problem, x)?;
        x = solution.x;
        iterations += solution.iterations;
        history.extend(solution.history);
        loss = solution.loss;
        if solution.termination == Termination::NonFinite {
            termination = Termination::NonFinite;
            break;
        }
        let g = problem.constraint_values(&x)?;
        violation = g.iter().fold(0.0f64, |m, v| m.max(*v));
        if solution.termination == Termination::TimeLimit || options.deadline.expired() {
            termination = Termination::TimeLimit;
            break;
        }
        for (lambda, gi) in multipliers.iter_mut().zip(&g) {
            *lambda = (*lambda + penalty * gi).max(0.0);
        }
        if violation <= options.constraint_tolerance {
            termination = if solution.termination == Termination::MaxIterations {
                Termination::MaxIterations
            } else {
                Termination::Converged
            };
            if termination == Termination::Converged {
                break;
            }
        }
        if violation > 0.25 * previous_violation && penalty < 1e6 * options.penalty {
            penalty *= 10.0;
        }
        previous_violation = violation;
    }
    problem.set_augmented_lagrangian(&[], 0.0);
    // Report f itself, not the augmented value (huge when the constraints cannot be met).
    if loss.is_finite() {
        loss = problem.loss(&x)?;
    }
    Ok(Solution {
        x,
        termination,
        iterations,
        loss,
        optimality: violation,
        history,
    })
}
