//! Building a plant from its JSON config (`"kind"` picks the module) or from an embedded default
//! (the paper's plants, SPEC §2 `dmpc_plant_create_default`).

use serde_json::Value;

use crate::core::config::parse_json;
use crate::core::plant::Plant;
use crate::error::{Error, Result};
use crate::linear::LinearPlant;

/// The names `default_plant` accepts.
pub const DEFAULT_NAMES: [&str; 3] = ["ipf", "swimmer", "swimmer-small"];

/// A plant from a JSON config text.
pub fn plant_from_json(text: &str) -> Result<Box<dyn Plant>> {
    plant_from_value(&parse_json(text)?)
}

/// A plant from a parsed JSON config.
pub fn plant_from_value(config: &Value) -> Result<Box<dyn Plant>> {
    let kind = config
        .get("kind")
        .ok_or_else(|| Error::Config("kind: required key is missing".into()))?;
    match kind.as_str() {
        Some("linear") => Ok(Box::new(LinearPlant::from_config(config)?)),
        Some("beamline") => crate::beam::plant_from_config(config),
        Some("swimmer") => crate::fluid::plant_from_config(config),
        Some(other) => Err(Error::Config(format!(
            "kind: unknown plant kind \"{other}\" (known: linear, beamline, swimmer)"
        ))),
        None => Err(Error::Config(format!(
            "kind: expected a string, got {kind}"
        ))),
    }
}

/// The embedded config of a default plant.
pub fn default_config(name: &str) -> Result<&'static str> {
    match name {
        "ipf" => Ok(crate::beam::IPF_CONFIG),
        "swimmer" => Ok(crate::fluid::SWIMMER_CONFIG),
        "swimmer-small" => Ok(crate::fluid::SWIMMER_SMALL_CONFIG),
        other => Err(Error::InvalidArgument(format!(
            "unknown default plant \"{other}\" (known: {})",
            DEFAULT_NAMES.join(", ")
        ))),
    }
}

/// One of the paper's embedded plants.
pub fn default_plant(name: &str) -> Result<Box<dyn Plant>> {
    plant_from_json(default_config(name)?)
}
