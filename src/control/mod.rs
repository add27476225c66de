//! The paper's problems on top of the plant contract: the MPC objective (SPEC §1 terms), the
//! receding-horizon controller (eqs. 5–6), parameter estimation (eqs. 10, 17) and the decoupled
//! closed loop of §III-F. These files formulate problems (loss, gradient, feasible set) and hand
//! them to the solvers of [`crate::optim`].

use crate::optim::problem::Termination;

pub mod closed_loop;
pub mod estimation;
pub mod excitation;
pub mod identifiability;
pub mod mhe;
pub mod mpc;
pub mod objective;

/// How a solve ended (separate from whether the call failed, as in OSQP).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SolveStatus {
    /// The stopping test was met (projected-gradient norm or step below tolerance).
    Converged,
    /// The iteration limit was reached first. Not an error: the best iterate is returned.
    MaxIterations,
    /// The loss or a gradient became NaN/Inf; the last finite iterate is returned.
    NonFinite,
    /// The line search could not decrease the loss any further (at the solver's precision).
    Stalled,
    /// The solve's time limit ran out; the best feasible iterate found so far is returned.
    TimeLimit,
}

impl From<Termination> for SolveStatus {
    fn from(t: Termination) -> Self {
        match t {
            Termination::Converged => SolveStatus::Converged,
            Termination::MaxIterations => SolveStatus::MaxIterations,
            Termination::NonFinite => SolveStatus::NonFinite,
            Termination::Stalled => SolveStatus::Stalled,
            Termination::TimeLimit => SolveStatus::TimeLimit,
        }
    }
}

/// What a solve did.
#[derive(Debug, Clone, PartialEq)]
pub struct SolveInfo {
    pub status: SolveStatus,
    pub iterations: usize,
    /// Forward rollouts (loss evaluations) performed.
    pub loss_evaluations: usize,
    /// Reverse sweeps (gradients) performed.
    pub gradient_evaluations: usize,
    /// Loss of the returned iterate.
    pub final_loss: f64,
    /// Norm of the projected gradient (or step) at the returned iterate.
    pub optimality: f64,
    pub solve_time_s: f64,
    /// The largest constraint violation max(0, max g) at the returned iterate, over the MPC's
    /// constraint list (hard output bounds, linear constraints, constraint callbacks), each in
    /// its own units; 0 when the problem has none (and for the estimators).
    pub max_constraint_violation: f64,
}
