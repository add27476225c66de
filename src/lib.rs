//! diffmpc: model predictive control and online system identification when the model is a
//! differentiable physics simulator (see ARCHITECTURE.md for the map).
//!
//! - [`core`]: the plant contract, rollouts and their checkpointed reverse sweeps (no physics).
//! - [`optim`]: Adam, projections, quasi-Newton and least-squares solvers on plain vectors.
//! - [`control`]: objectives, MPC, parameter estimation and the closed-loop driver (the paper's problems).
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
