//! The one Armijo backtracking line search of the solvers: α = 1, β, β², … until
//!
//!     f(x(α)) ≤ f(x) + c · D(α),
//!
//! along either a segment x(α) = x + α d with D(α) = α gᵀd (any feasible direction of a convex
//! set stays feasible on the segment), or the projection arc x(α) = P(x + α d) with
//! D(α) = min(gᵀ(x(α) − x), 0), which must also decrease f strictly (Bertsekas' projected Armijo
//! rule; the arc is feasible by construction).

use crate::error::Result;
use crate::optim::dense::dot;
use crate::optim::problem::{trial_loss, Deadline, Problem, Projection};

/// Armijo's constants.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Armijo {
    /// c in f(x(α)) ≤ f(x) + c D(α), in (0, 1).
    pub c: f64,
    /// β, the step shrink factor, in (0, 1).
    pub shrink: f64,
    /// Trials after the first (α = 1).
    pub max_backtracks: usize,
}

/// The path searched.
pub enum SearchPath<'a> {
    /// x + α d, with slope gᵀd < 0.
    Segment { direction: &'a [f64], slope: f64 },
    /// P(x + α d), with the gradient g at x.
    ProjectedArc {
        direction: &'a [f64],
        gradient: &'a [f64],
        projection: &'a mut dyn Projection,
    },
}

/// How a line search ended.
#[derive(Debug, Clone, PartialEq)]
pub enum LineSearch {
    /// x(α) met the test; `moved` is ‖x(α) − x‖∞.
    Accepted {
        point: Vec<f64>,
        loss: f64,
        moved: f64,
    },
    /// No trial met the test.
    Failed,
    /// The deadline passed before a trial was accepted.
    TimeLimit,
}

/// Backtracks from α = 1 along `path` from x with f(x) = `loss`. The deadline is checked before
/// every trial evaluation.
pub fn armijo(
    problem: &mut dyn Problem,
    x: &[f64],
    loss: f64,
    mut path: SearchPath,
    armijo: Armijo,
    deadline: Deadline,
) -> Result<LineSearch> {
    let n = x.len();
    let mut alpha = 1.0;
    let mut z = vec![0.0; n];
    for _ in 0..=armijo.max_backtracks {
        if deadline.expired() {
            return Ok(LineSearch::TimeLimit);
        }
        match &mut path {
            SearchPath::Segment { direction, slope } => {
                let trial: Vec<f64> = x
                    .iter()
                    .zip(direction.iter())
                    .map(|(xi, di)| xi + alpha * di)
                    .collect();
                let trial_loss = trial_loss(problem, &trial)?;
                if trial_loss <= loss + armijo.c * alpha * *slope {
                    let moved = trial
                        .iter()
                        .zip(x)
                        .fold(0.0, |m: f64, (a, b)| m.max((a - b).abs()));
                    return Ok(LineSearch::Accepted {
                        point: trial,
                        loss: trial_loss,
                        moved,
                    });
                }
            }
            SearchPath::ProjectedArc {
                direction,
                gradient,
                projection,
            } => {
                for i in 0..n {
                    z[i] = x[i] + alpha * direction[i];
                }
                let mut trial = vec![0.0; n];
                projection.project(&z, &mut trial);
                let moved: Vec<f64> = trial.iter().zip(x).map(|(a, b)| a - b).collect();
                let decrease = dot(gradient, &moved).min(0.0);
                let trial_loss = trial_loss(problem, &trial)?;
                if trial_loss <= loss + armijo.c * decrease && trial_loss < loss {
                    return Ok(LineSearch::Accepted {
                        point: trial,
                        loss: trial_loss,
                        moved: crate::optim::dense::norm_inf(&moved),
                    });
                }
            }
        }
        alpha *= armijo.shrink;
    }
    Ok(LineSearch::Failed)
}
