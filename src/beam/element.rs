//! The element enum: one variant per element type, read from a config and dispatched to its
//! [`Optics`] (the contract lives in [`super::optics`], apart from this dispatcher).

use super::aperture::Aperture;
use super::cavity::Cavity;
use super::combined_corrector::CombinedCorrector;
use super::corrector::{Corrector, CorrectorPlane};
use super::custom_map::CustomMap;
use super::deflecting_cavity::TransverseDeflectingCavity;
use super::dipole::Dipole;
use super::drift::Drift;
use super::marker::{Marker, MarkerKind};
pub use super::optics::{Key, Optics};
use super::quadrupole::Quadrupole;
use super::sextupole::Sextupole;
use super::solenoid::Solenoid;
use super::undulator::Undulator;
use crate::core::config::ConfigObject;
use crate::error::Result;

/// One element of a lattice.
#[derive(Debug, Clone, PartialEq)]
pub enum Element {
    Drift(Drift),
    Quadrupole(Quadrupole),
    Dipole(Dipole),
    Corrector(Corrector),
    Solenoid(Solenoid),
    Sextupole(Sextupole),
    Marker(Marker),
    CombinedCorrector(CombinedCorrector),
    Undulator(Undulator),
    CustomMap(CustomMap),
    Aperture(Aperture),
    Cavity(Cavity),
    /// Particle beams only (its module doc): the moment beam refuses it.
    TransverseDeflectingCavity(TransverseDeflectingCavity),
}

/// The element types a config may name.
pub const ELEMENT_TYPES: [&str; 17] = [
    "drift",
    "quadrupole",
    "dipole",
    "rbend",
    "horizontal_corrector",
    "vertical_corrector",
    "solenoid",
    "sextupole",
    "marker",
    "screen",
    "bpm",
    "combined_corrector",
    "undulator",
    "custom_transfer_map",
    "aperture",
    "cavity",
    "transverse_deflecting_cavity",
];

/// Element types Cheetah 0.8.4 has that the moment plant refuses, and why (docs/config.md): a
/// particle-beam lattice reads `space_charge_kick` as Cheetah's `SpaceChargeKick`
/// (`beam::particles::config`). (`transverse_deflecting_cavity` is an element, refused by the
/// moment beam only: [`Element::moment_beam_refusal`].)
pub const REFUSED_TYPES: [(&str, &str); 1] = [(
    "space_charge_kick",
    "space charge acts on particle beams only (Cheetah 0.8.4 likewise): with \
     beam.kind \"particles\" this element is Cheetah's SpaceChargeKick",
)];

impl Element {
    /// Reads the keys of an element of type `type_name` (the object's `type` and `name` are
    /// already taken by the caller); `finish` is left to the caller.
    pub fn from_config(type_name: &str, obj: &mut ConfigObject) -> Result<Element> {
        let element = match type_name {
            "drift" => Element::Drift(Drift::from_config(obj)?),
            "quadrupole" => Element::Quadrupole(Quadrupole::from_config(obj)?),
            "dipole" => Element::Dipole(Dipole::from_config(obj, false)?),
            "rbend" => Element::Dipole(Dipole::from_config(obj, true)?),
            "horizontal_corrector" => {
                Element::Corrector(Corrector::from_config(obj, CorrectorPlane::Horizontal)?)
            }
            "vertical_corrector" => {
                Element::Corrector(Corrector::from_config(obj, CorrectorPlane::Vertical)?)
            }
            "solenoid" => Element::Solenoid(Solenoid::from_config(obj)?),
            "sextupole" => Element::Sextupole(Sextupole::from_config(obj)?),
            "marker" => Element::Marker(Marker::new(MarkerKind::Marker)),
            "screen" => Element::Marker(Marker::screen_from_config(obj)?),
            "bpm" => Element::Marker(Marker::new(MarkerKind::Bpm)),
            "combined_corrector" => {
                Element::CombinedCorrector(CombinedCorrector::from_config(obj)?)
            }
            "undulator" => Element::Undulator(Undulator::from_config(obj)?),
            "custom_transfer_map" => Element::CustomMap(CustomMap::from_config(obj)?),
            "aperture" => Element::Aperture(Aperture::from_config(obj)?),
            "cavity" => Element::Cavity(Cavity::from_config(obj)?),
            "transverse_deflecting_cavity" => {
                Element::TransverseDeflectingCavity(TransverseDeflectingCavity::from_config(obj)?)
            }
            other => {
                if let Some((_, why)) = REFUSED_TYPES.iter().find(|(t, _)| *t == other) {
                    return Err(obj.error("type", format!("\"{other}\": {why}")));
                }
                return Err(obj.error(
                    "type",
                    format!(
                        "unknown element type \"{other}\" (known: {})",
                        ELEMENT_TYPES.join(", ")
                    ),
                ));
            }
        };
        if let Err((key, why)) = element.optics().validate() {
            return Err(obj.error(key.name(), why));
        }
        Ok(element)
    }

