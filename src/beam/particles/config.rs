//! The config keys that make a beamline's beam a particle beam (docs/config.md):
//!
//!     "beam": {"kind": "particles", "count": N, "seed": S, "tracking": "cheetah",
//!              "tracking_elements": {"S1": "linear"}, "num_steps": 1,
//!              "total_charge_c": 1e-9, …the moment keys…}
//!
//! The moment keys (σ's, means, correlations) still define the incoming Gaussian; `kind`
//! `"moments"` (the default) keeps the moment beam, on which none of the other keys here exist.
//!
//! Space charge is an element of the line, as Cheetah's `SpaceChargeKick` sits in a `Segment`:
//! `{"type": "space_charge_kick", "name": "SC1", "effect_length": 0.5, "grid_shape": [32, 32, 32],
//! "grid_extent_x": 3, "grid_extent_y": 3, "grid_extent_tau": 3}` (Cheetah's feature names, so
//! an imported Cheetah lattice maps onto it key for key). The lattice reads it with
//! [`space_charge_kick_from_config`] into an identity read-out point plus a kick at that point's
//! exit ([`ParticleBeamConfig::space_charge`]); on a moment beam it stays a config error.

use serde_json::Value;

use super::drift_kick_drift::check_drift_kick_drift;
use super::second_order::supports_second_order;
use super::space_charge::SpaceChargeKick;
use super::tracker::{ParticleTracker, TrackingMethod};
use crate::beam::element::Element;
use crate::beam::lattice::Lattice;
use crate::core::config::ConfigObject;
use crate::error::{Error, Result};

/// A tracking method as a config names it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MethodName {
    /// Cheetah 0.8.4's default per element: a sextupole at second order, the rest linear.
    Cheetah,
    Linear,
    SecondOrder,
    DriftKickDrift,
}

