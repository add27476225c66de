//! Cheetah's `Aperture` on the moment beam: the identity. Cheetah 0.8.4 removes particles outside
//! `x_max`/`y_max` only for particle beams; a `ParameterBeam` passes unchanged (with a
//! `PhysicsWarning`). The moment plant does the same, silently but documented (docs/config.md):
//! a Gaussian moment beam has no notion of lost particles, and truncating it would be neither
//! Cheetah's result nor differentiable at the edge. The limits are kept for particle tracking,
//! where [`crate::beam::particles::aperture`] marks the particles outside as lost.

use super::optics::{key_table, Key, Optics};
use super::species::Relativistic;
use super::Map7;
use crate::core::config::ConfigObject;
use crate::error::Result;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ApertureShape {
    Rectangular,
    Elliptical,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Aperture {
    /// half-widths, m (+∞ when absent)
    pub x_max: f64,
    pub y_max: f64,
    pub shape: ApertureShape,
    /// Whether it blocks particles (Cheetah's `is_active`, default true).
    pub is_active: bool,
}

impl Aperture {
    pub fn from_config(obj: &mut ConfigObject) -> Result<Aperture> {
        let limit = |obj: &mut ConfigObject, key: &'static str| -> Result<f64> {
            let v = obj.f64_or(key, f64::INFINITY)?;
            if v < 0.0 {
                return Err(obj.error(key, format!("must be ≥ 0 m, got {v}")));
            }
            Ok(v)
        };
        let x_max = limit(obj, "x_max")?;
        let y_max = limit(obj, "y_max")?;
        let shape = match obj.str("shape")?.unwrap_or("rectangular") {
            "rectangular" => ApertureShape::Rectangular,
            "elliptical" => ApertureShape::Elliptical,
            other => {
                return Err(obj.error(
                    "shape",
                    format!("expected \"rectangular\" or \"elliptical\", got \"{other}\""),
                ))
            }
        };
        let is_active = obj.bool_or("is_active", true)?;
        Ok(Aperture {
            x_max,
            y_max,
            shape,
            is_active,
        })
    }
}

impl Optics for Aperture {
    key_table!("aperture" {});
    fn map(&self, _rel: &Relativistic) -> Map7 {
        Map7::identity()
    }
    fn map_energy_derivative(&self, _rel: &Relativistic) -> Map7 {
        // Energy-independent.
        Map7::zeros()
    }
    fn map_derivative(&self, _rel: &Relativistic, key: Key) -> Map7 {
        unreachable!("an aperture has no key {}", key.name())
    }
    fn couples_planes(&self, _variable: &[Key]) -> bool {
        false
    }
}
