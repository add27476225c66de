//! The swimmer plant (paper §V, SPEC §4): 2-D incompressible Navier–Stokes on a periodic MAC grid
//! with an elliptical foil enforced by immersed-boundary direct forcing, in the discretisation of
//! jax_ib (`../shared/data/swimmer/REFERENCE_SCHEME.md`). Each operator lives in its own module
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
//! - [`step`]: one solver step and its adjoint;
//! - [`real`]: the scalar type (f64, or a dual number for forward mode).

pub mod advection;
pub mod body;
pub mod gait;
pub mod grid;
pub mod immersed;
pub mod pressure;
pub mod real;
pub mod rheology;
pub mod rollout;
pub mod step;

use serde_json::Value;

use crate::core::plant::Plant;
use crate::error::{Error, Result};

pub const SWIMMER_CONFIG: &str = "{\"kind\": \"swimmer\"}";
pub const SWIMMER_SMALL_CONFIG: &str = "{\"kind\": \"swimmer\"}";

pub fn plant_from_config(_config: &Value) -> Result<Box<dyn Plant>> {
    Err(Error::Unsupported("the swimmer plant is not built yet".into()))
}