impl MethodName {
    const NAMES: [(&'static str, MethodName); 4] = [
        ("cheetah", MethodName::Cheetah),
        ("linear", MethodName::Linear),
        ("second_order", MethodName::SecondOrder),
        ("drift_kick_drift", MethodName::DriftKickDrift),
    ];

    fn parse(at: &str, v: &Value) -> Result<MethodName> {
        let text = v.as_str().unwrap_or("");
        MethodName::NAMES
            .iter()
            .find(|(n, _)| *n == text)
            .map(|(_, m)| *m)
            .ok_or_else(|| {
                Error::Config(format!(
                    "{at}: expected one of \"cheetah\", \"linear\", \"second_order\", \"drift_kick_drift\", got {v}"
                ))
            })
    }

    /// The method for `element`; `None` when the element has no such method.
    fn method(self, element: &Element, num_steps: usize) -> Option<TrackingMethod> {
        match self {
            MethodName::Cheetah => Some(TrackingMethod::default_for(element)),
            MethodName::Linear => element
                .moment_beam_refusal()
                .is_none()
                .then_some(TrackingMethod::Linear),
            MethodName::SecondOrder => {
                supports_second_order(element).then_some(TrackingMethod::SecondOrder)
            }
            MethodName::DriftKickDrift => check_drift_kick_drift(element)
                .ok()
                .map(|_| TrackingMethod::DriftKickDrift { num_steps }),
        }
    }
}

/// The particle beam of a beamline config.
#[derive(Debug, Clone, PartialEq)]
pub struct ParticleBeamConfig {
    /// N macro-particles (≥ 2).
    pub count: usize,
    /// Seed of the fixed standard normal samples z.
    pub seed: u64,
    /// The method of every element that has it; the others keep Cheetah's default.
    pub tracking: MethodName,
    /// Per-element methods (config order), each one the element must have.
    pub tracking_elements: Vec<(String, MethodName)>,
    /// Steps of a drift_kick_drift quadrupole (Cheetah's `num_steps`, default 1).
    pub num_steps: usize,
    /// `total_charge_c`: the bunch's charge Q, C, shared equally, Q/N per macro-particle (as
    /// Cheetah's `ParticleBeam.from_parameters(total_charge=Q)`); `None`, Cheetah's default of
    /// the species' charge per particle. Only space-charge kicks read charges.
    pub total_charge_c: Option<f64>,
    /// The `space_charge_kick` elements of the line: (element index, kick), in line order,
    /// filled by the lattice as it reads its elements.
    pub space_charge: Vec<(usize, SpaceChargeKick)>,
}

/// The most cells a space-charge grid may have (128³: the padded (2n)³ complex FFT buffers are
/// then ≈ 270 MB each). A config sizes buffers with it, so an absurd grid is a config error
/// rather than an allocation that aborts the process.
pub const MAX_SPACE_CHARGE_CELLS: usize = 128 * 128 * 128;

/// A `space_charge_kick` element's keys (its `name` and `type` taken by the caller; `finish`
/// left to it): Cheetah 0.8.4's `SpaceChargeKick` features and defaults — `effect_length` [m]
/// (required, ≥ 0), `grid_shape` (default [32, 32, 32], each ≥ 3, at most
/// [`MAX_SPACE_CHARGE_CELLS`] cells), `grid_extent_x`, `grid_extent_y`, `grid_extent_tau`
/// (half-widths in beam sizes, default 3, > 0).
pub fn space_charge_kick_from_config(obj: &mut ConfigObject) -> Result<SpaceChargeKick> {
    let effect_length_m = obj.required_f64("effect_length")?;
    if effect_length_m < 0.0 {
        return Err(obj.error(
            "effect_length",
            format!("must be ≥ 0, got {effect_length_m}"),
        ));
    }
    let grid_shape = match obj.value("grid_shape") {
        None => [32, 32, 32],
        Some(v) => {
            let cells: Option<Vec<usize>> = v
                .as_array()
                .map(|a| a.iter().map(|n| n.as_u64().map(|n| n as usize)).collect())
                .unwrap_or(None);
            match cells.as_deref() {
                Some(&[nx, ny, nz]) => [nx, ny, nz],
                _ => {
                    return Err(obj.error(
                        "grid_shape",
                        format!("expected three cell counts [nx, ny, nz], got {v}"),
                    ))
                }
            }
        }
    };
    if grid_shape.iter().any(|&n| n < 3) {
        return Err(obj.error(
            "grid_shape",
            format!("{grid_shape:?}: at least 3 cells per axis (central differences)"),
        ));
    }
    let cells = grid_shape
        .iter()
        .try_fold(1usize, |acc, &n| acc.checked_mul(n))
        .unwrap_or(usize::MAX);
    if cells > MAX_SPACE_CHARGE_CELLS {
        return Err(obj.error(
            "grid_shape",
            format!(
                "{grid_shape:?} is {cells} cells, more than the {MAX_SPACE_CHARGE_CELLS} (128³) a grid may have"
            ),
        ));
    }
    let mut grid_extent_sigmas = [0.0; 3];
    for (slot, key) in
        grid_extent_sigmas
            .iter_mut()
            .zip(["grid_extent_x", "grid_extent_y", "grid_extent_tau"])
    {
        *slot = obj.f64_or(key, 3.0)?;
        if *slot <= 0.0 {
            return Err(obj.error(key, format!("must be > 0 (beam sizes), got {slot}")));
        }
    }
    Ok(SpaceChargeKick {
        effect_length_m,
        grid_shape,
        grid_extent_sigmas,
    })
}

impl ParticleBeamConfig {
    /// Reads `kind` and, for `"particles"`, the keys above from the beam object; `None` for the
    /// moment beam.
    pub fn from_beam_config(obj: &mut ConfigObject) -> Result<Option<ParticleBeamConfig>> {
        match obj.str("kind")?.unwrap_or("moments") {
            "moments" => return Ok(None),
            "particles" => {}
            other => {
                return Err(obj.error(
                    "kind",
                    format!("expected \"moments\" or \"particles\", got \"{other}\""),
                ))
            }
        }
        let count = obj
            .usize("count")?
            .ok_or_else(|| obj.error("count", "required key is missing"))?;
        if count < 2 {
            return Err(obj.error(
                "count",
                format!("a particle beam needs at least 2 particles, got {count}"),
            ));
        }
        let seed = obj.usize_or("seed", 0)? as u64;
        let tracking = match obj.value("tracking") {
            None => MethodName::Cheetah,
            Some(v) => MethodName::parse(&obj.key_path("tracking"), v)?,
        };
        let mut tracking_elements = vec![];
        if let Some(v) = obj.value("tracking_elements") {
            let map = v.as_object().ok_or_else(|| {
                obj.error(
                    "tracking_elements",
                    format!("expected an object {{\"ELEMENT\": \"method\"}}, got {v}"),
                )
            })?;
            for (name, m) in map {
                let at = format!("{}.{name}", obj.key_path("tracking_elements"));
                tracking_elements.push((name.clone(), MethodName::parse(&at, m)?));
            }
        }
        let num_steps = obj.usize_or("num_steps", 1)?;
        if num_steps == 0 {
            return Err(obj.error("num_steps", "must be ≥ 1"));
        }
        let total_charge_c = obj.f64("total_charge_c")?;
        Ok(Some(ParticleBeamConfig {
            count,
            seed,
            tracking,
            tracking_elements,
            num_steps,
            total_charge_c,
            space_charge: vec![],
        }))
    }

    /// The tracker these settings describe on `lattice` (config errors name the element).
    pub fn tracker(&self, lattice: &Lattice) -> Result<ParticleTracker> {
        let mut tracker = ParticleTracker::new(lattice);
        tracker.space_charge = self.space_charge.clone();
        for (method, e) in tracker.methods.iter_mut().zip(&lattice.elements) {
            *method = self
                .tracking
                .method(&e.element, self.num_steps)
                .unwrap_or_else(|| TrackingMethod::default_for(&e.element));
        }
        for (name, m) in &self.tracking_elements {
            let at = format!("beam.tracking_elements.{name}");
            let index = lattice
                .element_index(name)
                .ok_or_else(|| Error::Config(format!("{at}: no element named \"{name}\"")))?;
            let element = &lattice.elements[index].element;
            tracker.methods[index] = m.method(element, self.num_steps).ok_or_else(|| {
                let why = match m {
                    MethodName::DriftKickDrift => check_drift_kick_drift(element)
                        .err()
                        .unwrap_or_default(),
                    MethodName::Linear => format!(
                        "a {} has no linear tracking ({})",
                        element.type_name(),
                        element.moment_beam_refusal().unwrap_or_default()
                    ),
                    _ => format!(
                        "a {} has no second-order map (Cheetah 0.8.4 has one for drift, quadrupole, sextupole and dipole)",
                        element.type_name()
                    ),
                };
                Error::Config(format!("{at}: {why}"))
            })?;
        }
        Ok(tracker)
    }
}
