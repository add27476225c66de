//! Matrix-free projected L-BFGS for box bounds l ≤ x ≤ u, for large vectors (the state
//! trajectory of a moving-horizon estimator: hundreds to thousands of entries), in O(m n) memory
//! and work per iteration:
//!
//! 1. the binding set B = {i : x_i at l_i with g_i > 0, or at u_i with g_i < 0} is held fixed;
//! 2. the direction is the two-loop L-BFGS product d = −H g on the free coordinates (those of B
//!    zeroed before and after), H₀ = γ I with γ = sᵀy / yᵀy of the newest pair; it falls back to
//!    −g on the free coordinates if it is not a descent direction;
//! 3. the shared Armijo rule searches the projection arc P(x + α d), so iterates stay feasible and
//!    the loss decreases strictly;
//! 4. the pair (s, y) is kept only with clearly positive curvature sᵀy (H stays positive
//!    definite).
//!
//! It stops when the projected gradient ‖P(x − g) − x‖∞ is below the tolerance, or when no trial
//! decreases f while the predicted decrease gᵀd is below the rounding of f (the float floor).

use std::collections::VecDeque;

use crate::error::Result;
use crate::optim::dense::{all_finite, dot, norm_inf};
use crate::optim::line_search::{armijo, Armijo, LineSearch, SearchPath};
use crate::optim::problem::{BoxBounds, Deadline, Problem, Projection, Solution, Termination};

#[derive(Debug, Clone, PartialEq)]
pub struct LbfgsbOptions {
    /// Curvature pairs kept (m).
    pub memory: usize,
    pub max_iterations: usize,
    /// Stop when ‖P(x − ∇f) − x‖∞ ≤ this.
    pub gradient_tolerance: f64,
    pub armijo: Armijo,
    pub deadline: Deadline,
}

impl Default for LbfgsbOptions {
    fn default() -> Self {
        LbfgsbOptions {
            memory: 10,
            max_iterations: 500,
            gradient_tolerance: 1e-8,
            armijo: Armijo {
                c: 1e-4,
                shrink: 0.5,
                max_backtracks: 30,
            },
            deadline: Deadline::none(),
        }
    }
}

/// ‖P(x − g) − x‖∞, the first-order optimality measure of a box-constrained problem.
pub fn projected_gradient_norm(bounds: &BoxBounds, x: &[f64], g: &[f64]) -> f64 {
    (0..x.len()).fold(0.0, |m: f64, i| {
        let moved = (x[i] - g[i]).clamp(bounds.lower[i], bounds.upper[i]) - x[i];
        m.max(moved.abs())
    })
}

/// Runs from P(start).
pub fn lbfgsb(
    problem: &mut dyn Problem,
    bounds: &mut BoxBounds,
    start: &[f64],
    options: &LbfgsbOptions,
) -> Result<Solution> {
    let n = start.len();
    let mut x = vec![0.0; n];
    bounds.project(start, &mut x);
    let mut g = vec![0.0; n];
    let mut loss = problem.loss_and_gradient(&x, &mut g)?;
    let mut history = vec![loss];
    let mut termination = Termination::MaxIterations;
    if !loss.is_finite() || !all_finite(&g) {
        termination = Termination::NonFinite;
    }
    let mut pairs: VecDeque<(Vec<f64>, Vec<f64>, f64)> = VecDeque::new();
    let mut iterations = 1;
    let mut optimality = projected_gradient_norm(bounds, &x, &g);
    let mut d = vec![0.0; n];
    let mut g_new = vec![0.0; n];
    while termination == Termination::MaxIterations {
        if optimality <= options.gradient_tolerance {
            termination = Termination::Converged;
            break;
        }
        if iterations >= options.max_iterations {
            break;
        }
        if options.deadline.expired() {
            termination = Termination::TimeLimit;
            break;
        }
        iterations += 1;
        let free: Vec<bool> = (0..n)
            .map(|i| {
                let at_lower = x[i] <= bounds.lower[i] && g[i] > 0.0;
                let at_upper = x[i] >= bounds.upper[i] && g[i] < 0.0;
                !(at_lower || at_upper)
            })
            .collect();
        two_loop(&pairs, &g, &free, &mut d);
        let slope = dot(&g, &d);
        if slope.is_nan() || slope >= 0.0 {
            let scale = 1.0 / norm_inf(&g).max(1.0);
            for i in 0..n {
                d[i] = if free[i] { -scale * g[i] } else { 0.0 };
            }
        }
        let path = SearchPath::ProjectedArc {
            direction: &d,
            gradient: &g,
            projection: &mut *bounds,
        };
        let point = match armijo(problem, &x, loss, path, options.armijo, options.deadline)? {
            LineSearch::Accepted { point, .. } => point,
            LineSearch::Failed => {
                // No trial decreased f: converged if the decrease the direction promises is below
                // the rounding of f itself (the float floor of a minimum), stalled otherwise.
                let floor = 64.0 * f64::EPSILON * (1.0 + loss.abs());
                termination = if dot(&g, &d).abs() <= floor {
                    Termination::Converged
                } else {
                    Termination::Stalled
                };
                break;
            }
            LineSearch::TimeLimit => {
                termination = Termination::TimeLimit;
                break;
            }
        };
        let new_loss = problem.loss_and_gradient(&point, &mut g_new)?;
        history.push(new_loss);
        if !new_loss.is_finite() || !all_finite(&g_new) {
            // Keep the last finite iterate (x, loss).
            termination = Termination::NonFinite;
            break;
        }
        let s: Vec<f64> = point.iter().zip(&x).map(|(a, b)| a - b).collect();
        let y: Vec<f64> = g_new.iter().zip(&g).map(|(a, b)| a - b).collect();
        let sy = dot(&s, &y);
        if sy > 1e-12 * dot(&s, &s).sqrt() * dot(&y, &y).sqrt() {
            if pairs.len() == options.memory.max(1) {
                pairs.pop_front();
            }
            pairs.push_back((s, y, 1.0 / sy));
        }
        x = point;
        std::mem::swap(&mut g, &mut g_new);
        loss = new_loss;
        optimality = projected_gradient_norm(bounds, &x, &g);
    }
    Ok(Solution {
        x,
        termination,
        iterations,
        loss,
        optimality,
        history,
    })
}

/// d = −H g on the free coordinates by the two-loop recursion (Nocedal & Wright, Alg. 7.4).
fn two_loop(pairs: &VecDeque<(Vec<f64>, Vec<f64>, f64)>, g: &[f64], free: &[bool], d: &mut [f64]) {
    let n = g.len();
    let mut q: Vec<f64> = (0..n).map(|i| if free[i] { g[i] } else { 0.0 }).collect();
    let mut alphas = vec![0.0; pairs.len()];
    for (k, (s, y, rho)) in pairs.iter().enumerate().rev() {
        let a = rho * dot(s, &q);
        alphas[k] = a;
        for i in 0..n {
            q[i] -= a * y[i];
        }
    }
    let gamma = match pairs.back() {
        Some((_, y, rho)) => 1.0 / (rho * dot(y, y)),
        // No curvature yet: a first step of unit length in the largest coordinate.
        None => 1.0 / norm_inf(g).max(f64::MIN_POSITIVE),
    };
    for v in q.iter_mut() {
        *v *= gamma;
    }
    for (k, (s, y, rho)) in pairs.iter().enumerate() {
        let b = rho * dot(y, &q);
        for i in 0..n {
            q[i] += (alphas[k] - b) * s[i];
        }
    }
    for i in 0..n {
        d[i] = if free[i] { -q[i] } else { 0.0 };
    }
}
