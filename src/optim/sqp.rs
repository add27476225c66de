//! Projected quasi-Newton: sequential quadratic programming with a BFGS model over a polytope
//! {x : a_iᵀx ≥ b_i}. Each direction solves min gᵀd + ½dᵀBd over the polytope shifted to x with the
//! active-set QP of [`crate::optim::qp`], then the shared Armijo search runs along the segment,
//! which stays feasible by convexity: feasible iterates, superlinear convergence, a KKT-based
//! stopping test (the QP direction vanishes). The model is kept as the inverse Hessian H = B⁻¹
//! (BFGS inverse update), which is what the range-space QP needs.

use faer::{ColRef, Mat};

use crate::error::Result;
use crate::optim::dense::{all_finite, dot, norm_inf};
use crate::optim::line_search::{armijo, Armijo, LineSearch, SearchPath};
use crate::optim::problem::{Deadline, Problem, Solution, Termination};
use crate::optim::qp::{solve_qp, Constraint};
use crate::optim::qp_dual::solve_qp_dual;

#[derive(Debug, Clone, PartialEq)]
pub struct QuasiNewtonOptions {
    /// The first inverse-Hessian model diag(rates): the first step is a gradient step of these
    /// sizes (replaced by Shanno–Phua scaling after the first curvature pair).
    pub rates: Vec<f64>,
    pub max_iterations: usize,
    /// Stop when ‖d‖∞ ≤ tolerance · (1 + ‖x‖∞).
    pub tolerance: f64,
    pub armijo: Armijo,
    pub deadline: Deadline,
}

/// Runs from the feasible `start` (e.g. from [`euclidean_projection`]).
pub fn quasi_newton(
    problem: &mut dyn Problem,
    constraints: &[Constraint],
    start: Vec<f64>,
    options: &QuasiNewtonOptions,
) -> Result<Solution> {
    let len = start.len();
    let mut x = start;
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
    let mut h = Mat::<f64>::from_fn(len, len, |i, j| if i == j { options.rates[i] } else { 0.0 });
    let mut first_update = true;
    let mut termination = Termination::MaxIterations;
    let mut iterations = 1;
    let mut optimality = f64::INFINITY;
    let mut shifted: Vec<Constraint> = constraints.to_vec();
    let mut working: Vec<usize> = Vec::new();
    let mut g_new = vec![0.0; len];
    while iterations <= options.max_iterations {
        // Constraints on the step d: a(x + d) ≥ b ⇔ a d ≥ b − a x.
        for (s, c) in shifted.iter_mut().zip(constraints) {
            s.rhs = (c.rhs - c.dot(&x)).min(0.0);
        }
        let mut d = vec![0.0; len];
        solve_qp(&h, &g, &shifted, &mut d, &mut working)?;
        optimality = norm_inf(&d);
        if optimality <= options.tolerance * (1.0 + norm_inf(&x)) {
            termination = Termination::Converged;
            break;
        }
        if iterations == options.max_iterations {
            break;
        }
        if options.deadline.expired() {
            termination = Termination::TimeLimit;
            break;
        }
        iterations += 1;
        let path = SearchPath::Segment {
            direction: &d,
            slope: dot(&g, &d),
        };
        let trial = match armijo(problem, &x, loss, path, options.armijo, options.deadline)? {
            LineSearch::Accepted { point, .. } => point,
            LineSearch::TimeLimit => {
                termination = Termination::TimeLimit;
                break;
            }
            LineSearch::Failed => {
                // No decrease along a tiny direction means the loss is flat to round-off there.
                termination = if optimality <= 1e-8 * (1.0 + norm_inf(&x)) {
                    Termination::Converged
                } else {
                    Termination::Stalled
                };
                break;
            }
        };
        let new_loss = problem.loss_and_gradient(&trial, &mut g_new)?;
        history.push(new_loss);
        if !new_loss.is_finite() || !all_finite(&g_new) {
            termination = Termination::NonFinite;
            break;
        }
        let s: Vec<f64> = trial.iter().zip(&x).map(|(a, b)| a - b).collect();
        let y: Vec<f64> = g_new.iter().zip(&g).map(|(a, b)| a - b).collect();
        let sy = dot(&s, &y);
        if first_update && sy > 0.0 {
            // Shanno–Phua scaling: start the curvature model at the observed scale.
            let scale = sy / dot(&y, &y);
            h = Mat::from_fn(len, len, |i, j| if i == j { scale } else { 0.0 });
            first_update = false;
        }
        bfgs_inverse_update(&mut h, &s, &y);
        x = trial;
        std::mem::swap(&mut g, &mut g_new);
        loss = new_loss;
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

/// argmin ‖x − z‖² over the polytope. From a feasible `start` (the sequential clamp, when the
/// polytope holds only box and rate limits) the primal active-set method runs as it always has;
/// from an infeasible one (general rows, which clamping does not satisfy) the dual method of
/// [`crate::optim::qp_dual`] needs no start and reports an empty polytope as an error.
pub fn euclidean_projection(
    z: &[f64],
    start: Vec<f64>,
    constraints: &[Constraint],
) -> Result<Vec<f64>> {
    let len = z.len();
    let identity = Mat::<f64>::identity(len, len);
    let linear: Vec<f64> = z.iter().map(|v| -v).collect();
    // The primal method's own acceptance test of a start.
    let scale = 1.0 + start.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    if constraints.iter().all(|c| c.slack(&start) >= -1e-9 * scale) {
        let mut x = start;
        solve_qp(&identity, &linear, constraints, &mut x, &mut Vec::new())?;
        return Ok(x);
    }
    Ok(solve_qp_dual(&identity, &linear, constraints)?.0)
}

/// The BFGS update of the inverse Hessian, H⁺ = (I − ρ s yᵀ) H (I − ρ y sᵀ) + ρ s sᵀ with
/// ρ = 1/(sᵀy), skipped when the curvature sᵀy is not clearly positive (an Armijo step on a
/// non-convex loss does not guarantee it), which keeps H positive definite.
fn bfgs_inverse_update(h: &mut Mat<f64>, s: &[f64], y: &[f64]) {
    let sy = dot(s, y);
    if sy.is_nan() || sy <= 1e-12 * dot(s, s).sqrt() * dot(y, y).sqrt() {
        return;
    }
    let rho = 1.0 / sy;
    let hy = &*h * ColRef::from_slice(y);
    let yhy: f64 = y.iter().zip(hy.iter()).map(|(a, b)| a * b).sum();
    // Expanded form: H − ρ (H y sᵀ + s yᵀ H) + (ρ² yᵀHy + ρ) s sᵀ (H symmetric).
    let ss = rho * rho * yhy + rho;
    for j in 0..s.len() {
        for i in 0..s.len() {
            h[(i, j)] += ss * s[i] * s[j] - rho * (hy[i] * s[j] + s[i] * hy[j]);
        }
    }
}
