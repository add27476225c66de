//! The beamline plant (paper §VI, SPEC §3): linear optics on beam moments exactly as Cheetah 0.8.4
//! does it (`docs/CONVENTIONS.md`), with exact derivatives with respect to every element and
//! beam key.
//!
//! Phase space is 7-D affine (x, px, y, py, τ, p, 1), p = ΔE/(P0 c); an element with map R sends
//! mu → R mu and cov → R cov Rᵀ. Code map:
//!
//! - [`species`]: particle species and relativistic factors;
//! - one file per element type, each with its map and the map's derivative with respect to every
//!   key: [`drift`], [`quadrupole`], [`dipole`] (sector bend and rbend, edges and fringe),
//!   [`corrector`], [`combined_corrector`], [`solenoid`], [`sextupole`], [`undulator`],
//!   [`custom_map`] (a user's 7×7), [`aperture`] (identity on moments), [`cavity`] (energy
//!   gain; its coefficients over a [`jet`]), [`deflecting_cavity`] (Cheetah's transverse
//!   deflecting cavity: particle beams only), [`marker`]
//!   (marker/screen/bpm), sharing
//!   [`body`] (Cheetah's `base_rmatrix`) and [`transform`] (tilt, misalignment);
//! - [`optics`]: the keys and the map/derivative/VJP contract every element type meets;
//! - [`element`]: the element enum dispatching to them;
//! - [`moments`]: the incoming beam (mu, cov) and its derivative;
//! - [`import`]: Cheetah's lattice JSON and an Elegant `.lte` subset as element lists;
//! - [`lattice`]: the config, paths, and the plain 7×7 reference propagation;
//! - [`tracking`]: full 7-D moments with the reference energy carried (lines with a cavity);
//! - [`engine`], [`plant`]: the fast static plant (precomputed fixed stages, decoupled planes)
//!   and its exact VJP/JVP; `records`: per-record linearisations (outputs as a fixed function of
//!   the incoming beam while the element keys stay put); `second_order`: the plant's
//!   `step_jvp_vjp`, forward-over-reverse through the moments; `batch`: an estimation window's
//!   records as one such function, evaluated and differentiated for all records at once.

pub mod aperture;
mod batch;
pub mod body;
pub mod cavity;
pub mod combined_corrector;
pub mod corrector;
pub mod custom_map;
pub mod deflecting_cavity;
pub mod dipole;
pub mod drift;
pub mod element;
pub mod engine;
pub mod import;
pub mod jet;
pub mod lattice;
pub mod marker;
pub mod moments;
pub mod optics;
pub mod particles;
pub mod plant;
pub mod quadrupole;
mod records;
mod second_order;
pub mod sextupole;
pub mod solenoid;
pub mod species;
pub mod tracking;
pub mod transform;
pub mod undulator;

use serde_json::Value;

use crate::core::plant::Plant;
use crate::error::Result;

pub use lattice::Lattice;
pub use plant::BeamlinePlant;

/// A 7×7 affine map (or a 7×7 moment matrix).
pub type Map7 = nalgebra::SMatrix<f64, 7, 7>;
/// A 7-vector (the beam mean, mu[6] = 1).
pub type Vec7 = nalgebra::SVector<f64, 7>;

/// The embedded `"ipf"` lattice (`data/ipf/plant.json`, the one copy; no file is read at run time).
pub const IPF_CONFIG: &str = include_str!("../../data/ipf/plant.json");

/// The plant of a `"kind": "beamline"` config.
/// `beam.kind` picks the moment plant (the default) or the particle plant.
pub fn plant_from_config(config: &Value) -> Result<Box<dyn Plant>> {
    let lattice = Lattice::from_config(config)?;
    if lattice.particle_beam.is_some() {
        return Ok(Box::new(particles::plant::ParticlePlant::new(lattice)?));
    }
    Ok(Box::new(BeamlinePlant::new(lattice)?))
}
