//! The one interface every solver of this module works on, its stopping reasons, its result and
//! its deadline. A solver sees a problem only as a loss over a plain vector (with its gradient)
//! and, for the constrained ones, a projection onto the feasible set.

use std::time::{Duration, Instant};

use crate::error::{Error, Result};

/// A smooth loss over plain vectors (a plan, a parameter vector, a state trajectory).
pub trait Problem {
    /// f(x). An [`Error::Numerical`] (a simulator blow-up at a wild trial point) is taken by the
    /// line searches as f = +∞; every other error ends the solve.
    fn loss(&mut self, x: &[f64]) -> Result<f64>;

    /// f(x) and ∇f(x) (written into `gradient`, which has x's length).
    fn loss_and_gradient(&mut self, x: &[f64], gradient: &mut [f64]) -> Result<f64>;
}

/// A feasible set with a projection P onto it, and the VJP of P for solvers that minimise f(P(z))
/// over a free z (the paper's projected Adam).
pub trait Projection {
    /// x = P(z); remembers what [`Projection::project_vjp`] needs.
    fn project(&mut self, z: &[f64], x: &mut [f64]);

    /// z̄ = (∂P/∂z)ᵀ x̄ at the last projected point.
    fn project_vjp(&self, x_bar: &[f64], z_bar: &mut [f64]);
}

/// The box l ≤ x ≤ u (±∞ = no bound): the clamp, whose VJP passes a cotangent through where the
/// clamp was inactive and stops it where it held.
#[derive(Debug, Clone, PartialEq)]
pub struct BoxBounds {
    pub lower: Vec<f64>,
    pub upper: Vec<f64>,
    clamped: Vec<bool>,
}

impl BoxBounds {
    pub fn new(lower: Vec<f64>, upper: Vec<f64>) -> Self {
        let clamped = vec![false; lower.len()];
        BoxBounds {
            lower,
            upper,
            clamped,
        }
    }

    pub fn unbounded(n: usize) -> Self {
        BoxBounds::new(vec![f64::NEG_INFINITY; n], vec![f64::INFINITY; n])
    }
}

impl Projection for BoxBounds {
    fn project(&mut self, z: &[f64], x: &mut [f64]) {
        for i in 0..z.len() {
            x[i] = z[i].clamp(self.lower[i], self.upper[i]);
            self.clamped[i] = x[i] != z[i];
        }
    }

    fn project_vjp(&self, x_bar: &[f64], z_bar: &mut [f64]) {
        for i in 0..x_bar.len() {
            z_bar[i] = if self.clamped[i] { 0.0 } else { x_bar[i] };
        }
    }
}

/// Why a solve stopped (`control::SolveStatus` is the public mirror of this).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Termination {
    /// The stopping test was met.
    Converged,
    /// The iteration limit came first; the last (or, where the loss is monotone, best) iterate
    /// is returned.
    MaxIterations,
    /// The loss or a gradient became NaN/Inf, or the model refused an iterate (a numerical
    /// failure, e.g. a simulator's stability limit); the last finite iterate is returned.
    NonFinite,
    /// The line search could not decrease the loss any further.
    Stalled,
    /// The deadline passed; the best feasible iterate evaluated so far is returned.
    TimeLimit,
}

/// What a solver returns. `loss` is always f at `x` itself (the returned iterate), never at a point
/// evaluated before the last step.
#[derive(Debug, Clone, PartialEq)]
pub struct Solution {
    /// The returned iterate (feasible for the constrained solvers).
    pub x: Vec<f64>,
    pub termination: Termination,
    pub iterations: usize,
    /// f(x).
    pub loss: f64,
    /// The solver's optimality measure at x (step or projected-direction norm, or the violation
    /// for the augmented Lagrangian).
    pub optimality: f64,
    /// f at every iteration's evaluated point, in order.
    pub history: Vec<f64>,
}

/// A wall-clock limit, checked by every solver once per iteration and before every line-search
/// trial (a running evaluation is never interrupted, so a solve can overrun by one evaluation).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Deadline(Option<Instant>);

impl Deadline {
    pub fn none() -> Self {
        Deadline(None)
    }

    /// `seconds` after `start`; `None` or a limit too large to represent means none.
    pub fn after(start: Instant, seconds: Option<f64>) -> Self {
        Deadline(
            seconds
                .and_then(|s| Duration::try_from_secs_f64(s).ok())
                .and_then(|d| start.checked_add(d)),
        )
    }

    pub fn expired(&self) -> bool {
        self.0.is_some_and(|end| Instant::now() >= end)
    }
}

/// Checks a `time_limit_s` option: absent, or a positive number of seconds (+∞ = none).
pub fn validate_time_limit(what: &str, limit: Option<f64>) -> Result<()> {
    match limit {
        Some(t) if t.is_nan() || t <= 0.0 => Err(Error::InvalidArgument(format!(
            "{what}: time_limit_s must be > 0 seconds (or absent for no limit), got {t}"
        ))),
        _ => Ok(()),
    }
}

/// f(x) for a line-search trial: a numerical failure or a non-finite value counts as +∞.
pub(crate) fn trial_loss(problem: &mut dyn Problem, x: &[f64]) -> Result<f64> {
    match problem.loss(x) {
        Ok(loss) if loss.is_finite() => Ok(loss),
        Ok(_) | Err(Error::Numerical(_)) => Ok(f64::INFINITY),
        Err(e) => Err(e),
    }
}
