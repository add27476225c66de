//! The beamline plant (paper §VI, SPEC §3). Placeholder until the beam module lands.

use serde_json::Value;

use crate::core::plant::Plant;
use crate::error::{Error, Result};

/// The embedded `"ipf"` lattice (a copy of the shared IPF plant, so no file is read at run time).
pub const IPF_CONFIG: &str = include_str!("../../data/ipf/plant.json");

pub fn plant_from_config(_config: &Value) -> Result<Box<dyn Plant>> {
    Err(Error::Unsupported(
        "the beamline plant is not built yet".into(),
    ))
}
