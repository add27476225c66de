//! What every beamline element offers the lattice: its numeric keys, its 7×7 affine first-order map
//! R (CONVENTIONS §3, §8), and dR/d(key) for every key. The map's reverse-mode rule follows from the
//! derivative: for a cotangent R̄ of the map, key̅ = ⟨R̄, dR/d(key)⟩ (Frobenius), and the forward
//! rule Ṙ = Σ keẏ dR/d(key).

use super::corrector::{Corrector, CorrectorPlane};
use super::dipole::Dipole;
use super::drift::Drift;
use super::marker::{Marker, MarkerKind};
use super::quadrupole::Quadrupole;
use super::sextupole::Sextupole;
use super::solenoid::Solenoid;
use super::species::Relativistic;
use super::Map7;
use crate::core::config::ConfigObject;
use crate::error::Result;

/// A numeric element key, as it is spelled in configs and paths (`"Q3.k1"`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Key {
    Length,
    K1,
    Angle,
    E1,
    E2,
    Fint,
    FintExit,
    Gap,
    Tilt,
    MisalignmentX,
    MisalignmentY,
    K,
    K2,
}

impl Key {
    pub const ALL: [Key; 13] = [
        Key::Length,
        Key::K1,
        Key::Angle,
        Key::E1,
        Key::E2,
        Key::Fint,
        Key::FintExit,
        Key::Gap,
        Key::Tilt,
        Key::MisalignmentX,
        Key::MisalignmentY,
        Key::K,
        Key::K2,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Key::Length => "length",
            Key::K1 => "k1",
            Key::Angle => "angle",
            Key::E1 => "e1",
            Key::E2 => "e2",
            Key::Fint => "fint",
            Key::FintExit => "fint_exit",
            Key::Gap => "gap",
            Key::Tilt => "tilt",
            Key::MisalignmentX => "misalignment_x",
            Key::MisalignmentY => "misalignment_y",
            Key::K => "k",
            Key::K2 => "k2",
        }
    }

    pub fn from_name(name: &str) -> Option<Key> {
        Key::ALL.into_iter().find(|k| k.name() == name)
    }
}

/// The optics of one element type. `set` takes values the caller has checked to be finite;
/// [`Optics::validate`] then says whether the element can be evaluated.
pub trait Optics {
    /// The numeric keys this element type accepts, in a fixed order.
    fn keys(&self) -> &'static [Key];
    fn get(&self, key: Key) -> f64;
    fn set(&mut self, key: Key, value: f64);
    /// The first-order map R (mu' = R mu, cov' = R cov Rᵀ).
    fn map(&self, rel: &Relativistic) -> Map7;
    /// dR/d(key) at the current values.
    fn map_derivative(&self, rel: &Relativistic, key: Key) -> Map7;
    /// Whether R, or dR/dk for any k in `variable`, can mix the (x, px, p) and (y, py) planes.
    fn couples_planes(&self, variable: &[Key]) -> bool;
    /// Ok, or the key whose value makes the map undefined and why.
    fn validate(&self) -> std::result::Result<(), (Key, String)> {
        Ok(())
    }

    /// Forward rule: Ṙ along the key directions `dots` (pairs key, keẏ).
    fn map_jvp(&self, rel: &Relativistic, dots: &[(Key, f64)]) -> Map7 {
        dots.iter().fold(Map7::zeros(), |acc, &(key, dot)| {
            acc + self.map_derivative(rel, key) * dot
        })
    }

    /// Reverse rule: key̅ = ⟨R̄, dR/d(key)⟩.
    fn map_vjp(&self, rel: &Relativistic, r_bar: &Map7, key: Key) -> f64 {
        r_bar.dot(&self.map_derivative(rel, key))
    }
}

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
}

/// The element types a config may name.
pub const ELEMENT_TYPES: [&str; 11] = [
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
];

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
            "screen" => Element::Marker(Marker::new(MarkerKind::Screen)),
            "bpm" => Element::Marker(Marker::new(MarkerKind::Bpm)),
            other => {
                return Err(obj.error(
                    "type",
                    format!(
                        "unknown element type \"{other}\" (known: {})",
                        ELEMENT_TYPES.join(", ")
                    ),
                ))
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
        }
    }

    /// Whether this element has an identity map whatever its keys (read-out points).
    pub fn is_identity(&self) -> bool {
        matches!(self, Element::Marker(_))
    }
}

/// `length` (default 0, must be ≥ 0).
pub(crate) fn read_length(obj: &mut ConfigObject) -> Result<f64> {
    let length = obj.f64_or("length", 0.0)?;
    if length < 0.0 {
        return Err(obj.error("length", format!("must be ≥ 0, got {length}")));
    }
    Ok(length)
}

/// `misalignment` `[dx, dy]` in m (default [0, 0]).
pub(crate) fn read_misalignment(obj: &mut ConfigObject) -> Result<[f64; 2]> {
    match obj.f64_array("misalignment")? {
        None => Ok([0.0, 0.0]),
        Some(v) if v.len() == 2 => Ok([v[0], v[1]]),
        Some(v) => Err(obj.error(
            "misalignment",
            format!("expected [dx, dy] (2 numbers), got {} numbers", v.len()),
        )),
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