    pub fn type_name(&self) -> &'static str {
        match self {
            Element::Drift(_) => "drift",
            Element::Quadrupole(_) => "quadrupole",
            Element::Dipole(d) if d.rbend => "rbend",
            Element::Dipole(_) => "dipole",
            Element::Corrector(c) => match c.plane {
                CorrectorPlane::Horizontal => "horizontal_corrector",
                CorrectorPlane::Vertical => "vertical_corrector",
            },
            Element::Solenoid(_) => "solenoid",
            Element::Sextupole(_) => "sextupole",
            Element::Marker(m) => m.kind.type_name(),
            Element::CombinedCorrector(_) => "combined_corrector",
            Element::Undulator(_) => "undulator",
            Element::CustomMap(_) => "custom_transfer_map",
            Element::Aperture(_) => "aperture",
            Element::Cavity(_) => "cavity",
            Element::TransverseDeflectingCavity(_) => "transverse_deflecting_cavity",
        }
    }

    pub fn optics(&self) -> &dyn Optics {
        match self {
            Element::Drift(e) => e,
            Element::Quadrupole(e) => e,
            Element::Dipole(e) => e,
            Element::Corrector(e) => e,
            Element::Solenoid(e) => e,
            Element::Sextupole(e) => e,
            Element::Marker(e) => e,
            Element::CombinedCorrector(e) => e,
            Element::Undulator(e) => e,
            Element::CustomMap(e) => e,
            Element::Aperture(e) => e,
            Element::Cavity(e) => e,
            Element::TransverseDeflectingCavity(e) => e,
        }
    }

    pub fn optics_mut(&mut self) -> &mut dyn Optics {
        match self {
            Element::Drift(e) => e,
            Element::Quadrupole(e) => e,
            Element::Dipole(e) => e,
            Element::Corrector(e) => e,
            Element::Solenoid(e) => e,
            Element::Sextupole(e) => e,
            Element::Marker(e) => e,
            Element::CombinedCorrector(e) => e,
            Element::Undulator(e) => e,
            Element::CustomMap(e) => e,
            Element::Aperture(e) => e,
            Element::Cavity(e) => e,
            Element::TransverseDeflectingCavity(e) => e,
        }
    }

    /// Why a moment beam cannot pass this element (it has no first-order map: its
    /// [`Optics::map`] is never to be evaluated); `None` for every element with a map.
    pub fn moment_beam_refusal(&self) -> Option<&'static str> {
        match self {
            Element::TransverseDeflectingCavity(_) => {
                Some(super::deflecting_cavity::MOMENT_BEAM_REFUSAL)
            }
            _ => None,
        }
    }

    /// Whether this element has an identity map whatever its keys (read-out points).
    pub fn is_identity(&self) -> bool {
        matches!(self, Element::Marker(_) | Element::Aperture(_))
    }
}

/// The message for an element key that the element type does not have.
pub fn unknown_key_message(element: &Element, key: &str) -> String {
    let keys: Vec<&str> = element.optics().keys().iter().map(|k| k.name()).collect();
    if keys.is_empty() {
        format!(
            "a {} has no numeric keys (asked for \"{key}\")",
            element.type_name()
        )
    } else {
        format!(
            "a {} has no key \"{key}\" (its keys: {})",
            element.type_name(),
            keys.join(", ")
        )
    }
}
