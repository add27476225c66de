//! Optimisation on plain vectors, behind one small interface ([`problem::Problem`]: the loss, the
//! loss with its gradient; [`problem::Projection`]: the feasible set) with one result type
//! ([`problem::Solution`]) and one deadline. Knows nothing about plants; `control` formulates the
//! paper's problems and calls these.
//!
//! - [`first_order`]: projected Adam and projected gradient descent (the paper's solvers);
//! - [`backtracking`]: Adam with Armijo backtracking on the projection arc;
//! - [`sqp`]: projected quasi-Newton (BFGS model, active-set QP subproblems over a polytope);
//! - [`lbfgsb`]: matrix-free projected L-BFGS for box bounds (large vectors, e.g. state
//!   trajectories);
//! - [`augmented_lagrangian`]: the outer loop for inequality constraints around any of them;
//! - [`levenberg_marquardt`]: box-projected LM on stacked residuals;
//! - [`line_search`]: the one Armijo rule they share;
//! - [`qp`]: the dense convex QP (primal active set, from a feasible point); [`qp_dual`]: the
//!   same QP by the dual method, from no feasible point (phase 1 and projection in one);
//!   [`projection`]: MPC plan bounds and their VJP; [`adam`]: Adam's
//!   moments.

pub mod adam;
pub mod augmented_lagrangian;
pub mod backtracking;
pub mod dense;
pub mod first_order;
pub mod lbfgsb;
pub mod levenberg_marquardt;
pub mod line_search;
pub mod problem;
pub mod projection;
pub mod qp;
pub mod qp_dual;
pub mod sqp;
