//! The swimmer plant (paper §V, SPEC §4): 2-D incompressible Navier–Stokes on a periodic MAC grid
//! with an elliptical foil enforced by immersed-boundary direct forcing, in the discretisation of
//! jax_ib (`docs/REFERENCE_SCHEME.md`). Each operator lives in its own module
//! with its hand-derived adjoint beside it; [`step`] composes them into one solver step and its
//! adjoint; [`plant`] turns thousands of solver steps into one control step of the `Plant` trait.
//!
//! - [`grid`]: MAC grid, periodic difference operators;
//! - [`advection`]: upwind / van Leer / central flux-form advection;
//! - [`rheology`]: Newtonian and Carreau–Yasuda stress divergence;
//! - [`pressure`]: FFT projection;
//! - [`immersed`]: truncated Gaussian kernel, interpolation, spreading, marker forces;
//! - [`body`]: the ellipse's markers and rigid kinematics;
//! - [`gait`]: Fourier heave and pitch;
//! - [`probes`]: point sensors of velocity and pressure (bilinear on the MAC grid, read at the end
//!   of a control step or as window means) and their adjoint;
//! - [`step`]: one solver step and its adjoint;
//! - [`batch`]: independent control steps (an estimator's records) side by side on the pool;
//! - [`real`]: the scalar type (f64, or a dual number for forward mode).

// Parallel arrays indexed by cell or marker are clearer with an index than zipped iterators.
#![allow(clippy::needless_range_loop)]

pub mod advection;
pub mod batch;
pub mod body;
pub mod config;
pub mod gait;
pub mod grid;
pub mod immersed;
pub mod plant;
pub mod pressure;
pub mod prior;
pub mod probes;
pub mod real;
pub mod rheology;
pub mod rollout;
pub mod step;

use serde_json::Value;

use crate::core::plant::Plant;
use crate::error::Result;

pub use plant::SwimmerPlant;

/// The paper's 256² case (SPEC §4).
pub const SWIMMER_CONFIG: &str = include_str!("../../data/swimmer/swimmer.json");
/// A coarse variant whose control step runs in about a second, for tests and CI.
pub const SWIMMER_SMALL_CONFIG: &str = include_str!("../../data/swimmer/swimmer_small.json");

/// The plant of a `"kind": "swimmer"` config.
pub fn plant_from_config(config: &Value) -> Result<Box<dyn Plant>> {
    Ok(Box::new(SwimmerPlant::from_config(config)?))
}
