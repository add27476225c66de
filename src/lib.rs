//! diffmpc: model predictive control and online system identification when the model is a
//! differentiable physics simulator (see ARCHITECTURE.md for the map).
//!
//! - [`core`]: the plant contract, rollouts and their checkpointed reverse sweeps (no physics).
//! - [`optim`]: the solver layer on plain vectors, behind one problem interface: projected Adam
//!   and gradient descent, Adam with backtracking, projected quasi-Newton (SQP with BFGS),
//!   projected L-BFGS, the augmented Lagrangian, Levenberg–Marquardt, one Armijo line search,
//!   deadlines.
//! - [`control`]: the paper's problems formulated for `optim`: objectives, MPC, parameter
//!   estimation and the closed-loop driver.
//! - [`linear`], [`beam`], [`fluid`]: plants.
//! - [`plants`]: building a plant from its JSON config or an embedded default.
//! - [`user_plant`]: a plant whose step and VJP are the user's C callbacks.
//! - `ffi`: the C ABI.

// Numerical kernels index several arrays with one loop variable, as the formulas they implement do.
#![allow(clippy::needless_range_loop)]

pub mod beam;
pub mod control;
pub mod core;
pub mod error;
pub mod ffi;
pub mod fluid;
pub mod linear;
pub mod optim;
pub mod plants;
pub mod user_plant;

pub use crate::core::plant::{Dims, Plant};
pub use crate::error::{Error, Result};
