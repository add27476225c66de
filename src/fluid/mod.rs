//! The swimmer plant (paper §V, SPEC §4). Placeholder until the fluid module lands.

use serde_json::Value;

use crate::core::plant::Plant;
use crate::error::{Error, Result};

pub const SWIMMER_CONFIG: &str = "{\"kind\": \"swimmer\"}";
pub const SWIMMER_SMALL_CONFIG: &str = "{\"kind\": \"swimmer\"}";

pub fn plant_from_config(_config: &Value) -> Result<Box<dyn Plant>> {
    Err(Error::Unsupported(
        "the swimmer plant is not built yet".into(),
    ))
}
